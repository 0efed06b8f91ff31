"""SE(2) pre-alignment (vector) and micro-alignment (raster): conventions, identity at init, recovery."""

from __future__ import annotations

import math

import pytest

import torch

from torch.nn import functional as F  # noqa: E402

from priorkit.model import PRIORKIT_CANVAS, BevGrid, UMPEConfig  # noqa: E402
from priorkit.model.bev_layout import maptr_nuscenes_layout  # noqa: E402
from priorkit.model.se2 import (  # noqa: E402
    PolylineSE2Head,
    RasterSE2Head,
    apply_se2_points,
    bounded_se2,
    se2_to_affine_theta,
    warp_feature_map,
)


def _blob(grid: BevGrid, row: float, col: float, sigma_px: float = 2.0) -> torch.Tensor:
    """A Gaussian blob [1, 1, H, W] centred on cell (row, col)."""
    r = torch.arange(grid.height, dtype=torch.float32)[:, None]
    c = torch.arange(grid.width, dtype=torch.float32)[None, :]
    return torch.exp(-((r - row) ** 2 + (c - col) ** 2) / (2 * sigma_px**2))[None, None]


def _centroid(img: torch.Tensor) -> tuple[float, float]:
    """(row, col) centroid of a [1, 1, H, W] non-negative image."""
    h, w = img.shape[-2:]
    m = img[0, 0]
    r = torch.arange(h, dtype=m.dtype)[:, None]
    c = torch.arange(w, dtype=m.dtype)[None, :]
    return float((m * r).sum() / m.sum()), float((m * c).sum() / m.sum())


def _params(dx: float, dy: float, dth: float) -> torch.Tensor:
    return torch.tensor([[dx, dy, dth]], dtype=torch.float32)


def test_zero_motion_is_exact_identity_on_a_non_square_grid() -> None:
    feats = torch.randn(2, 5, PRIORKIT_CANVAS.height, PRIORKIT_CANVAS.width)
    out = warp_feature_map(feats, torch.zeros(2, 3), PRIORKIT_CANVAS)
    torch.testing.assert_close(out, feats, rtol=1e-4, atol=3e-4)  # float32 grid coordinates


@pytest.mark.parametrize(
    ("dx", "dy", "d_row", "d_col"),
    [(0.6, 0.0, -2, 0), (-0.9, 0.0, 3, 0), (0.0, 0.9, 0, -3), (0.0, -0.6, 0, 2), (0.3, -0.3, -1, 1)],
)
def test_translation_moves_content_along_the_design_axes(dx: float, dy: float, d_row: int, d_col: int) -> None:
    """Ego +x is up (row decreasing), ego +y is left (column decreasing); 0.3 m is one pixel."""
    grid = PRIORKIT_CANVAS
    src = torch.zeros(1, 1, grid.height, grid.width)
    src[0, 0, 100, 50] = 1.0
    out = warp_feature_map(src, _params(dx, dy, 0.0), grid)
    peak = int(out.flatten().argmax())
    assert divmod(peak, grid.width) == (100 + d_row, 50 + d_col)
    assert float(out.max()) == pytest.approx(1.0, abs=1e-4)


@pytest.mark.parametrize("grid_name", ["priorkit", "maptr"])
@pytest.mark.parametrize(("x_m", "y_m", "theta"), [(20.0, 5.0, 0.1), (-12.0, -6.0, -0.08), (6.0, 10.0, 0.3)])
def test_rotation_moves_a_point_where_the_vector_correction_puts_it(
    grid_name: str, x_m: float, y_m: float, theta: float
) -> None:
    """The raster warp and the vector correction agree: content at p lands at R p + T (on the priorkit
    canvas, x along rows, and on MapTR's grid, where the same numbers are LiDAR-frame x, y)."""
    grid = PRIORKIT_CANVAS if grid_name == "priorkit" else maptr_nuscenes_layout().grid
    if grid_name == "maptr":
        x_m, y_m = y_m, x_m  # keep the point inside the 30 m (x) x 60 m (y) grid
    params = _params(0.45, -0.3, theta)
    row, col = grid.metric_to_cell(x_m, y_m)
    out = warp_feature_map(_blob(grid, row, col), params, grid)
    moved = apply_se2_points(torch.tensor([[[[x_m, y_m]]]]), params)[0, 0, 0]
    exp_row, exp_col = grid.metric_to_cell(float(moved[0]), float(moved[1]))
    got_row, got_col = _centroid(out)
    assert got_row == pytest.approx(exp_row, abs=0.1)
    assert got_col == pytest.approx(exp_col, abs=0.1)


def test_a_literal_reading_of_the_papers_affine_would_move_the_wrong_way() -> None:
    """Pins why we do not use Eq. (5) literally: t_x = 2 dx / ((W - 1) m) along columns moves ego-x content
    sideways on the priorkit canvas instead of forward."""
    grid = PRIORKIT_CANVAS
    ours = se2_to_affine_theta(_params(3.0, 0.0, 0.0), grid)[0]
    literal = torch.tensor([[1.0, 0.0, 2 / (grid.width - 1) * 3.0 / 0.3], [0.0, 1.0, 0.0]])
    assert float(ours[0, 2]) == pytest.approx(0.0, abs=1e-6)  # no column motion
    assert float(ours[1, 2]) == pytest.approx(3.0 / 30.0)  # rows: sample 10 px further down (content up)
    assert not torch.allclose(ours, literal)


def test_rotation_matrix_is_not_sheared_on_a_non_square_grid() -> None:
    theta = se2_to_affine_theta(_params(0.0, 0.0, 0.2), PRIORKIT_CANVAS)[0, :, :2]
    # Rows span 60 m, columns 30 m: the off-diagonal terms differ by the aspect ratio (2), the diagonal is cos.
    assert float(theta[0, 0]) == pytest.approx(math.cos(0.2), abs=1e-6)
    assert float(theta[0, 1]) / float(theta[1, 0]) == pytest.approx(-4.0, rel=1e-5)


def test_maptr_grid_forward_motion_increases_row_index() -> None:
    """On MapTR's grid (LiDAR frame, row 0 at the rear) +y (forward) runs along increasing rows."""
    grid = maptr_nuscenes_layout().grid
    src = torch.zeros(1, 1, grid.height, grid.width)
    src[0, 0, 100, 50] = 1.0
    out = warp_feature_map(src, _params(0.0, 0.6, 0.0), grid)
    assert divmod(int(out.flatten().argmax()), grid.width) == (102, 50)
    out = warp_feature_map(src, _params(0.9, 0.0, 0.0), grid)  # +x is right = increasing columns
    assert divmod(int(out.flatten().argmax()), grid.width) == (100, 53)


def test_bounded_se2_respects_its_bounds() -> None:
    out = bounded_se2(torch.tensor([[1e6, -1e6, 1e6], [0.0, 0.0, 0.0]]), 2.0, 0.05)
    torch.testing.assert_close(out[0], torch.tensor([2.0, -2.0, 0.05]))
    torch.testing.assert_close(out[1], torch.zeros(3))


def test_regressors_are_the_identity_at_initialisation() -> None:
    torch.manual_seed(0)
    cfg = UMPEConfig.small()
    pts = torch.randn(2, 4, cfg.points_per_polyline, 2) * 10
    onehot = F.one_hot(torch.randint(0, cfg.num_categories, (2, 4)), cfg.num_categories).float()
    head = PolylineSE2Head(cfg.points_per_polyline, cfg.num_categories, 16, 30.0, 3.0, 0.1)
    params = head(pts, onehot, torch.ones(2, 4, dtype=torch.bool))
    torch.testing.assert_close(params, torch.zeros(2, 3), rtol=0, atol=0)
    torch.testing.assert_close(apply_se2_points(pts, params), pts, rtol=0, atol=0)
    grid = cfg.grid
    feats = torch.randn(2, 8, grid.height, grid.width)
    raster_head = RasterSE2Head(8, 16, 2.0, 0.05)
    r_params = raster_head(feats, torch.randn_like(feats))
    torch.testing.assert_close(r_params, torch.zeros(2, 3), rtol=0, atol=0)
    torch.testing.assert_close(warp_feature_map(feats, r_params, grid), feats, rtol=0, atol=1e-5)


def test_vector_pre_alignment_recovers_a_known_offset() -> None:
    torch.manual_seed(0)
    p, n_cat = 11, 11
    true = _params(1.2, -0.8, 0.05)
    pts = torch.randn(1, 6, 1, 2) * 10 + torch.randn(1, 6, 1, 2) * torch.linspace(0, 4, p).view(1, 1, p, 1)
    onehot = F.one_hot(torch.randint(0, n_cat, (1, 6)), n_cat).float()
    mask = torch.ones(1, 6, dtype=torch.bool)
    target = apply_se2_points(pts, true)
    head = PolylineSE2Head(p, n_cat, 16, 30.0, 3.0, 0.1)
    opt = torch.optim.Adam(head.parameters(), lr=2e-2)
    for _ in range(300):
        opt.zero_grad()
        loss = (apply_se2_points(pts, head(pts, onehot, mask)) - target).square().mean()
        loss.backward()
        opt.step()
    with torch.no_grad():
        est = head(pts, onehot, mask)[0]
    assert est[:2].tolist() == pytest.approx(true[0, :2].tolist(), abs=0.03)
    assert float(est[2]) == pytest.approx(0.05, abs=0.003)


def test_raster_micro_alignment_recovers_a_known_offset() -> None:
    torch.manual_seed(0)
    grid = BevGrid(height=40, width=20, resolution_m=0.3)
    noise = torch.randn(1, 4, grid.height, grid.width)
    kernel = _blob(BevGrid(height=13, width=13, resolution_m=0.3), 6, 6, sigma_px=2.5)[0, 0]
    kernel = (kernel / kernel.sum()).expand(4, 1, 13, 13)
    feats = F.conv2d(noise, kernel, padding=6, groups=4) * 10  # smooth features
    true = _params(0.6, -0.45, 0.03)
    target = warp_feature_map(feats, true, grid)
    head = RasterSE2Head(4, 16, 2.0, 0.05, pool=1)
    reference = torch.zeros_like(feats)
    opt = torch.optim.Adam(head.parameters(), lr=2e-2)
    for _ in range(250):
        opt.zero_grad()
        loss = (warp_feature_map(feats, head(feats, reference), grid) - target).square().mean()
        loss.backward()
        opt.step()
    with torch.no_grad():
        est = head(feats, reference)[0]
    assert est[:2].tolist() == pytest.approx(true[0, :2].tolist(), abs=0.05)
    assert float(est[2]) == pytest.approx(0.03, abs=0.005)
