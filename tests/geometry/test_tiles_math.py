"""Web Mercator tile math: hand-worked numbers, round trips, the corner range and the half-pixel affine."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from priorkit.geometry.tiles import (
    EQUATOR_RES_256_M,
    affine_fit,
    canvas_corners_uv,
    choose_zoom,
    global_px_to_lonlat,
    ground_resolution_m,
    lonlat_to_global_px,
    tile_range,
    tiles_in_range,
)


def test_equator_resolution_constant_matches_the_design():
    assert EQUATOR_RES_256_M == pytest.approx(156543.034, abs=5e-4)
    assert ground_resolution_m(0.0, 0, 256) == pytest.approx(156543.034, abs=5e-4)
    assert ground_resolution_m(0.0, 0, 512) == pytest.approx(156543.034 / 2, abs=5e-4)


@pytest.mark.parametrize(
    "lat, tile, expected_zoom, expected_res",
    [
        # 156543.034 * cos(40.44°) = 119,149 m/px at z0; / 2^19 = 0.2272 (z18 gives 0.4545 > 0.3)
        (40.44, 256, 19, 0.22725),
        (40.44, 512, 18, 0.22725),
        # 156543.034 * cos(60.17°) = 77,878; / 2^18 = 0.2970 <= 0.3: z18 is already fine enough
        (60.17, 256, 18, 0.29705),
        (60.17, 512, 17, 0.29705),
        # equator: z18 = 0.5972, z19 = 0.2986
        (0.0, 256, 19, 0.29858),
        (0.0, 512, 18, 0.29858),
    ],
)
def test_zoom_choice_hand_worked(lat, tile, expected_zoom, expected_res):
    z = choose_zoom(lat, 0.3, tile)
    assert z == expected_zoom
    assert ground_resolution_m(lat, z, tile) == pytest.approx(expected_res, abs=1e-4)
    assert ground_resolution_m(lat, z, tile) <= 0.3 < ground_resolution_m(lat, z - 1, tile)


def test_zoom_at_an_exact_boundary_takes_the_coarser_level():
    # resolution exactly equal to zoom 17's at the equator for 256 px tiles: 17 is "at least as fine".
    res = EQUATOR_RES_256_M / 2**17
    assert choose_zoom(0.0, res, 256) == 17
    assert choose_zoom(0.0, res * (1 - 1e-12), 256) == 18


@settings(max_examples=200, deadline=None)
@given(
    lat=st.floats(-85.0, 85.0),
    res=st.floats(0.05, 50.0),
    tile=st.sampled_from([256, 512]),
)
def test_zoom_is_the_coarsest_fine_enough(lat, res, tile):
    z = choose_zoom(lat, res, tile)
    assert ground_resolution_m(lat, z, tile) <= res or z == 22
    if z > 0 and z < 22:
        assert ground_resolution_m(lat, z - 1, tile) > res


def test_known_global_pixels():
    # lon -180 / lat 0 / lon 0 at zoom 1, 256 px: world is 512 px wide.
    gx, gy = lonlat_to_global_px(np.array([-180.0, 0.0, 180.0]), np.array([0.0, 0.0, 0.0]), 1, 256)
    np.testing.assert_allclose(gx, [0.0, 256.0, 512.0])
    np.testing.assert_allclose(gy, [256.0, 256.0, 256.0])
    _, gy_top = lonlat_to_global_px(0.0, 85.05112877980659, 0, 256)
    assert float(gy_top) == pytest.approx(0.0, abs=1e-6)
    # 512 px tiles are 256 px tiles at zoom + 1
    a = lonlat_to_global_px(-80.0, 40.44, 18, 512)
    b = lonlat_to_global_px(-80.0, 40.44, 19, 256)
    np.testing.assert_allclose(a, b)
    # Pittsburgh at z18/256: tile (x, y) by the slippy-map formula
    gx, gy = lonlat_to_global_px(-80.0, 40.44, 18, 256)
    n = 2**18
    x_tile = int((-80.0 + 180) / 360 * n)
    lat = math.radians(40.44)
    y_tile = int((1 - math.log(math.tan(lat) + 1 / math.cos(lat)) / math.pi) / 2 * n)
    assert (int(gx // 256), int(gy // 256)) == (x_tile, y_tile)


@settings(max_examples=200, deadline=None)
@given(lon=st.floats(-179.9, 179.9), lat=st.floats(-85.0, 85.0), z=st.integers(0, 22), tile=st.sampled_from([256, 512]))
def test_round_trip(lon, lat, z, tile):
    gx, gy = lonlat_to_global_px(lon, lat, z, tile)
    lon2, lat2 = global_px_to_lonlat(gx, gy, z, tile)
    assert float(lon2) == pytest.approx(lon, abs=1e-9)
    assert float(lat2) == pytest.approx(lat, abs=1e-9)


def test_tile_range_adds_one_pixel_of_margin():
    # corners strictly inside tile (10, 20) but 0.5 px from its left edge: the margin pulls in tile 9.
    gx = np.array([10 * 256 + 0.5, 10 * 256 + 100.0])
    gy = np.array([20 * 256 + 50.0, 20 * 256 + 60.0])
    assert tile_range(gx, gy, 12, 256) == (9, 20, 10, 20)
    gx2 = np.array([10 * 256 + 1.5, 10 * 256 + 100.0])
    assert tile_range(gx2, gy, 12, 256) == (10, 20, 10, 20)
    # right edge: 254.5 + 1 stays inside, 255.5 + 1 crosses
    assert tile_range(np.array([10 * 256 + 254.0]), gy, 12, 256)[2] == 10
    assert tile_range(np.array([10 * 256 + 255.5]), gy, 12, 256)[2] == 11
    # rows clamp to the world, columns wrap when addressed
    assert tile_range(np.array([5.0]), np.array([0.2]), 3, 256)[1] == 0
    assert tiles_in_range(3, -1, 0, 0, 0) == [(3, 7, 0), (3, 0, 0)]


def test_affine_fit_subtracts_the_half_pixel():
    h, w = 200, 100
    uv = canvas_corners_uv(h, w)
    # a canvas laid on global pixels 1:1, offset by (1000, 2000): corners at pixel edges
    dst = uv + 0.5 + np.array([1000.0, 2000.0])
    m = affine_fit(uv, dst, origin_px=(1000.0, 2000.0))
    # canvas pixel (0, 0)'s centre (u=v=0) lies on global pixel centre (1000.5, 2000.5) = mosaic index (0, 0)
    np.testing.assert_allclose(m, [[1, 0, 0], [0, 1, 0]], atol=1e-12)
    m2 = affine_fit(uv, dst, origin_px=(990.0, 1990.0))
    np.testing.assert_allclose(m2 @ np.array([0.0, 0.0, 1.0]), [10.0, 10.0], atol=1e-12)
