"""Frames sampled along the HD map's lane centrelines."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely

from priorkit.config import EgoWindow
from priorkit.errors import ConfigError
from priorkit.geometry.projection import transverse_mercator_crs
from priorkit.priors.ground_truth import GroundTruthPrior
from priorkit.priors.hd_vector import HdSource
from priorkit.sources.av2 import read_av2_log
from priorkit.sources.hd_loader import load_hd_map
from priorkit.sources.hd_map import HdMap
from priorkit.sources.lanes import lane_frames, sample_lane_frames, sample_lane_poses

LOG = Path(__file__).resolve().parents[2] / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


@pytest.fixture(scope="module")
def hd():
    return load_hd_map(read_av2_log(LOG))


def test_thousands_of_distinct_frames_on_the_lanes(hd):
    x, y, yaw, lane = sample_lane_poses(hd, 2.0)
    assert x.shape[0] > 2000
    keys = np.unique(np.column_stack([np.round(x, 2), np.round(y, 2), np.round(yaw, 2)]), axis=0)
    assert keys.shape[0] == x.shape[0]
    lines = [shapely.LineString(hd.lane_coords[hd.lane_offsets[i] : hd.lane_offsets[i + 1]]) for i in range(len(hd.lane_offsets) - 1)]
    d = shapely.distance(np.asarray(lines, dtype=object)[lane], shapely.points(np.column_stack([x, y])))
    assert d.max() < 1e-6
    # Heading = the tangent of the centreline at the sample.
    step = 0.05
    for i in range(0, x.shape[0], 97):
        line = lines[lane[i]]
        s = line.project(shapely.Point(x[i], y[i]))
        ahead = line.interpolate(min(s + step, line.length))
        behind = line.interpolate(max(s - step, 0.0))
        t = np.arctan2(ahead.y - behind.y, ahead.x - behind.x)
        assert abs((yaw[i] - t + np.pi) % (2 * np.pi) - np.pi) < 0.05


def test_spacing(hd):
    n2 = sample_lane_poses(hd, 2.0)[0].shape[0]
    n4 = sample_lane_poses(hd, 4.0)[0].shape[0]
    assert 1.7 < n2 / n4 < 2.1
    with pytest.raises(ConfigError, match="lane_spacing_m"):
        sample_lane_poses(hd, 0.0)


def test_lane_frames_fields_and_split(hd):
    window = EgoWindow()
    frames, split = sample_lane_frames(hd, 2.0, window=window, split_seed=2)
    assert frames.frame_source == "lanes" and frames.log_id.endswith("-lanes")
    assert frames.crs == hd.crs and frames.map_path == hd.source_path
    np.testing.assert_array_equal(frames.frame_index, np.arange(len(frames)))
    lon, lat = hd.crs.to_lonlat(frames.x_m, frames.y_m)
    np.testing.assert_allclose(frames.lon_deg, lon)
    np.testing.assert_allclose(frames.lat_deg, lat)
    report = split.report()
    assert report["train"] == int((frames.split == "train").sum()) and report["val"] == int((frames.split == "val").sum())
    assert report["train"] + report["val"] + report["dropped"] == report["total"] == len(frames) + report["dropped"]
    assert report["train"] > 200 and report["val"] > 100
    # No kept frame's window holds a point where the archive's crop cuts a lane (its road would seem to end).
    assert hd.cut_points.shape[0] > 0
    for i in range(len(frames)):
        c, sn = np.cos(frames.yaw_rad[i]), np.sin(frames.yaw_rad[i])
        d = hd.cut_points - [frames.x_m[i], frames.y_m[i]]
        ex, ey = d @ np.array([c, sn]), d @ np.array([-sn, c])
        assert not ((np.abs(ex) <= 30) & (np.abs(ey) <= 15)).any()
    tr, va = frames.split == "train", frames.split == "val"
    d = np.hypot(frames.x_m[tr][:, None] - frames.x_m[va][None], frames.y_m[tr][:, None] - frames.y_m[va][None])
    assert d.min() >= 2 * window.half_diagonal_m
    # Every lane frame is inside the map and has ground truth.
    gt = GroundTruthPrior(HdSource.from_map(hd, window, frames))
    assert all(e.count > 0 for e in gt.extract(np.arange(0, len(frames), 50)))
    assert len(lane_frames(hd, 2.0, split_seed=2)) == len(frames)


def test_two_way_lanes_give_both_directions():
    crs = transverse_mercator_crs(40.0, -80.0)
    road = np.array([[0.0, 0.0], [100.0, 0.0]])
    hd = HdMap.from_layers(
        dataset="synthetic", name="t", source_path=Path("t.json"), crs=crs, dividers=[], ped_crossings=[],
        boundaries=[], lanes=[road, road + [0.0, 10.0]], lane_two_way=[True, False], lane_ids=["a", "b"],
        roads=[], drivable=shapely.box(0, -5, 100, 15), attribution=(),
    )
    x, y, yaw, lane = sample_lane_poses(hd, 10.0)
    assert x.shape[0] == 30
    assert sorted(np.round(yaw[lane == 0], 6).tolist()) == [-np.round(np.pi, 6)] * 10 + [0.0] * 10
    assert (yaw[lane == 1] == 0).all()
    np.testing.assert_allclose(np.sort(x[lane == 1]), np.arange(0.0, 100.0, 10.0))


def test_official_split_overrides_the_area_split(hd):
    frames, split = sample_lane_frames(hd, 4.0, official_split="val")
    assert set(frames.split) == {"val"} and split.report()["dropped"] == 0


def test_lane_frames_for_log_from_config(hd, tmp_path):
    import importlib.util

    from priorkit.config import FramesConfig
    from priorkit.errors import LogError
    from priorkit.sources.lanes import lane_frames_for_log

    cfg = FramesConfig(source="lanes", logs=(LOG,), lane_spacing_m=4.0, split_seed=2)
    [(frames, report)] = lane_frames_for_log(LOG, cfg)
    assert frames.log_id == f"{LOG.name}-lanes" and report["train"] + report["val"] == len(frames)
    spec = importlib.util.spec_from_file_location("make_nuscenes_lanes", Path(__file__).resolve().parents[1] / "data/nuscenes/make_nuscenes.py")
    mk = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mk)
    root = mk.make_nuscenes(tmp_path / "ns")
    [(ns, ns_report)] = lane_frames_for_log(root, cfg)
    assert ns.log_id == "boston-seaport-lanes" and ns_report["total"] == 4 * 50
    with pytest.raises(LogError):
        lane_frames_for_log(tmp_path / "nothing", cfg)
