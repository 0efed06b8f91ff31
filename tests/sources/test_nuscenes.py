"""nuScenes tables and map expansion, on synthetic files in the documented format (make_nuscenes.py)."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
import types
from pathlib import Path

import numpy as np
import pyproj
import pytest

from priorkit.config import EgoWindow, HdConfig
from priorkit.errors import ConfigError, LogError, MapError
from priorkit.geometry.projection import NUSCENES_ORIGINS
from priorkit.priors.ground_truth import GroundTruthPrior
from priorkit.priors.hd_vector import HdSource, HdVectorPrior
from priorkit.sources.hd_loader import load_hd_map
from priorkit.sources.nuscenes import discretise_arcline_path, official_scene_splits, read_nuscenes_map, read_nuscenes_scenes

_SPEC = importlib.util.spec_from_file_location(
    "make_nuscenes", Path(__file__).resolve().parents[1] / "data" / "nuscenes" / "make_nuscenes.py"
)
mk = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(mk)


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory) -> Path:
    return mk.make_nuscenes(tmp_path_factory.mktemp("nuscenes"))


@pytest.fixture(scope="module")
def scenes(dataroot):
    return read_nuscenes_scenes(dataroot, "v1.0-mini")


def test_scenes_keyframes(scenes):
    assert [s.log_id for s in scenes] == ["scene-0061", "scene-0103"]
    east, west = scenes
    assert len(east) == mk.KEYFRAMES
    np.testing.assert_array_equal(east.frame_index, np.arange(mk.KEYFRAMES))
    assert east.timestamp_ns[0] == mk.T0_US * 1000
    assert np.all(np.diff(east.timestamp_ns) == 500_000_000)  # 2 Hz key frames
    # LIDAR_TOP poses, not the camera's (which sit at the origin, yaw 1 rad).
    np.testing.assert_allclose(east.x_m, 420.0 + mk.SPEED_MPS * 0.5 * np.arange(mk.KEYFRAMES))
    np.testing.assert_allclose(east.y_m, mk.Y0 - mk.LANE_W / 2)
    np.testing.assert_allclose(east.yaw_rad, 0.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(west.yaw_rad), math.pi, atol=1e-9)
    assert east.crs.name == "nuscenes:boston-seaport" and east.frame_source == "log"
    assert east.map_path is not None and east.map_path.name == "boston-seaport.json"


def test_rate_hz_uses_every_lidar_sample_data(dataroot):
    east = read_nuscenes_scenes(dataroot, "v1.0-mini", rate_hz=10.0)[0]
    assert len(east) == 96  # 9.5 s at 10 Hz, from 20 Hz sweeps
    assert np.all(np.diff(east.timestamp_ns) == 100_000_000)


def test_georeference_is_tmerc_k1_at_origin_plus_correction(dataroot):
    lat0, lon0 = NUSCENES_ORIGINS["boston-seaport"]
    plain = read_nuscenes_scenes(dataroot)[0].crs
    lon, lat = plain.to_lonlat(np.array([0.0, 1000.0, 0.0]), np.array([0.0, 0.0, 1000.0]))
    assert lon[0] == pytest.approx(lon0, abs=1e-9) and lat[0] == pytest.approx(lat0, abs=1e-9)
    geod = pyproj.Geod(ellps="WGS84")
    for k in (1, 2):
        _, _, dist = geod.inv(lon[0], lat[0], lon[k], lat[k])
        assert dist == pytest.approx(1000.0, abs=0.01)  # k = 1 at the origin
    corrected = read_nuscenes_scenes(dataroot, corrections={"boston-seaport": (3.0, -2.0, 0.0)})[0]
    lon_c, lat_c = corrected.crs.to_lonlat(np.array([0.0]), np.array([0.0]))
    x, y = plain.to_metric(lon_c, lat_c)
    assert (float(x[0]), float(y[0])) == pytest.approx((3.0, -2.0), abs=1e-6)


def test_official_split_without_and_with_devkit(dataroot, monkeypatch):
    if importlib.util.find_spec("nuscenes") is None:
        assert official_scene_splits("v1.0-mini") is None
        assert read_nuscenes_scenes(dataroot)[0].split[0] is None
    fake = types.ModuleType("nuscenes.utils.splits")
    fake.create_splits_scenes = lambda: {"mini_train": ["scene-0061"], "mini_val": ["scene-0103"], "train": [], "val": []}
    for name in ("nuscenes", "nuscenes.utils"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    monkeypatch.setitem(sys.modules, "nuscenes.utils.splits", fake)
    east, west = read_nuscenes_scenes(dataroot)
    assert set(east.split) == {"train"} and set(west.split) == {"val"}


def test_unknown_location_lists_known_ones(tmp_path):
    root = mk.make_nuscenes(tmp_path, location="mars-olympus")
    with pytest.raises(ConfigError, match="boston-seaport.*singapore"):
        read_nuscenes_scenes(root)


def test_missing_and_broken_tables(tmp_path):
    with pytest.raises(LogError, match="v1.0-mini"):
        read_nuscenes_scenes(tmp_path)
    root = mk.make_nuscenes(tmp_path / "a")
    (root / "v1.0-mini" / "ego_pose.json").unlink()
    with pytest.raises(LogError, match="ego_pose.json"):
        read_nuscenes_scenes(root)
    root = mk.make_nuscenes(tmp_path / "b")
    (root / "v1.0-mini" / "sample.json").write_text("[{")
    with pytest.raises(LogError, match="sample.json"):
        read_nuscenes_scenes(root)


def test_map_layers(dataroot, scenes):
    hd = load_hd_map(scenes[0])
    assert hd.dataset == "nuscenes" and hd.log_id == "scene-0061"
    assert hd.stats["elements"] == {"divider": 3, "ped_crossing": 1, "boundary": 1}
    # The two road segments merge: one rectangle ring, no edge at x = XM.
    coords, offsets = hd.polylines(2)
    ring = coords[offsets[0] : offsets[1]]
    perimeter = np.linalg.norm(np.diff(ring, axis=0), axis=1).sum()
    assert perimeter == pytest.approx(2 * (mk.X1 - mk.X0) + 4 * mk.HALF_ROAD)
    assert ring[:, 0].min() == mk.X0 and ring[:, 0].max() == mk.X1
    # Lane centrelines from the arcline paths, in their direction of travel.
    assert hd.lane_offsets.shape[0] == 5
    first = hd.lane_coords[hd.lane_offsets[0] : hd.lane_offsets[1]]
    assert first[0, 0] == pytest.approx(mk.X0) and first[-1, 0] == pytest.approx(mk.X1)
    # Road centreline = the road divider.
    np.testing.assert_allclose(hd.road_coords[:, 1], mk.Y0)
    # Same parse for the other scene of the location, and with an explicit dataroot.
    assert load_hd_map(scenes[1]).elements is hd.elements
    assert load_hd_map(scenes[1], HdConfig(dataroot=dataroot)).elements is hd.elements


def test_ground_truth_and_prior_at_a_frame(scenes):
    east = scenes[0]
    hd = load_hd_map(east)
    # x = 435 (frame 5), on the eastbound inner lane, 105 m before the crossing; x = 477 (frame 19): the
    # crossing at x = 540..544 is 63 m ahead, outside the window.
    gt, near_gt = GroundTruthPrior(HdSource.from_map(hd, EgoWindow(), east)).extract(np.array([5, 19]))
    ys = sorted(round(float(gt.coords[gt.offsets[k], 1]), 3) for k in range(gt.count))
    dy = mk.LANE_W / 2
    assert np.bincount(gt.classes, minlength=3).tolist() == [3, 0, 2]
    assert ys == sorted([-mk.HALF_ROAD + dy, -mk.LANE_W + dy, dy, mk.LANE_W + dy, mk.HALF_ROAD + dy])
    assert 1 not in near_gt.classes
    west = scenes[1]
    # x = 562 (frame 6), heading west: the crossing is 18..22 m ahead
    source = HdSource.from_map(hd, EgoWindow(), west)
    (gt,) = GroundTruthPrior(source).extract(np.array([6]))
    xing = gt.coords[gt.offsets[np.flatnonzero(gt.classes == 1)[0]] : gt.offsets[np.flatnonzero(gt.classes == 1)[0] + 1]]
    assert xing[:, 0].min() == pytest.approx(18.0) and xing[:, 0].max() == pytest.approx(22.0)
    assert np.allclose(xing[0], xing[-1])  # one closed ring
    (v,) = HdVectorPrior(source).extract(np.array([6]))
    # The two road edges, each 60 m across the window, cut into parts of at most max_polyline_length_m.
    assert (v.classes == 2).all() and len({round(float(y), 3) for y in v.points[:, :, 1].ravel()}) == 2
    lengths = np.linalg.norm(np.diff(v.points, axis=1), axis=2).sum(axis=1)
    assert lengths.sum() == pytest.approx(120.0, abs=1e-3) and lengths.max() <= EgoWindow().max_polyline_length_m + 1e-4


def test_arcline_quarter_circle():
    pts = discretise_arcline_path({"start_pose": [0.0, 0.0, 0.0], "shape": "LSR", "radius": 10.0,
                                   "segment_length": [10.0 * math.pi / 2, 0.0, 0.0]})
    assert pts[-1] == pytest.approx([10.0, 10.0], abs=1e-9)
    np.testing.assert_allclose(np.hypot(pts[:, 0], pts[:, 1] - 10.0), 10.0, atol=1e-9)


def test_malformed_map_names_file_and_element(tmp_path, scenes):
    crs = scenes[0].crs
    good = mk.map_expansion()
    bad = json.loads(json.dumps(good))
    bad["lane_divider"][0]["line_token"] = "line-nope"
    p = tmp_path / "boston-seaport.json"
    p.write_text(json.dumps(bad))
    with pytest.raises(MapError, match=r"boston-seaport\.json.*lane_divider .*line-nope"):
        read_nuscenes_map(p, "boston-seaport", crs)
    bad = json.loads(json.dumps(good))
    del bad["road_segment"][1]["polygon_token"]
    p.write_text(json.dumps(bad))
    with pytest.raises(MapError, match=r"road_segment\[1\]"):
        read_nuscenes_map(p, "boston-seaport", crs)
    bad = json.loads(json.dumps(good))
    del bad["lane"]
    p.write_text(json.dumps(bad))
    with pytest.raises(MapError, match="'lane' is missing"):
        read_nuscenes_map(p, "boston-seaport", crs)
    with pytest.raises(MapError, match="not found"):
        load_hd_map(scenes[0], HdConfig(dataroot=tmp_path / "nowhere"))


def test_lane_frames_on_the_nuscenes_map(scenes):
    from priorkit.sources.lanes import sample_lane_frames

    hd = load_hd_map(scenes[0])
    frames, split = sample_lane_frames(hd, 2.0, split_tile_m=50.0)
    assert split.report()["total"] == 4 * 100  # 4 lanes x 200 m / 2 m
    assert frames.crs.name == "nuscenes:boston-seaport" and frames.frame_source == "lanes"
    east = np.isclose(frames.yaw_rad, 0.0)
    west = np.isclose(np.abs(frames.yaw_rad), math.pi)
    assert (east | west).all()
    assert (frames.y_m[east] < mk.Y0).all() and (frames.y_m[west] > mk.Y0).all()  # right-hand traffic
    assert load_hd_map(frames).elements is hd.elements
