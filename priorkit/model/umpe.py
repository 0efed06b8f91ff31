"""UMPE: the unified map prior encoder (paper Sec. 3), as one module that plugs into a BEV model.

``UMPE(config)(x, batch)`` takes BEV tokens X [B, H·W, C] (row-major over the config's grid) and a batch
in priorkit's batch contract (DESIGN.md) and returns :class:`UMPEOutput`: X_UMPE [B, H·W, C] and the
auxiliary losses (the SE(2) regularisers). Any subset of the four priors may be present, per sample.

Batch keys read: ``hd_points`` / ``sd_points`` [B, N, P, 2] float metres in the grid's metric frame,
``hd_class`` / ``sd_class`` [B, N] int64, ``hd_mask`` / ``sd_mask`` [B, N] bool, ``satellite`` /
``sd_raster`` [B, 3, H', W'] uint8, ``present`` [B, 4] bool (hd, sd, satellite, sd_raster). Missing keys of
a source are allowed when ``present`` marks it absent in every sample. Values of absent sources and padded
polylines are never read.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .config import PRIOR_ORDER, UMPEConfig
from .cross_attention import DualCrossAttention
from .fusion import ResidualFusion, alpha_schedule
from .gating import PresenceGate
from .raster_encoder import RasterEncoder
from .se2 import se2_regulariser
from .vector_encoder import VectorEncoder, VectorTokens

#: Paper's parameter counts (M) over MapTRv2: vector encoder, raster encoder, whole UMPE.
PAPER_PARAMS_M: dict[str, float] = {"vector": 3.2, "raster": 11.5, "total": 14.5}


@dataclass(frozen=True)
class UMPEOutput:
    """What UMPE returns.

    Attributes:
        x: X_UMPE [B, H·W, C].
        aux_loss: scalar, the sum of ``aux``'s entries (add it to the task loss).
        aux: named auxiliary losses: ``se2_vector`` and ``se2_raster`` (lambda_t |T|^2 + lambda_r dtheta^2).
        se2: the predicted corrections (m, m, rad): ``hd``, ``sd`` [B, 3]; ``satellite``, ``sd_raster`` [B, 3].
        gates: ``vector`` and ``raster`` gates [B, 2, C] (before hard masking).
        confidence: ``hd`` and ``sd`` polyline confidences U [B, N].
        effective_present: [B, 4] bool, the sources that actually contributed (present and, for vectors,
            with at least one polyline).
    """

    x: Tensor
    aux_loss: Tensor
    aux: dict[str, Tensor]
    se2: dict[str, Tensor]
    gates: dict[str, Tensor]
    confidence: dict[str, Tensor]
    effective_present: Tensor


def _require(batch: Mapping[str, Tensor], key: str) -> Tensor:
    if key not in batch:
        raise ValueError(f"UMPE batch is missing {key!r}; the batch contract is in DESIGN.md")
    value = batch[key]
    if not isinstance(value, Tensor):
        raise ValueError(f"UMPE batch[{key!r}] must be a torch.Tensor, got {type(value).__name__}")
    return value


class UMPE(nn.Module):
    """Unified Map Prior Encoder: fuses HD / SD vector and satellite / SD raster priors into BEV tokens."""

    def __init__(self, config: UMPEConfig | None = None) -> None:
        super().__init__()
        self.config = config or UMPEConfig()
        c = self.config.channels
        self.vector_encoder = VectorEncoder(self.config)
        self.cross_attention = DualCrossAttention(c, self.config.heads, self.config.eps)
        self.vector_gate = PresenceGate(c, self.config.gate_width, self.config.eps)
        self.raster_encoder = RasterEncoder(self.config)
        self.fusion = ResidualFusion(c)

    # ----------------------------------------------------------------------------------------------- API
    def set_alpha(self, alpha: float) -> None:
        """Set the raster residual's alpha (a buffer; call it from the training loop)."""
        self.fusion.set_alpha(alpha)

    def set_alpha_for_step(self, step: int, stage1_steps: int, stage2_steps: int = 0) -> float:
        """Set alpha from :func:`~priorkit.model.fusion.alpha_schedule` and return it."""
        alpha = alpha_schedule(step, stage1_steps, stage2_steps)
        self.set_alpha(alpha)
        return alpha

    @property
    def alpha(self) -> float:
        """The current alpha."""
        return float(self.fusion.alpha)

    def parameter_groups(self) -> dict[str, list[nn.Module]]:
        """The modules of each branch: ``vector`` (encoder, dual cross-attention, gate) and ``raster``
        (encoder with its gate, and the residual fusion's LayerNorms and W)."""
        return {
            "vector": [self.vector_encoder, self.cross_attention, self.vector_gate],
            "raster": [self.raster_encoder, self.fusion],
        }

    def parameter_counts(self) -> dict[str, int]:
        """Trainable parameters per branch and in total."""
        counts = {name: sum(p.numel() for m in mods for p in m.parameters())
                  for name, mods in self.parameter_groups().items()}
        counts["total"] = sum(p.numel() for p in self.parameters())
        return counts

    # ----------------------------------------------------------------------------------------- checks
    def _validate(self, x: Tensor, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, bool]]:
        cfg = self.config
        if x.dim() != 3 or x.shape[1] != cfg.grid.num_tokens or x.shape[2] != cfg.channels:
            raise ValueError(f"UMPE wants BEV tokens [B, {cfg.grid.num_tokens}, {cfg.channels}] "
                             f"(H·W = {cfg.grid.height}·{cfg.grid.width}, C = {cfg.channels}), "
                             f"got {tuple(x.shape)}")
        b = x.shape[0]
        present = _require(batch, "present")
        if present.shape != (b, len(PRIOR_ORDER)) or present.dtype != torch.bool:
            raise ValueError(f"batch['present'] must be bool [{b}, 4] (hd, sd, satellite, sd_raster), "
                             f"got {present.dtype} {tuple(present.shape)}")
        any_present = {name: bool(present[:, i].any()) for i, name in enumerate(PRIOR_ORDER)}
        p = cfg.points_per_polyline
        for src in ("hd", "sd"):
            if not any_present[src] and f"{src}_points" not in batch:
                continue
            pts, cls, mask = (_require(batch, f"{src}_{k}") for k in ("points", "class", "mask"))
            if pts.dim() != 4 or pts.shape[0] != b or pts.shape[2:] != (p, 2):
                raise ValueError(f"batch['{src}_points'] must be [{b}, N, {p}, 2], got {tuple(pts.shape)}")
            if cls.shape != pts.shape[:2] or mask.shape != pts.shape[:2] or mask.dtype != torch.bool:
                raise ValueError(f"batch['{src}_class'] and bool batch['{src}_mask'] must be "
                                 f"{tuple(pts.shape[:2])}, got {tuple(cls.shape)} and "
                                 f"{mask.dtype} {tuple(mask.shape)}")
            if cls.dtype.is_floating_point:
                raise ValueError(f"batch['{src}_class'] must be an integer tensor, got {cls.dtype}")
            limit = cfg.num_sd_classes if src == "sd" else cfg.num_map_classes
            real = cls[mask & present[:, PRIOR_ORDER.index(src), None]]
            if real.numel() and (int(real.min()) < 0 or int(real.max()) >= limit):
                raise ValueError(f"batch['{src}_class'] has values outside 0..{limit - 1}")
        shapes = []
        for src in ("satellite", "sd_raster"):
            if not any_present[src] and src not in batch:
                continue
            img = _require(batch, src)
            if img.dim() != 4 or img.shape[0] != b or img.shape[1] != 3:
                raise ValueError(f"batch['{src}'] must be [{b}, 3, H, W], got {tuple(img.shape)}")
            shapes.append(tuple(img.shape[2:]))
        if len(set(shapes)) > 1:
            raise ValueError(f"batch['satellite'] and batch['sd_raster'] must share H x W, got {shapes}")
        return present, any_present

    # ---------------------------------------------------------------------------------------- forward
    def _vector_source(
        self, src: str, batch: Mapping[str, Tensor], present: Tensor, any_present: bool, b: int,
        device: torch.device, dtype: torch.dtype,
    ) -> tuple[VectorTokens | None, Tensor, Tensor, Tensor]:
        """Encode one vector source: (tokens or None when N = 0, effective mask [B, N], SE(2) [B, 3],
        confidence [B, N]). The mask is the batch's mask and the source's per-sample presence."""
        p = self.config.points_per_polyline
        if not any_present:
            pts = torch.zeros(b, 0, p, 2, device=device, dtype=dtype)
            cls = torch.zeros(b, 0, dtype=torch.long, device=device)
            mask = torch.zeros(b, 0, dtype=torch.bool, device=device)
        else:
            pts = batch[f"{src}_points"].to(device=device, dtype=dtype)
            cls = batch[f"{src}_class"].to(device=device, dtype=torch.long)
            mask = batch[f"{src}_mask"].to(device) & present[:, None]
        if mask.shape[1] == 0:
            zeros = torch.zeros(b, 3, device=device, dtype=dtype)
            return None, mask, zeros, torch.zeros(b, 0, device=device, dtype=dtype)
        enc = self.vector_encoder(pts, cls, mask, src)
        return enc, mask, enc.se2, enc.confidence

    def forward(self, x: Tensor, batch: Mapping[str, Tensor]) -> UMPEOutput:
        """Fuse the batch's priors into BEV tokens x [B, H·W, C] -> :class:`UMPEOutput`."""
        present, any_present = self._validate(x, batch)
        cfg = self.config
        b, device, dtype = x.shape[0], x.device, x.dtype
        present = present.to(device)

        ys, has, se2, conf = {}, {}, {}, {}
        queries: Tensor | None = None
        for i, src in enumerate(("hd", "sd")):
            enc, mask, se2[src], conf[src] = self._vector_source(src, batch, present[:, i], any_present[src],
                                                                 b, device, dtype)
            has[src] = mask.any(1) if mask.shape[1] else torch.zeros(b, dtype=torch.bool, device=device)
            if enc is None:
                ys[src] = x.new_zeros(()).expand(x.shape)
            else:
                queries = self.cross_attention.project_queries(x) if queries is None else queries
                ys[src], _ = self.cross_attention.attend(queries, enc.tokens, enc.confidence, mask, source=src)
        vec_present = torch.stack([has["hd"], has["sd"]], 1)
        # Skipping what every frame masks out anyway is exact (hard masking) and saves time.
        if queries is not None:
            vec = self.vector_gate(ys["hd"], ys["sd"], vec_present)
            y_bar, vec_gates = x + vec.fused, vec.gates
        else:  # no polyline in the batch: gates not computed (reported as 0.5)
            y_bar, vec_gates = x, x.new_full((b, 2, cfg.channels), 0.5)

        ras_present = present[:, 2:4]
        sat = batch["satellite"] if "satellite" in batch else None
        sdr = batch["sd_raster"] if "sd_raster" in batch else None
        if sat is None or sdr is None:
            ref = sat if sat is not None else sdr
            shape = (b, 3, cfg.grid.height, cfg.grid.width) if ref is None else tuple(ref.shape)
            blank = torch.zeros(shape, dtype=torch.uint8, device=device)
            sat = blank if sat is None else sat
            sdr = blank if sdr is None else sdr
        ras = self.raster_encoder(x, sat.to(device), sdr.to(device), ras_present)
        if bool(ras_present.any()):
            out = self.fusion(y_bar, ras.tokens, ras_present.any(1))
        else:
            out = self.fusion.norm_y(y_bar)

        aux = {
            "se2_vector": se2_regulariser(torch.cat([se2["hd"], se2["sd"]]), torch.cat([has["hd"], has["sd"]]),
                                          cfg.lambda_t, cfg.lambda_r),
            "se2_raster": se2_regulariser(ras.se2.reshape(-1, 3), ras_present.reshape(-1),
                                          cfg.lambda_t, cfg.lambda_r),
        }
        return UMPEOutput(
            x=out,
            aux_loss=aux["se2_vector"] + aux["se2_raster"],
            aux=aux,
            se2={"hd": se2["hd"], "sd": se2["sd"], "satellite": ras.se2[:, 0], "sd_raster": ras.se2[:, 1]},
            gates={"vector": vec_gates, "raster": ras.gates},
            confidence=conf,
            effective_present=torch.cat([vec_present, ras_present], 1),
        )
