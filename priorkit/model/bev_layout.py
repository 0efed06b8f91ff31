"""Host BEV layouts: serve priorkit's priors to a host model whose BEV grid is laid out differently.

priorkit's priors arrive in its canvas (DESIGN.md): ego frame (base_link, x forward, y left), 200 x 100 at
0.3 m/px, row 0 at x = +30 m, column 0 at y = +15 m, tokens row-major. A host model may use another frame
and grid. :class:`HostBevLayout` describes one (its metric frame as an SE(2) from the ego frame, and its
grid as a :class:`~priorkit.model.config.BevGrid` in that frame) and converts a batch into it once, on the
input side: polylines are moved rigidly into the host frame, rasters are resampled onto the host grid (the
host's BEV features are never resampled). UMPE then runs with ``UMPEConfig(grid=layout.grid)``, so its
SE(2) corrections are expressed in the host frame and its raster micro-alignment moves along the host
grid's axes.

Worked example, :func:`maptr_nuscenes_layout` (MapTR / BEVFormer on nuScenes): the host frame is the
LIDAR_TOP frame, x right, y forward (nominal calibration: 0.9437 m ahead of base_link, yawed by -90°);
``pc_range = [-15, -30, ., 15, 30, .]``, ``bev_h = 200`` rows along +y with row 0 at the rear
(y = -30 m), ``bev_w = 100`` columns along +x with column 0 at x = -15 m (the left), token ``i * W + j``
(BEVFormer's ``get_reference_points``). Because the LiDAR sits ahead of base_link, the host grid reaches
0.94 m beyond the canvas' front edge; those cells get zeros (extract with a longer window to avoid them).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.nn import functional as F

from .config import PRIORKIT_CANVAS, BevGrid, UMPEConfig

#: Nominal nuScenes LIDAR_TOP pose in base_link (x, y in metres, yaw in radians).
NUSCENES_LIDAR_IN_EGO: tuple[float, float, float] = (0.943713, 0.0, -math.pi / 2)


def _rot(yaw: float) -> tuple[tuple[float, float], tuple[float, float]]:
    c, s = math.cos(yaw), math.sin(yaw)
    return ((c, -s), (s, c))


@dataclass(frozen=True)
class HostBevLayout:
    """A host model's BEV frame and grid, relative to priorkit's ego frame and canvas.

    Attributes:
        name: a label.
        grid: the host's BEV grid, in the host frame (rows, columns, resolution, axes, centre).
        host_from_ego: (tx, ty, yaw): a point p in the ego frame is ``R(yaw) p + (tx, ty)`` in the host
            frame (m, m, rad).
        canvas: the grid the priors arrive in, in the ego frame (default: priorkit's canvas).
    """

    name: str
    grid: BevGrid
    host_from_ego: tuple[float, float, float] = (0.0, 0.0, 0.0)
    canvas: BevGrid = PRIORKIT_CANVAS

    # ------------------------------------------------------------------------------------------ points
    def ego_to_host_points(self, points: Tensor) -> Tensor:
        """Ego-frame points [..., 2] (m) -> host-frame points [..., 2] (m)."""
        tx, ty, yaw = self.host_from_ego
        rot = points.new_tensor(_rot(yaw))
        return points @ rot.T + points.new_tensor([tx, ty])

    def host_to_ego_points(self, points: Tensor) -> Tensor:
        """Host-frame points [..., 2] (m) -> ego-frame points [..., 2] (m)."""
        tx, ty, yaw = self.host_from_ego
        rot = points.new_tensor(_rot(yaw))
        return (points - points.new_tensor([tx, ty])) @ rot

    # ------------------------------------------------------------------------------------------ rasters
    def host_cell_centres(self, device: torch.device | None = None) -> Tensor:
        """Host-frame centres (m) of the host grid's cells, [H_host, W_host, 2]."""
        g = self.grid
        rows = torch.arange(g.height, dtype=torch.float64, device=device)
        cols = torch.arange(g.width, dtype=torch.float64, device=device)
        dr = (rows + 0.5 - 0.5 * g.height) * g.resolution_m
        dc = (cols + 0.5 - 0.5 * g.width) * g.resolution_m
        row_axis = torch.tensor(g.row_axis, dtype=torch.float64, device=device)
        col_axis = torch.tensor(g.col_axis, dtype=torch.float64, device=device)
        centre = torch.tensor(g.center_m, dtype=torch.float64, device=device)
        return centre + dr[:, None, None] * row_axis + dc[None, :, None] * col_axis

    def canvas_sampling_grid(self, device: torch.device | None = None) -> Tensor:
        """grid_sample coordinates [1, H_host, W_host, 2] (u, v, ``align_corners=False``) of each host
        cell's centre in the canvas."""
        ego = self.host_to_ego_points(self.host_cell_centres(device))  # float64
        c = self.canvas
        half_rows, half_cols = c.half_extent_m
        rel = ego - torch.tensor(c.center_m, dtype=ego.dtype, device=ego.device)
        u = (rel * torch.tensor(c.col_axis, dtype=ego.dtype, device=ego.device)).sum(-1) / half_cols
        v = (rel * torch.tensor(c.row_axis, dtype=ego.dtype, device=ego.device)).sum(-1) / half_rows
        return torch.stack([u, v], -1).unsqueeze(0).float()

    def canvas_to_host_image(self, images: Tensor, mode: str = "bilinear") -> Tensor:
        """Resample canvas images [B, C, H, W] onto the host grid -> [B, C, H_host, W_host].

        uint8 in, uint8 out (rounded). ``mode="nearest"`` keeps every value exact (use it for the SD raster
        and for label rasters); cells outside the canvas get zeros.
        """
        if images.dim() != 4 or images.shape[-2:] != (self.canvas.height, self.canvas.width):
            raise ValueError(f"canvas images must be [B, C, {self.canvas.height}, {self.canvas.width}], "
                             f"got {tuple(images.shape)}")
        if mode not in ("bilinear", "nearest"):
            raise ValueError(f"mode must be 'bilinear' or 'nearest', got {mode!r}")
        src = images.float() if not images.is_floating_point() else images
        grid = self.canvas_sampling_grid(images.device).to(src.dtype).expand(images.shape[0], -1, -1, -1)
        out = F.grid_sample(src, grid, mode=mode, padding_mode="zeros", align_corners=False)
        if images.dtype == torch.uint8:
            return out.round().clamp(0, 255).to(torch.uint8)
        return out.to(images.dtype)

    def canvas_to_host_tokens(self, tokens: Tensor, mode: str = "bilinear") -> Tensor:
        """Canvas-ordered tokens [B, H·W, C] (row-major) -> host-ordered tokens [B, H_host·W_host, C]."""
        b, n, ch = tokens.shape
        if n != self.canvas.num_tokens:
            raise ValueError(f"canvas tokens must be [B, {self.canvas.num_tokens}, C], got {tuple(tokens.shape)}")
        img = tokens.transpose(1, 2).reshape(b, ch, self.canvas.height, self.canvas.width)
        return self.canvas_to_host_image(img, mode).flatten(2).transpose(1, 2)

    # -------------------------------------------------------------------------------------------- batch
    def adapt_batch(self, batch: Mapping[str, object]) -> dict[str, object]:
        """A copy of a priorkit batch in the host frame and grid.

        ``hd_points``, ``sd_points`` and ``gt_points`` are moved into the host frame; ``satellite``
        (bilinear) and ``sd_raster`` (nearest: palette colours stay exact) are resampled onto the host grid;
        everything else (classes, masks, presence, ids) is passed through unchanged.
        """
        out = dict(batch)
        for key in ("hd_points", "sd_points", "gt_points"):
            value = batch.get(key)
            if isinstance(value, Tensor):
                out[key] = self.ego_to_host_points(value)
        for key, mode in (("satellite", "bilinear"), ("sd_raster", "nearest")):
            value = batch.get(key)
            if isinstance(value, Tensor):
                out[key] = self.canvas_to_host_image(value, mode)
        return out

    def model_config(self, config: UMPEConfig) -> UMPEConfig:
        """``config`` on the host grid: UMPE then reads host-ordered tokens and host-frame polylines."""
        return config.with_grid(self.grid)


def identity_layout(canvas: BevGrid = PRIORKIT_CANVAS) -> HostBevLayout:
    """A host that already uses priorkit's canvas (nothing to convert)."""
    return HostBevLayout(name="priorkit", grid=canvas, canvas=canvas)


def maptr_nuscenes_layout(
    bev_h: int = 200,
    bev_w: int = 100,
    pc_range_xy: tuple[float, float, float, float] = (-15.0, -30.0, 15.0, 30.0),
    lidar_in_ego: tuple[float, float, float] = NUSCENES_LIDAR_IN_EGO,
    canvas: BevGrid = PRIORKIT_CANVAS,
) -> HostBevLayout:
    """MapTR / BEVFormer's nuScenes BEV: LiDAR frame (x right, y forward), row 0 at the rear.

    Args:
        bev_h, bev_w: BEV rows (along +y) and columns (along +x).
        pc_range_xy: (x_min, y_min, x_max, y_max) of MapTR's ``pc_range`` (m, LiDAR frame).
        lidar_in_ego: the LiDAR's pose in base_link (x, y, yaw); per-scene calibration may replace the
            nominal one.
        canvas: the priors' canvas.
    """
    x_min, y_min, x_max, y_max = pc_range_xy
    res_rows = (y_max - y_min) / bev_h
    res_cols = (x_max - x_min) / bev_w
    if not math.isclose(res_rows, res_cols, rel_tol=1e-6):
        raise ValueError(f"MapTR layout needs square cells, got {res_rows} m x {res_cols} m")
    grid = BevGrid(height=bev_h, width=bev_w, resolution_m=res_rows, row_axis=(0.0, 1.0), col_axis=(1.0, 0.0),
                   center_m=(0.5 * (x_min + x_max), 0.5 * (y_min + y_max)))
    lx, ly, lyaw = lidar_in_ego
    # p_ego = R(lyaw) p_lidar + t  =>  p_lidar = R(-lyaw) p_ego - R(-lyaw) t
    (a, b), (c, d) = _rot(-lyaw)
    host_from_ego = (-(a * lx + b * ly), -(c * lx + d * ly), -lyaw)
    return HostBevLayout(name="maptr-nuscenes", grid=grid, host_from_ego=host_from_ego, canvas=canvas)
