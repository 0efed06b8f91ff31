"""align: the OSM ↔ HD offset, recovered on a known shift and measured on the real Pittsburgh log."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from priorkit.align import AlignError, estimate_offset
from priorkit.sources.av2 import read_av2_log
from priorkit.sources.hd_loader import load_hd_map
from priorkit.sources.osm import OsmRoads, project_roads, read_osm_roads

DATA = Path(__file__).resolve().parents[1] / "examples/pittsburgh/data"
LOG = DATA / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


@pytest.fixture(scope="module")
def log():
    frames = read_av2_log(LOG)
    return frames, load_hd_map(frames)


def _roads_from(hd, coords: np.ndarray, offsets: np.ndarray) -> OsmRoads:
    lon, lat = hd.crs.to_lonlat(coords[:, 0], coords[:, 1])
    n = offsets.shape[0] - 1
    return OsmRoads(
        path=Path("synthetic.osm"), lonlat=np.column_stack([lon, lat]), offsets=offsets.astype(np.int64),
        sd_class=np.full(n, 4, np.int8), way_id=np.arange(n, dtype=np.int64),
        bounds_lonlat=(float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max())),
        bounds_source="nodes", skipped_short=0, dropped=0, split_missing=0,
    )


def _apply(res, p: np.ndarray) -> np.ndarray:
    c = np.array([res.centre_x_m, res.centre_y_m])
    r = np.array([[math.cos(res.dtheta_rad), -math.sin(res.dtheta_rad)], [math.sin(res.dtheta_rad), math.cos(res.dtheta_rad)]])
    return (p - c) @ r.T + c + [res.dx_m, res.dy_m]


def test_recovers_a_known_offset(log):
    _, hd = log
    c = hd.road_coords.mean(axis=0)
    theta, d = math.radians(0.8), np.array([2.5, -1.5])
    r = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    moved = (hd.road_coords - c) @ r.T + c + d
    network = project_roads(_roads_from(hd, moved, hd.road_offsets), hd.crs)
    res = estimate_offset(network, hd)
    assert res.converged and res.matched > 0.9 * res.samples
    probe = np.array([[1300.0, 0.0], [1650.0, 350.0], [1475.0, 235.0]])
    np.testing.assert_allclose(_apply(res, probe), (probe - c) @ r.T + c + d, atol=0.05)
    assert res.residual_rms_m < 0.05 and res.residual_before_rms_m > 1.0
    assert res.sigma_dx_m < 0.05 and res.sigma_dtheta_rad < 1e-3
    # As a nuScenes correction on top of a previous one: composing maps the same points.
    prev = (10.0, -4.0, 0.01)
    new = res.as_correction(prev)

    def place(corr, p):
        rr = np.array([[math.cos(corr[2]), -math.sin(corr[2])], [math.sin(corr[2]), math.cos(corr[2])]])
        return p @ rr.T + corr[:2]

    np.testing.assert_allclose(place(new, probe), place(prev, _apply(res, probe)), atol=1e-9)


def test_lane_centrelines_are_not_road_centrelines(log):
    """Matching OSM made of the HD *lane* centrelines would be off by half a road; road centrelines sit
    between the directions of traffic."""
    _, hd = log
    assert hd.road_offsets.shape[0] - 1 < hd.lane_offsets.shape[0] - 1


def test_real_pittsburgh_log(log):
    frames, hd = log
    network = project_roads(read_osm_roads(DATA / "pittsburgh.osm.pbf"), frames.crs)
    res = estimate_offset(network, hd)
    out = res.to_json()
    json.dumps(out, allow_nan=False)
    assert res.converged
    assert res.matched > 0.8 * res.samples
    assert math.hypot(res.dx_m, res.dy_m) < 5.0 and abs(res.dtheta_rad) < math.radians(2)
    assert res.residual_rms_m < res.residual_before_rms_m and res.residual_rms_m < 3.0
    assert all(np.isfinite([res.sigma_dx_m, res.sigma_dy_m, res.sigma_dtheta_rad]))
    assert 0 < res.sigma_dx_m < 2.0 and 0 < res.sigma_dy_m < 2.0


def test_no_osm_road_near_the_map(log):
    _, hd = log
    far = hd.road_coords + 50_000.0
    network = project_roads(_roads_from(hd, far, hd.road_offsets), hd.crs)
    with pytest.raises(AlignError, match="OSM"):
        estimate_offset(network, hd)


def test_a_single_straight_road_leaves_the_along_track_axis_unconstrained(tmp_path):
    import importlib.util

    from priorkit.sources.nuscenes import read_nuscenes_scenes

    spec = importlib.util.spec_from_file_location("make_nuscenes_align", Path(__file__).resolve().parent / "data/nuscenes/make_nuscenes.py")
    mk = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mk)
    frames = read_nuscenes_scenes(mk.make_nuscenes(tmp_path))[0]
    hd = load_hd_map(frames)
    # OSM: the road divider, 1.2 m to the left of where the map has it.
    moved = hd.road_coords + [0.0, 1.2]
    res = estimate_offset(project_roads(_roads_from(hd, moved, hd.road_offsets), hd.crs), hd)
    assert res.dy_m == pytest.approx(1.2, abs=1e-3)
    assert res.dtheta_rad == pytest.approx(0.0, abs=1e-5)
    assert math.isinf(res.sigma_dx_m) and math.isfinite(res.sigma_dy_m)
    out = res.to_json()
    assert out["sigma_dx_m"] is None
    json.dumps(out, allow_nan=False)
