"""Host BEV adapter: priorkit canvas -> MapTR's nuScenes layout (LiDAR frame, x right, y forward,
row 0 at the rear), the worked example of issue 6."""

from __future__ import annotations

import math

import pytest

import torch

from priorkit.model import PRIORKIT_CANVAS, UMPE, UMPEConfig  # noqa: E402
from priorkit.model.bev_layout import NUSCENES_LIDAR_IN_EGO, identity_layout, maptr_nuscenes_layout  # noqa: E402


def test_priorkit_canvas_matches_the_design_pixel_convention() -> None:
    """Pixel (r, c) centre: x = 30 - (r + 0.5)·0.3, y = 15 - (c + 0.5)·0.3."""
    for r, c in [(0, 0), (199, 99), (17, 63)]:
        x, y = PRIORKIT_CANVAS.cell_center_m(r, c)
        assert (x, y) == pytest.approx((30 - (r + 0.5) * 0.3, 15 - (c + 0.5) * 0.3))
        assert PRIORKIT_CANVAS.metric_to_cell(x, y) == pytest.approx((r, c))


def test_maptr_grid_matches_bevformer_reference_points() -> None:
    """BEVFormer: row i -> y = y_min + (i + 0.5)/H · 60, column j -> x = x_min + (j + 0.5)/W · 30."""
    grid = maptr_nuscenes_layout().grid
    assert (grid.height, grid.width, grid.resolution_m) == (200, 100, pytest.approx(0.3))
    for i, j in [(0, 0), (199, 99), (120, 7)]:
        x, y = grid.cell_center_m(i, j)
        assert (x, y) == pytest.approx((-15 + (j + 0.5) * 0.3, -30 + (i + 0.5) * 0.3))


def test_ego_points_go_to_the_lidar_frame() -> None:
    layout = maptr_nuscenes_layout()
    lx = NUSCENES_LIDAR_IN_EGO[0]
    ego = torch.tensor([[10.0, 0.0], [0.0, 5.0], [-3.0, -2.0]], dtype=torch.float64)
    lidar = layout.ego_to_host_points(ego)
    # forward -> +y (minus the LiDAR's lever arm), left -> -x
    expected = torch.tensor([[0.0, 10.0 - lx], [-5.0, -lx], [2.0, -3.0 - lx]], dtype=torch.float64)
    torch.testing.assert_close(lidar, expected)
    torch.testing.assert_close(layout.host_to_ego_points(lidar), ego)


def test_without_lever_arm_the_adapter_is_an_exact_row_flip() -> None:
    layout = maptr_nuscenes_layout(lidar_in_ego=(0.0, 0.0, -math.pi / 2))
    img = torch.randint(0, 256, (2, 3, 200, 100), dtype=torch.uint8)
    for mode in ("nearest", "bilinear"):
        out = layout.canvas_to_host_image(img, mode)
        assert out.dtype == torch.uint8
        torch.testing.assert_close(out, img.flip(-2), rtol=0, atol=0)
    tokens = torch.randn(2, 200 * 100, 4)
    host = layout.canvas_to_host_tokens(tokens, "nearest")
    r, c = 37, 81
    torch.testing.assert_close(host[:, (199 - r) * 100 + c], tokens[:, r * 100 + c])


@pytest.mark.parametrize(("x_m", "y_m"), [(12.0, 4.5), (-20.0, -9.0), (1.5, 13.0)])
def test_a_drawn_point_lands_where_maptr_puts_it(x_m: float, y_m: float) -> None:
    layout = maptr_nuscenes_layout()
    r, c = (round(v) for v in PRIORKIT_CANVAS.metric_to_cell(x_m, y_m))
    x_m, y_m = PRIORKIT_CANVAS.cell_center_m(r, c)  # the drawn pixel's centre
    img = torch.zeros(1, 3, 200, 100, dtype=torch.uint8)
    img[0, :, r, c] = torch.tensor([255, 128, 7], dtype=torch.uint8)
    out = layout.canvas_to_host_image(img, "nearest")
    lidar = layout.ego_to_host_points(torch.tensor([x_m, y_m], dtype=torch.float64))
    i, j = layout.grid.metric_to_cell(float(lidar[0]), float(lidar[1]))
    hits = torch.nonzero(out[0, 0] == 255)
    assert len(hits) >= 1
    for hi, hj in hits.tolist():
        assert abs(hi - i) <= 0.5 + 1e-6 and abs(hj - j) <= 0.5 + 1e-6
    assert set(out[0, :, hits[0, 0], hits[0, 1]].tolist()) == {255, 128, 7}


def test_cells_beyond_the_canvas_front_are_zero() -> None:
    """The LiDAR is 0.94 m ahead of base_link: the host's front 3 rows lie beyond the canvas."""
    layout = maptr_nuscenes_layout()
    out = layout.canvas_to_host_image(torch.full((1, 3, 200, 100), 200, dtype=torch.uint8), "nearest")
    assert int(out[0, 0, -1].max()) == 0  # y = 29.85 m in the LiDAR frame = 30.79 m ahead of base_link
    assert int(out[0, 0, :190].min()) == 200


def test_adapt_batch_and_run_umpe_on_the_host_grid() -> None:
    layout = maptr_nuscenes_layout()
    b, n, p = 2, 3, 11
    batch = {
        "hd_points": torch.randn(b, n, p, 2) * 8, "hd_class": torch.zeros(b, n, dtype=torch.long),
        "hd_mask": torch.ones(b, n, dtype=torch.bool),
        "sd_points": torch.randn(b, n, p, 2) * 8, "sd_class": torch.ones(b, n, dtype=torch.long),
        "sd_mask": torch.ones(b, n, dtype=torch.bool),
        "satellite": torch.randint(0, 256, (b, 3, 200, 100), dtype=torch.uint8),
        "sd_raster": torch.randint(0, 2, (b, 3, 200, 100), dtype=torch.uint8) * 255,
        "present": torch.ones(b, 4, dtype=torch.bool), "log_id": ["a", "b"],
    }
    host = layout.adapt_batch(batch)
    torch.testing.assert_close(host["hd_points"], layout.ego_to_host_points(batch["hd_points"]))
    assert host["hd_mask"] is batch["hd_mask"] and host["log_id"] == ["a", "b"]
    assert set(host["sd_raster"].unique().tolist()) <= {0, 255}  # nearest: palette colours stay exact
    cfg = layout.model_config(UMPEConfig(channels=16, heads=2, encoder_layers=1, dropout=0.0))
    model = UMPE(cfg).eval()
    with torch.no_grad():
        out = model(torch.randn(b, 200 * 100, 16), host)
    assert out.x.shape == (b, 200 * 100, 16) and torch.isfinite(out.x).all()


def test_identity_layout_changes_nothing() -> None:
    layout = identity_layout()
    img = torch.randint(0, 256, (1, 3, 200, 100), dtype=torch.uint8)
    torch.testing.assert_close(layout.canvas_to_host_image(img, "bilinear"), img, rtol=0, atol=0)
    pts = torch.randn(4, 2)
    torch.testing.assert_close(layout.ego_to_host_points(pts), pts)


def test_bad_shapes_raise_value_error() -> None:
    layout = maptr_nuscenes_layout()
    with pytest.raises(ValueError, match="canvas images"):
        layout.canvas_to_host_image(torch.zeros(1, 3, 100, 100, dtype=torch.uint8))
    with pytest.raises(ValueError, match="square cells"):
        maptr_nuscenes_layout(bev_h=100, bev_w=100)
