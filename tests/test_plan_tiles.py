"""plan_tiles (vectorised over a log's frames) against the per-frame rule written out with the scalar
helpers: the same tiles for every frame, in the same order, at any latitude, across the antimeridian."""

from __future__ import annotations

import numpy as np
import pytest

from priorkit.config import EgoWindow, SatelliteConfig
from priorkit.fetch import plan_tiles
from priorkit.geometry.projection import transverse_mercator_crs
from priorkit.geometry.tiles import MAX_LAT_DEG, choose_zoom, choose_zooms, lonlat_to_global_px, tile_range, tiles_in_range
from priorkit.priors.satellite import frame_corners_lonlat


@pytest.mark.parametrize("tile", [256, 512])
@pytest.mark.parametrize("lat0, lon0", [(40.44, -80.0), (60.17, 24.94), (-33.9, 151.2), (0.0, 179.9995), (85.0, 10.0)])
def test_plan_tiles_matches_the_per_frame_rule(tmp_path, tile, lat0, lon0):
    window = EgoWindow()
    crs = transverse_mercator_crs(lat0, lon0)
    rng = np.random.default_rng(3)
    n = 400
    x, y = rng.uniform(-300, 300, n), rng.uniform(-300, 300, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    cfg = SatelliteConfig(tiles="dir:" + str(tmp_path), tile_size_px=tile)
    plan = plan_tiles(cfg, window, crs, x, y, yaw, tmp_path)
    lon, lat = frame_corners_lonlat(window, crs, x, y, yaw)
    expected_all = set()
    outside = 0
    for f in range(n):
        if not abs(lat[f].mean()) < MAX_LAT_DEG - 0.01:
            outside += 1
            assert plan.tiles_for_frame(f) == []
            continue
        z = choose_zoom(float(lat[f].mean()), window.resolution_m, tile)
        gx, gy = lonlat_to_global_px(lon[f], lat[f], z, tile)
        expected = tiles_in_range(z, *tile_range(gx, gy, z, tile, margin_px=1.0))
        assert plan.tiles_for_frame(f) == expected, f
        expected_all.update(expected)
    assert plan.tiles == tuple(sorted(expected_all)) and plan.frames_outside == outside
    assert plan.not_found == len(expected_all)  # an empty folder source: no coverage anywhere


def test_choose_zooms_equals_choose_zoom():
    lat = np.concatenate([np.linspace(-85.05, 85.05, 20001), [0.0, 40.44, 60.17]])
    for tile in (256, 512):
        for res in (0.3, 0.15, 1.0):
            assert choose_zooms(lat, res, tile).tolist() == [choose_zoom(float(v), res, tile) for v in lat]


def test_a_window_across_the_antimeridian_needs_only_its_own_tiles(tmp_path):
    window = EgoWindow()
    crs = transverse_mercator_crs(-17.0, 180.0)  # Fiji: the 180th meridian runs through the ego
    n = 50
    x = np.linspace(-20.0, 20.0, n)
    plan = plan_tiles(SatelliteConfig(tiles="dir:" + str(tmp_path)), window, crs, x, np.zeros(n), np.zeros(n), tmp_path)
    lon, _ = frame_corners_lonlat(window, crs, x, np.zeros(n), np.zeros(n))
    assert (np.ptp(lon, axis=1) < 0.01).all()  # continuous corners, not -180 .. 180
    z = plan.zooms[0]
    for f in range(n):
        tiles = plan.tiles_for_frame(f)
        assert 1 <= len(tiles) <= 4 and all(0 <= t[1] < 2**z for t in tiles)
    assert {t[1] for t in plan.tiles} >= {0, 2**z - 1}  # both sides of the meridian, wrapped
