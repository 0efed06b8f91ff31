"""Raster encoder for the satellite and SD-raster priors (paper Sec. 3.3).

Three stages: source-aware encoding (one ResNet-18 shared by both sources, FiLM after every stage from a
learned source embedding: one-hot identity through an MLP), a 1x1 projection to C and a bilinear resize to
the BEV grid; SE(2) micro-alignment regressed from the raster features and the BEV reference, applied with
``affine_grid`` / ``grid_sample``; then presence-normalised channel-wise gating into Z̄ [B, H·W, C].

Only the frames in which a raster is present go through the backbone (absent rasters are never read, so
their values cannot leak into present ones), and the backbone uses no batch statistics
(``UMPEConfig.raster_norm``): a frame's raster features are its own, in train mode too. One micro-alignment
regressor serves both sources, as the backbone does: its input, the FiLM-conditioned features, already says
which source it looks at (docs/model.md, "Departures"). The 1x1 projection is applied
before the resize: both are linear and the bilinear weights sum to one, so this equals the paper's order
(resize after projection) exactly, at a fraction of the cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .config import UMPEConfig
from .gating import PresenceGate
from .resnet import FiLMResNet18
from .se2 import RasterSE2Head, warp_feature_map

#: Source index in the raster source one-hot.
RASTER_SOURCES: tuple[str, str] = ("satellite", "sd_raster")
#: ImageNet statistics, applied to images scaled to [0, 1].
IMAGE_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGE_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class RasterOutput:
    """Z̄ [B, H·W, C] (zero where no raster is present), the presence [B, 2] bool (satellite, sd_raster),
    the micro-alignments [B, 2, 3] (m, m, rad; zero where absent) and the gates [B, 2, C]."""

    tokens: Tensor
    present: Tensor
    se2: Tensor
    gates: Tensor


class RasterEncoder(nn.Module):
    """Encode satellite and SD raster into fused raster tokens Z̄."""

    def __init__(self, config: UMPEConfig) -> None:
        super().__init__()
        self.config = config
        c, d = config.channels, config.film_dim
        self.source_embedding = nn.Sequential(nn.Linear(len(RASTER_SOURCES), d), nn.GELU(), nn.Linear(d, d))
        self.backbone = FiLMResNet18(d, config.raster_output_stride, config.raster_norm)
        self.proj = nn.Conv2d(FiLMResNet18.out_channels, c, 1)
        self.align = RasterSE2Head(c, config.raster_align_width, config.raster_max_shift_m, config.raster_max_rot_rad)
        self.gate = PresenceGate(c, config.gate_width, config.eps)
        self.register_buffer("mean", torch.tensor(IMAGE_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGE_STD).view(1, 3, 1, 1), persistent=False)

    def normalise(self, images: Tensor) -> Tensor:
        """uint8 (0..255) or float (0..1) images [B, 3, H, W] -> ImageNet-normalised float."""
        x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
        return (x - self.mean) / self.std

    def encode(self, images: Tensor, source_ids: Tensor) -> Tensor:
        """F_ras = resize(Conv1x1(FiLM(Res(I), c_src)), (H, W)) for images [n, 3, H', W'] and source ids
        [n] int64 -> [n, C, H, W]."""
        onehot = F.one_hot(source_ids, len(RASTER_SOURCES)).float()
        cond = self.source_embedding(onehot)
        feats = self.proj(self.backbone(self.normalise(images), cond))
        grid = self.config.grid
        return F.interpolate(feats, size=(grid.height, grid.width), mode="bilinear", align_corners=False)

    def forward(self, bev: Tensor, satellite: Tensor, sd_raster: Tensor, present: Tensor) -> RasterOutput:
        """Fuse the raster priors.

        Args:
            bev: BEV reference X [B, H·W, C].
            satellite, sd_raster: [B, 3, H', W'] uint8 RGB (any H', W'; resized to the grid).
            present: [B, 2] bool (satellite, sd_raster).
        """
        grid = self.config.grid
        b, _, c = bev.shape
        streams = [bev.new_zeros(()).expand(b, c, grid.height, grid.width) for _ in RASTER_SOURCES]
        se2 = [bev.new_zeros(b, 3) for _ in RASTER_SOURCES]
        idx = [torch.nonzero(present[:, s], as_tuple=False).squeeze(1) for s in range(len(RASTER_SOURCES))]
        counts = [int(i.numel()) for i in idx]
        if sum(counts) > 0:
            images = torch.cat([satellite[idx[0]], sd_raster[idx[1]]], dim=0)
            ids = torch.cat([torch.full((n,), s, dtype=torch.long, device=bev.device)
                             for s, n in enumerate(counts)])
            feats = self.encode(images, ids)
            ref = self.align.pool_map(bev.transpose(1, 2).reshape(b, c, grid.height, grid.width))
            params = self.align.regress(self.align.pool_map(feats), torch.cat([ref[i] for i in idx], dim=0))
            warped = warp_feature_map(feats, params, grid)
            start = 0
            for s, (i, n) in enumerate(zip(idx, counts)):
                if n == b:  # present in every frame: idx is 0..B-1, no scatter needed
                    streams[s], se2[s] = warped[start:start + n], params[start:start + n]
                elif n:
                    streams[s] = streams[s].index_copy(0, i, warped[start:start + n])
                    se2[s] = se2[s].index_copy(0, i, params[start:start + n])
                start += n
        tokens = [t.flatten(2).transpose(1, 2) for t in streams]  # [B, H·W, C]
        if sum(counts) == 0:  # no raster in the batch: Z̄ = 0, gates not computed (reported as 0.5)
            gates = bev.new_full((b, len(RASTER_SOURCES), c), 0.5)
            return RasterOutput(tokens=tokens[0], present=present, se2=torch.stack(se2, 1), gates=gates)
        gated = self.gate(tokens[0], tokens[1], present)
        return RasterOutput(tokens=gated.fused, present=present, se2=torch.stack(se2, 1), gates=gated.gates)
