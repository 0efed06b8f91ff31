"""Vector encoder for the HD and SD vector priors (paper Sec. 3.2, "Vector Encoder").

Per source: SE(2) pre-alignment (its own :class:`~priorkit.model.se2.PolylineSE2Head`), multi-frequency
sinusoidal point features, the token z_i = [vec(phi(p_i1..p_iP)); e_cat; e_src], a linear embedding to C,
a 6-layer transformer encoder over the frame's polylines (padding masked, no positional encoding: the set
is unordered) and a sigmoid confidence per token. The tokenizer, transformer and confidence head are shared
by the two sources (the source one-hot tells them apart, which is why z_i carries it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .config import UMPEConfig
from .se2 import PolylineSE2Head, apply_se2_points

#: Source index in the source one-hot.
SOURCE_INDEX: dict[str, int] = {"hd": 0, "sd": 1}


def geometric_frequencies(num: int, min_wavelength_m: float, max_wavelength_m: float) -> Tensor:
    """omega_k (rad/m) [num], geometrically spaced between 2pi/max_wavelength and 2pi/min_wavelength."""
    if num == 1:
        return torch.tensor([2 * math.pi / max_wavelength_m])
    wavelengths = torch.logspace(math.log10(max_wavelength_m), math.log10(min_wavelength_m), num)
    return 2 * math.pi / wavelengths


def sinusoidal_point_features(points: Tensor, omegas: Tensor) -> Tensor:
    """phi(x, y) = [sin(w_k x), cos(w_k x), sin(w_k y), cos(w_k y)]_k for points [..., 2] (m) -> [..., 4K]."""
    ax = points[..., 0:1] * omegas
    ay = points[..., 1:2] * omegas
    return torch.cat([torch.sin(ax), torch.cos(ax), torch.sin(ay), torch.cos(ay)], dim=-1)


def category_index(classes: Tensor, source: str, num_sd_classes: int) -> Tensor:
    """Index in the category one-hot: SD class c -> c, HD (map-element) class c -> num_sd_classes + c."""
    return classes if source == "sd" else classes + num_sd_classes


@dataclass(frozen=True)
class VectorTokens:
    """One source's encoded polylines.

    Attributes:
        tokens: T_vec [B, N, C] (rows of padded polylines are meaningless).
        confidence: U in (0, 1) [B, N].
        mask: [B, N] bool, true = a real polyline of a present source.
        se2: (dx, dy, dtheta) [B, 3] applied to the polylines (m, m, rad); zero where the frame has none.
        points: the corrected points [B, N, P, 2] (m).
    """

    tokens: Tensor
    confidence: Tensor
    mask: Tensor
    se2: Tensor
    points: Tensor


class VectorEncoder(nn.Module):
    """Encode HD / SD polylines into C-wide tokens with a confidence each."""

    def __init__(self, config: UMPEConfig) -> None:
        super().__init__()
        self.config = config
        c = config.channels
        self.register_buffer(
            "omegas",
            geometric_frequencies(config.num_frequencies, config.min_wavelength_m, config.max_wavelength_m),
            persistent=False,
        )
        scale = max(config.grid.half_extent_m)
        self.se2 = nn.ModuleDict({
            src: PolylineSE2Head(config.points_per_polyline, config.num_categories, config.se2_width, scale,
                                 config.vector_max_shift_m, config.vector_max_rot_rad)
            for src in SOURCE_INDEX
        })
        self.embed = nn.Sequential(nn.Linear(config.token_in_dim, c), nn.LayerNorm(c))
        layer = nn.TransformerEncoderLayer(
            d_model=c, nhead=config.heads, dim_feedforward=config.ffn_width, dropout=config.dropout,
            activation="gelu", batch_first=True, norm_first=True,
        )
        self.transformer = nn.TransformerEncoder(layer, config.encoder_layers, norm=nn.LayerNorm(c),
                                                 enable_nested_tensor=False)
        self.confidence = nn.Linear(c, 1)

    def forward(self, points: Tensor, classes: Tensor, mask: Tensor, source: str) -> VectorTokens:
        """Encode one source.

        Args:
            points: [B, N, P, 2] float metres in the grid's metric frame; values under ``mask == False``
                are never read.
            classes: [B, N] int64 (SD class for "sd", map-element class for "hd").
            mask: [B, N] bool, true = real polyline of a present source.
            source: "hd" or "sd".
        """
        cfg = self.config
        b, n = mask.shape
        m4 = mask[:, :, None, None]
        points = torch.where(m4, points, torch.zeros_like(points))
        cat = category_index(torch.where(mask, classes, torch.zeros_like(classes)), source, cfg.num_sd_classes)
        cat_onehot = F.one_hot(cat, cfg.num_categories).to(points.dtype) * mask.unsqueeze(-1).to(points.dtype)
        se2 = self.se2[source](points, cat_onehot, mask)
        corrected = apply_se2_points(points, se2)
        corrected = torch.where(m4, corrected, torch.zeros_like(corrected))
        src_onehot = points.new_zeros(b, n, 2)
        src_onehot[..., SOURCE_INDEX[source]] = 1.0
        phi = sinusoidal_point_features(corrected, self.omegas.to(points.dtype))  # [B,N,P,4K]
        z = torch.cat([phi.reshape(b, n, -1), cat_onehot, src_onehot], dim=-1)
        # A frame without any polyline would give an all-masked attention row (NaN): let its (zeroed)
        # padding attend to itself; its tokens are dropped downstream by the hard mask.
        has_any = mask.any(1, keepdim=True)
        padding = ~(mask | ~has_any)
        tokens = self.transformer(self.embed(z), src_key_padding_mask=padding)
        confidence = torch.sigmoid(self.confidence(tokens).squeeze(-1))
        return VectorTokens(tokens=tokens, confidence=confidence, mask=mask, se2=se2, points=corrected)
