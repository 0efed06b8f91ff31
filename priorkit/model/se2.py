"""SE(2) corrections: the vector prior's pre-alignment and the raster prior's micro-alignment.

Both predict a small rigid motion (dx, dy, dtheta) per frame: metres and radians in the grid's metric frame
(for the priorkit canvas, the ego frame: x forward, y left, theta counter-clockwise). The motion maps the
prior into the BEV frame: a prior point p goes to ``R(dtheta) p + T``, T = (dx, dy) (paper Eq. 1).

- Vector: the motion is applied to every polyline point (:func:`apply_se2_points`).
- Raster: the same motion is applied to a feature map with ``affine_grid`` / ``grid_sample``
  (:func:`warp_feature_map`). ``affine_grid`` maps each *output* location to the *input* location it
  samples, so the affine is the inverse motion ``p_in = R^T (p_out - T)``, written in grid_sample's
  normalised coordinates (u along columns, v along rows, ``align_corners=False`` so that -1 and +1 are the
  grid's outer edges, matching the canvas' pixel-centre convention). With S the map metres -> normalised
  coordinates (a signed axis swap and two scales, one per axis: a 200 x 100 grid has different scales),
  ``theta = [S R^T S^-1 | S (R^T (c - T) - c)]``. The paper's Eq. (5), taken literally (x scaled by W,
  y by H, R unchanged), shears a non-square grid and swaps the axes of the priorkit canvas; this module
  implements its intent instead (docs/model.md, "Departures").

Every regressor ends in a zero-initialised linear layer followed by ``bound * tanh``: the identity at
initialisation, and never a correction larger than the configured bound.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .config import BevGrid


def bounded_se2(raw: Tensor, max_shift_m: float, max_rot_rad: float) -> Tensor:
    """Squash raw regressor outputs [..., 3] into (dx, dy, dtheta) with |dx|,|dy| <= max_shift_m (m) and
    |dtheta| <= max_rot_rad (rad)."""
    scale = raw.new_tensor([max_shift_m, max_shift_m, max_rot_rad])
    return torch.tanh(raw) * scale


def rotation_matrices(theta: Tensor) -> Tensor:
    """R(theta) for theta [B] (rad) -> [B, 2, 2], counter-clockwise."""
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def apply_se2_points(points: Tensor, params: Tensor) -> Tensor:
    """Apply p -> R(dtheta) p + T to points [B, N, P, 2] (m) with params [B, 3] = (dx, dy, dtheta)."""
    if points.dim() != 4 or points.shape[-1] != 2 or params.shape != (points.shape[0], 3):
        raise ValueError(f"apply_se2_points wants points [B,N,P,2] and params [B,3], got "
                         f"{tuple(points.shape)} and {tuple(params.shape)}")
    rot = rotation_matrices(params[:, 2])  # [B,2,2]
    moved = torch.einsum("bij,bnpj->bnpi", rot, points)
    return moved + params[:, None, None, :2]


def se2_regulariser(params: Tensor, weight: Tensor, lambda_t: float, lambda_r: float) -> Tensor:
    """lambda_t·|T|^2 + lambda_r·dtheta^2, averaged over the samples with ``weight`` [B] true.

    Returns a scalar (0 when no sample counts)."""
    per_sample = lambda_t * params[:, :2].pow(2).sum(-1) + lambda_r * params[:, 2].pow(2)
    w = weight.to(per_sample.dtype)
    return (per_sample * w).sum() / w.sum().clamp_min(1.0)


def _metric_to_normalised(grid: BevGrid, device: torch.device, dtype: torch.dtype) -> Tensor:
    """S [2, 2]: metric offsets (m) -> grid_sample normalised offsets (u along columns, v along rows)."""
    half_rows, half_cols = grid.half_extent_m
    return torch.tensor(
        [[grid.col_axis[0] / half_cols, grid.col_axis[1] / half_cols],
         [grid.row_axis[0] / half_rows, grid.row_axis[1] / half_rows]],
        device=device, dtype=dtype,
    )


def se2_to_affine_theta(params: Tensor, grid: BevGrid) -> Tensor:
    """The ``affine_grid`` matrix [B, 2, 3] that moves a feature map by the rigid motion ``params`` [B, 3].

    Content at metric point p in the input appears at ``R p + T`` in the output. Correct for any H x W
    (non-square included) and any :class:`BevGrid` axes; use with ``align_corners=False``.
    """
    if params.dim() != 2 or params.shape[-1] != 3:
        raise ValueError(f"se2 params must be [B, 3], got {tuple(params.shape)}")
    s = _metric_to_normalised(grid, params.device, params.dtype)
    s_inv = torch.linalg.inv(s)
    rot_t = rotation_matrices(params[:, 2]).transpose(1, 2)  # R^T  [B,2,2]
    centre = params.new_tensor(grid.center_m)  # [2]
    linear = s @ rot_t @ s_inv  # [B,2,2]
    offset = (rot_t @ (centre - params[:, :2]).unsqueeze(-1)).squeeze(-1) - centre  # [B,2]
    trans = (s @ offset.unsqueeze(-1)).squeeze(-1)  # [B,2]
    return torch.cat([linear, trans.unsqueeze(-1)], dim=-1)


def warp_feature_map(features: Tensor, params: Tensor, grid: BevGrid) -> Tensor:
    """Move feature maps [B, C, H, W] by the rigid motions ``params`` [B, 3] (m, m, rad); zeros outside."""
    if features.dim() != 4 or features.shape[-2:] != (grid.height, grid.width):
        raise ValueError(f"features must be [B, C, {grid.height}, {grid.width}], got {tuple(features.shape)}")
    theta = se2_to_affine_theta(params, grid)
    sampling = F.affine_grid(theta, list(features.shape), align_corners=False)
    return F.grid_sample(features, sampling, mode="bilinear", padding_mode="zeros", align_corners=False)


def _zero_init(layer: nn.Linear) -> nn.Linear:
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class PolylineSE2Head(nn.Module):
    """Frame-wise SE(2) pre-alignment regressed from one source's polylines (paper Sec. 3.2, Eq. 1).

    A per-polyline MLP on the flattened, scaled points and the category one-hot, masked mean and max pooling
    over the frame's polylines, then an MLP ending in a zero-initialised layer and ``bound * tanh``.
    Permutation invariant over polylines; padded polylines never enter the pooling.
    """

    def __init__(self, points_per_polyline: int, num_categories: int, hidden: int, coord_scale_m: float,
                 max_shift_m: float, max_rot_rad: float) -> None:
        super().__init__()
        self.coord_scale_m = coord_scale_m
        self.max_shift_m = max_shift_m
        self.max_rot_rad = max_rot_rad
        self.point_mlp = nn.Sequential(
            nn.Linear(points_per_polyline * 2 + num_categories, hidden), nn.GELU(),
            nn.Linear(hidden, hidden), nn.GELU(),
        )
        self.frame_mlp = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.GELU(), _zero_init(nn.Linear(hidden, 3)))

    def forward(self, points: Tensor, category_onehot: Tensor, mask: Tensor) -> Tensor:
        """points [B, N, P, 2] (m, zeros where padded), category_onehot [B, N, K_cat], mask [B, N] bool
        -> (dx, dy, dtheta) [B, 3]; exactly zero for a frame without polylines."""
        b, n = mask.shape
        feats = torch.cat([points.reshape(b, n, -1) / self.coord_scale_m, category_onehot], dim=-1)
        h = self.point_mlp(feats)  # [B,N,h]
        m = mask.unsqueeze(-1).to(h.dtype)
        count = m.sum(1).clamp_min(1.0)
        mean = (h * m).sum(1) / count
        neg = torch.finfo(h.dtype).min
        mx = torch.where(mask.unsqueeze(-1), h, torch.full_like(h, neg)).amax(1) if n > 0 else mean
        mx = torch.where(mask.any(1, keepdim=True), mx, torch.zeros_like(mx))
        out = bounded_se2(self.frame_mlp(torch.cat([mean, mx], -1)), self.max_shift_m, self.max_rot_rad)
        return out * mask.any(1, keepdim=True).to(out.dtype)


class RasterSE2Head(nn.Module):
    """SE(2) micro-alignment regressed from a raster feature map and the BEV reference (paper Sec. 3.3).

    Both maps [B, C, H, W] are average-pooled by ``pool`` (cheap at 200 x 100), concatenated along channels,
    reduced by a 1x1 convolution and two strided 3x3 convolutions, globally pooled, and mapped by an MLP
    ending in a zero-initialised layer and ``bound * tanh`` to (dx, dy, dtheta) [B, 3].
    """

    def __init__(self, channels: int, hidden: int, max_shift_m: float, max_rot_rad: float, pool: int = 4) -> None:
        super().__init__()
        self.pool = pool
        self.max_shift_m = max_shift_m
        self.max_rot_rad = max_rot_rad
        self.convs = nn.Sequential(
            nn.Conv2d(2 * channels, hidden, 1), nn.GELU(),
            nn.Conv2d(hidden, hidden, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(hidden, hidden, 3, stride=2, padding=1), nn.GELU(),
        )
        self.head = nn.Sequential(nn.Linear(hidden, hidden), nn.GELU(), _zero_init(nn.Linear(hidden, 3)))

    def pool_map(self, x: Tensor) -> Tensor:
        """Average-pool a map [B, C, H, W] by ``pool`` (skipped on grids smaller than twice the pool)."""
        if self.pool > 1 and min(x.shape[-2:]) >= 2 * self.pool:
            return F.avg_pool2d(x, self.pool, ceil_mode=True)
        return x

    def regress(self, prior_pooled: Tensor, reference_pooled: Tensor) -> Tensor:
        """Pooled prior and reference [B, C, h, w] -> (dx, dy, dtheta) [B, 3] (m, m, rad)."""
        h = self.convs(torch.cat([prior_pooled, reference_pooled], dim=1)).mean(dim=(-2, -1))
        return bounded_se2(self.head(h), self.max_shift_m, self.max_rot_rad)

    def forward(self, prior: Tensor, reference: Tensor) -> Tensor:
        """prior, reference [B, C, H, W] -> (dx, dy, dtheta) [B, 3] (m, m, rad)."""
        return self.regress(self.pool_map(prior), self.pool_map(reference))
