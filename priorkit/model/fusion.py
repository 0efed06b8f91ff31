"""Four-prior residual fusion, vector first, raster second (paper Sec. 3.4, Eq. 8).

    X_UMPE = LN(Ȳ) + alpha · m_ras · W · LN(Z̄),    Ȳ = X + m_HD g_HD ⊙ Y^HD + m_SD g_SD ⊙ Y^SD

W [C x C] is a linear layer without bias, initialised to zero; alpha is a *buffer*, not a learned weight,
set by the training loop through :meth:`ResidualFusion.set_alpha` (schedule: :func:`alpha_schedule`,
0 -> 0.2 over stage 1, then up to 0.6 over stage 2). m_ras [B] is 1 where at least one raster prior is
present: without it LN(0) = beta (the LayerNorm's bias) would leak a constant into frames without rasters
once beta is trained. Ȳ carries the BEV residual X explicitly (the paper leaves it implicit), so with every
prior absent X_UMPE = LN(X) and at initialisation X_UMPE does not depend on the raster input.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def alpha_schedule(step: int, stage1_steps: int, stage2_steps: int = 0, stage1_alpha: float = 0.2,
                   stage2_alpha: float = 0.6) -> float:
    """alpha at ``step``: linear 0 -> stage1_alpha over stage 1, then linear to stage2_alpha over stage 2,
    then constant."""
    if step < 0 or stage1_steps < 0 or stage2_steps < 0:
        raise ValueError("alpha_schedule wants non-negative step counts")
    if step < stage1_steps:
        return stage1_alpha * step / stage1_steps
    if step < stage1_steps + stage2_steps:
        frac = (step - stage1_steps) / stage2_steps
        return stage1_alpha + (stage2_alpha - stage1_alpha) * frac
    return stage2_alpha if stage2_steps > 0 else stage1_alpha


class ResidualFusion(nn.Module):
    """LN(Ȳ) + alpha · W LN(Z̄), W zero-initialised, alpha a scheduled buffer."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.norm_y = nn.LayerNorm(channels)
        self.norm_z = nn.LayerNorm(channels)
        self.w = nn.Linear(channels, channels, bias=False)
        nn.init.zeros_(self.w.weight)
        self.register_buffer("alpha", torch.zeros(()))

    def set_alpha(self, alpha: float) -> None:
        """Set the raster residual's scale (the paper schedules it from 0 to about 0.6)."""
        if not 0.0 <= float(alpha) <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {alpha}")
        self.alpha.fill_(float(alpha))

    def forward(self, y_bar: Tensor, z_bar: Tensor, raster_present: Tensor) -> Tensor:
        """y_bar, z_bar [B, L, C]; raster_present [B] bool -> X_UMPE [B, L, C]."""
        scale = (self.alpha * raster_present.to(y_bar.dtype))[:, None, None]  # [B, 1, 1]
        return torch.addcmul(self.norm_y(y_bar), scale, self.w(self.norm_z(z_bar)))
