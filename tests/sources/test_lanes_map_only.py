"""``source = "lanes"`` on Argoverse 2 maps without poses: a bare map archive or a map folder."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from priorkit.config import config_from_dict
from priorkit.errors import LogError
from priorkit.pipeline import extract
from priorkit.pipeline.frames import iter_log_frames

ROOT = Path(__file__).parents[2]
LOG = ROOT / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
MAP = LOG / "map" / "log_map_archive_adcf7d18-0510-35b0-a2fa-b4cea13a6d76____PIT_city_57819.json"


def _lanes(entry: Path, **frames) -> list:
    cfg = config_from_dict({"frames": {"source": "lanes", "logs": [str(entry)], "lane_spacing_m": 4.0, **frames}})
    return list(iter_log_frames(cfg))


def test_bare_map_archive_gives_the_same_lane_frames_as_its_log(tmp_path):
    bare = tmp_path / MAP.name
    shutil.copyfile(MAP, bare)
    [from_log] = _lanes(LOG)
    [from_map] = _lanes(bare)
    assert not isinstance(from_map, Exception), from_map
    assert from_map.log_id == from_log.log_id == f"{LOG.name}-lanes"
    assert from_map.crs == from_log.crs and from_map.crs.name == "av2:PIT"
    np.testing.assert_array_equal(from_map.x_m, from_log.x_m)
    np.testing.assert_array_equal(from_map.yaw_rad, from_log.yaw_rad)
    assert from_map.split.tolist() == from_log.split.tolist()
    assert from_map.source_path == bare and from_map.map_path == bare


def test_map_folder_without_poses_and_the_city_from_config(tmp_path):
    folder = tmp_path / "static-map"
    (folder / "map").mkdir(parents=True)
    shutil.copyfile(MAP, folder / "map" / MAP.name)
    [frames] = _lanes(folder)
    assert not isinstance(frames, Exception), frames
    assert len(frames) > 100 and frames.crs.name == "av2:PIT"
    # A map whose name does not say its city: [frames] city does.
    plain = tmp_path / "plain" / "log_map_archive_somewhere.json"
    plain.parent.mkdir()
    shutil.copyfile(MAP, plain)
    [err] = _lanes(plain)
    assert isinstance(err, LogError) and "cannot tell the city" in str(err) and "[frames] city" in str(err)
    [ok] = _lanes(plain, city="PIT")
    assert not isinstance(ok, Exception) and ok.log_id == "somewhere-lanes"
    np.testing.assert_array_equal(ok.x_m, frames.x_m)
    # City names work as well as codes.
    [ok2] = _lanes(plain, city="pittsburgh")
    assert ok2.crs == ok.crs


def _tiny_map(tmp_path: Path) -> Path:
    """The demo map cut down to one lane segment shorter than the window: every pose sees its cut ends."""
    data = json.loads(MAP.read_text())
    lanes = data["lane_segments"]

    def length(seg):
        pts = np.array([(p["x"], p["y"]) for p in seg["left_lane_boundary"]])
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())

    lid = next(k for k, v in lanes.items() if 15.0 < length(v) < 40.0 and not v.get("is_intersection"))
    data["lane_segments"] = {lid: lanes[lid]}
    data["pedestrian_crossings"] = {}
    path = tmp_path / "log_map_archive_tiny____PIT_city_1.json"
    path.write_text(json.dumps(data))
    return path


def test_every_pose_at_a_crop_cut_says_so(tmp_path):
    tiny = _tiny_map(tmp_path)
    cfg = config_from_dict({"frames": {"source": "lanes", "logs": [str(tiny)], "lane_spacing_m": 1.0}, "hd": {}})
    [item] = list(iter_log_frames(cfg))
    assert isinstance(item, LogError)
    msg = str(item)
    assert str(tiny) in msg and "every one of the" in msg and "crop cuts a lane" in msg
    assert "60 m x 30 m window" in msg and "configured rate" not in msg
    report = extract(cfg, tmp_path / "out")
    assert not report.ok
    [failure] = report.failures
    assert "crop cuts a lane" in failure["error"] and "configured rate" not in failure["error"]


def test_bare_map_extracts_end_to_end(tmp_path):
    bare = tmp_path / MAP.name
    shutil.copyfile(MAP, bare)
    cfg = config_from_dict({"frames": {"source": "lanes", "logs": [str(bare)], "lane_spacing_m": 8.0}, "hd": {},
                            "output": {"frames_per_shard": 10000}})
    report = extract(cfg, tmp_path / "out")
    assert report.ok, report.failures
    assert report.frames_written > 50
    assert report.presence["hd"].get("present", 0) == report.frames_written
    assert report.presence["gt"].get("present", 0) == report.frames_written


def test_folder_with_two_maps_is_an_error_naming_them(tmp_path):
    for name in ("log_map_archive_a____PIT_city_1.json", "log_map_archive_b____PIT_city_2.json"):
        shutil.copyfile(MAP, tmp_path / name)
    [err] = _lanes(tmp_path)
    assert isinstance(err, LogError) and "2 map archives" in str(err)
