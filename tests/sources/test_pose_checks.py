"""Wrong poses fail loudly: the real Argoverse 2 log, the demo GPS drive and the nuScenes fixture, mutated.

Each test reproduces one way the round-1 readers let a wrong pose through (issue 10, item 6); the damaged
copies are written by ``tests/data/bad_inputs.py`` from the real files.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import sys
from pathlib import Path

import numpy as np
import pytest

from priorkit.errors import InputError, LogError
from priorkit.sources.av2 import read_av2_log
from priorkit.sources.logs import read_gps_log
from priorkit.sources.nuscenes import read_nuscenes_scenes
from priorkit.sources.pose_checks import (
    MAX_POSE_RATE_HZ,
    QUATERNION_NORM_TOLERANCE,
    check_time_unit,
    dedupe_timestamps,
    likely_time_unit,
)

ROOT = Path(__file__).parents[2]
sys.path.insert(0, str(ROOT / "tests" / "data"))
import bad_inputs as bad  # noqa: E402

_SPEC = importlib.util.spec_from_file_location("make_nuscenes_checks", ROOT / "tests/data/nuscenes/make_nuscenes.py")
mk = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(mk)


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


# ------------------------------------------------------------------------------------------ Argoverse 2


def test_real_av2_log_reads_unchanged_and_quietly(caplog):
    caplog.set_level(logging.WARNING)
    frames = read_av2_log(bad.AV2_LOG)
    assert len(frames) == 160 and frames.frame_index.tolist() == list(range(160))
    assert _warnings(caplog) == []
    # Its 245 pairs of poses 1 to 4 ns apart are distinct timestamps, not duplicates.
    ts = np.sort(bad.av2_table().column("timestamp_ns").to_numpy())
    assert np.diff(ts).min() == 1


def test_av2_timestamp_with_two_poses_is_refused_naming_it_and_its_rows(tmp_path):
    log_dir = bad.write_av2_conflicting_duplicates(tmp_path)
    table = bad.av2_table()
    first_row = int(bad.av2_frame_rows(table)[0])
    t0 = int(table.column("timestamp_ns").to_numpy()[first_row])
    with pytest.raises(LogError) as exc:
        read_av2_log(log_dir)
    msg = str(exc.value)
    assert "city_SE3_egovehicle.feather" in msg
    assert f"timestamp {t0} appears in row 0 and row {35 + first_row} with different poses (tx_m " in msg
    assert "35 timestamp(s) in all" in msg and "remove the wrong rows" in msg
    assert isinstance(exc.value, InputError)


def test_av2_exact_duplicate_rows_are_dropped_with_a_count(tmp_path, caplog):
    caplog.set_level(logging.WARNING)
    frames = read_av2_log(bad.write_av2_exact_duplicates(tmp_path))
    clean = read_av2_log(bad.AV2_LOG)
    for name in ("frame_index", "timestamp_ns", "x_m", "y_m", "yaw_rad"):
        np.testing.assert_array_equal(getattr(frames, name), getattr(clean, name))
    assert any("dropped 35 exact duplicate row(s)" in w and "2637 pose(s) kept" in w for w in _warnings(caplog))


@pytest.mark.parametrize(("scale", "says"), [(0.0, "all zero"), (2.0, "norm 2;"), (1.01, "norm 1.01")])
def test_av2_quaternion_off_unit_norm_is_refused(tmp_path, scale, says):
    table = bad.av2_table()
    row = int(bad.av2_frame_rows(table)[17])
    with pytest.raises(LogError) as exc:
        read_av2_log(bad.write_av2_bad_quaternion(tmp_path, frame=17, scale=scale))
    msg = str(exc.value)
    assert f"row {row} (timestamp " in msg and says in msg and "1 of 2637 row(s)" in msg
    assert f"more than {QUATERNION_NORM_TOLERANCE:g}" in msg


def test_av2_quaternion_within_tolerance_reads(tmp_path):
    frames = read_av2_log(bad.write_av2_bad_quaternion(tmp_path, frame=17, scale=1.0 + QUATERNION_NORM_TOLERANCE / 2))
    np.testing.assert_allclose(frames.yaw_rad, read_av2_log(bad.AV2_LOG).yaw_rad, atol=1e-12)


@pytest.mark.parametrize(("ns_per_unit", "unit", "factor"), [(1_000_000, "milliseconds", "1,000,000"), (1_000_000_000, "seconds", "1,000,000,000")])
def test_av2_timestamps_not_in_nanoseconds_are_refused(tmp_path, ns_per_unit, unit, factor):
    with pytest.raises(LogError) as exc:
        read_av2_log(bad.write_av2_time_unit(tmp_path, ns_per_unit))
    msg = str(exc.value)
    assert f"looks like {unit}; convert to nanoseconds (multiply by {factor})" in msg
    assert "2637 poses span" in msg and "city_SE3_egovehicle.feather" in msg
    if unit == "milliseconds":
        assert "they give 1 frame(s) at 10 Hz" in msg  # instead of 160


# ---------------------------------------------------------------------------------------------- GPS logs


def test_demo_gps_drive_reads_quietly(caplog):
    caplog.set_level(logging.WARNING)
    assert len(read_gps_log(bad.GPS_DRIVE)) == 160
    assert _warnings(caplog) == []


def test_gps_lat_lon_swapped_in_range_is_refused(tmp_path):
    with pytest.raises(LogError, match=r"swapped.csv: the heading disagrees with the direction of travel .* latitude and longitude look swapped: swap the lat and lon columns"):
        read_gps_log(bad.write_gps_swapped(tmp_path / "swapped.csv"))


def test_gps_lat_lon_swapped_out_of_range_says_so(tmp_path):
    c = bad.gps_columns()
    c["lon"] = c["lon"] - 42.3  # the same drive moved to lon -122.3 (|lon| > 90)
    c["lat"], c["lon"] = c["lon"].copy(), c["lat"].copy()
    path = bad.write_gps_csv(tmp_path / "oakland_swapped.csv", c)
    with pytest.raises(LogError, match=r"row 0 \(line 2\) has lat/lon out of range .*160 row\(s\) in all: latitude and longitude look swapped"):
        read_gps_log(path)


def test_gps_out_of_range_not_swapped(tmp_path):
    c = bad.gps_columns()
    c["lat"][3] = 140.0
    c["lon"][3] = 120.0
    with pytest.raises(LogError, match=r"row 3 \(line 5\) has lat/lon out of range \(140.0, 120.0\); 1 row\(s\) in all: latitude must be"):
        read_gps_log(bad.write_gps_csv(tmp_path / "range.csv", c))


def test_gps_heading_in_radians_is_refused(tmp_path):
    with pytest.raises(LogError, match=r"radians.csv: the heading disagrees .* by a median 69° .* it looks like radians: write heading_deg in degrees"):
        read_gps_log(bad.write_gps_heading_radians(tmp_path / "radians.csv"))


def test_gps_heading_counter_clockwise_from_east_is_refused(tmp_path):
    with pytest.raises(LogError, match="looks like a yaw counter-clockwise from east"):
        read_gps_log(bad.write_gps_heading_ccw_from_east(tmp_path / "ccw.csv"))


def test_gps_constant_heading_is_refused(tmp_path):
    c = bad.gps_columns()
    c["heading_deg"][:] = 200.0
    with pytest.raises(LogError, match="a constant heading usually means the receiver gave none"):
        read_gps_log(bad.write_gps_csv(tmp_path / "constant.csv", c))


def test_gps_little_motion_with_small_headings_warns(tmp_path, caplog):
    caplog.set_level(logging.WARNING)
    c = {k: v[:20] for k, v in bad.gps_columns().items()}  # the first 2 s: the car barely moves
    c["heading_deg"] = np.radians(c["heading_deg"])
    assert len(read_gps_log(bad.write_gps_csv(tmp_path / "still.csv", c))) == 20
    assert any("within ±2π" in w and "if these are radians" in w for w in _warnings(caplog))


def test_gps_milliseconds_as_nanoseconds_are_refused(tmp_path):
    path = bad.write_gps_ms_as_ns(tmp_path / "ms.csv")
    with pytest.raises(LogError, match=r"ms.csv: 160 poses span 15,900 nanoseconds.*looks like milliseconds; convert to nanoseconds \(multiply by 1,000,000\).*give 1 frame\(s\) at 10 Hz"):
        read_gps_log(path, rate_hz=10.0)


def test_gps_epoch_milliseconds_in_a_seconds_column_are_refused(tmp_path):
    c = bad.gps_columns()
    c["timestamp_s"] = 1_700_000_000_000.0 + c["timestamp_s"] * 1000.0
    with pytest.raises(LogError, match=r"do not fit in nanoseconds .* look like milliseconds; convert them to seconds \(divide by 1,000\)"):
        read_gps_log(bad.write_gps_csv(tmp_path / "epoch_ms.csv", c))


def test_gps_sparse_seconds_warn(tmp_path, caplog):
    caplog.set_level(logging.WARNING)
    c = bad.gps_columns()
    c["timestamp_s"] = c["timestamp_s"] * 1000.0  # milliseconds written as seconds: a fix every 100 s
    assert len(read_gps_log(bad.write_gps_csv(tmp_path / "sparse.csv", c))) == 160
    assert any("one fix every 100 s" in w for w in _warnings(caplog))


def test_gps_exact_duplicate_rows_are_dropped_with_a_count(tmp_path, caplog):
    caplog.set_level(logging.WARNING)
    frames = read_gps_log(bad.write_gps_duplicates(tmp_path / "dups.csv", exact=True))
    clean = read_gps_log(bad.GPS_DRIVE)
    np.testing.assert_array_equal(frames.x_m, clean.x_m)
    np.testing.assert_array_equal(frames.yaw_rad, clean.yaw_rad)
    assert any("dups.csv: dropped 10 exact duplicate row(s)" in w for w in _warnings(caplog))


def test_gps_timestamp_with_two_fixes_is_refused_naming_rows_and_lines(tmp_path):
    with pytest.raises(LogError, match=r"timestamp 0 appears in row 0 \(line 2\) and row 160 \(line 162\) with different poses \(lat 40.4435 vs 40.444\); 10 timestamp\(s\) in all"):
        read_gps_log(bad.write_gps_duplicates(tmp_path / "two.csv", exact=False))


def test_gps_null_island_fix_is_refused(tmp_path):
    with pytest.raises(LogError, match=r"row 40 \(line 42\) is at lat = lon = 0, the usual marker of a fix the receiver did not have"):
        read_gps_log(bad.write_gps_null_island(tmp_path / "null.csv"))


# ------------------------------------------------------------------------------------------------ nuScenes


def _nuscenes_with(root: Path, mutate) -> Path:
    mk.make_nuscenes(root)
    folder = root / mk.VERSION
    tables = {p.stem: json.loads(p.read_text()) for p in folder.glob("*.json")}
    mutate(tables)
    for name, records in tables.items():
        (folder / f"{name}.json").write_text(json.dumps(records))
    return root


def test_nuscenes_fixture_reads_as_before(tmp_path, caplog):
    caplog.set_level(logging.WARNING)
    root = mk.make_nuscenes(tmp_path)
    assert [len(s) for s in read_nuscenes_scenes(root)] == [mk.KEYFRAMES, mk.KEYFRAMES]
    assert [len(s) for s in read_nuscenes_scenes(root, rate_hz=10.0)] == [96, 96]
    assert _warnings(caplog) == []


def test_nuscenes_zero_rotation_is_refused(tmp_path):
    def zero(t):
        key = next(sd for sd in t["sample_data"] if sd["sample_token"] == "sample-1-003" and sd["is_key_frame"] and sd["calibrated_sensor_token"] == "calib-lidar")
        pose = next(p for p in t["ego_pose"] if p["token"] == key["ego_pose_token"])
        pose["rotation"] = [0.0, 0.0, 0.0, 0.0]

    root = _nuscenes_with(tmp_path, zero)
    with pytest.raises(LogError, match=r"scene scene-0103, ego_pose.json: ego_pose ego-\d+ \(timestamp \d+\) has the quaternion .* all zero"):
        read_nuscenes_scenes(root)


@pytest.mark.parametrize(("scale", "unit", "conversion"), [(1e-3, "milliseconds", "multiply by 1,000"), (1e3, "nanoseconds", "divide by 1,000")])
def test_nuscenes_timestamps_not_in_microseconds_are_refused(tmp_path, scale, unit, conversion):
    def rescale(t):
        for name in ("sample", "sample_data", "ego_pose"):
            for rec in t[name]:
                rec["timestamp"] = int(rec["timestamp"] * scale)

    root = _nuscenes_with(tmp_path, rescale)
    for rate in (None, 10.0):
        with pytest.raises(LogError, match=rf"scene scene-0061, sample.json: .* looks? like {unit}; convert (them )?to microseconds \({conversion}\)"):
            read_nuscenes_scenes(root, rate_hz=rate)


def test_nuscenes_sample_timestamp_with_two_poses_is_refused(tmp_path):
    def collide(t):
        samples = {s["token"]: s for s in t["sample"]}
        samples["sample-0-005"]["timestamp"] = samples["sample-0-004"]["timestamp"]

    root = _nuscenes_with(tmp_path, collide)
    with pytest.raises(LogError, match=r"timestamp \d+ appears in sample sample-0-004 and sample sample-0-005 with different poses \(x_m 432 vs 435\)"):
        read_nuscenes_scenes(root)


# ------------------------------------------------------------------------------------------ pure helpers


def test_time_unit_rule_names_the_unit_nearest_the_source_rate():
    assert likely_time_unit(165e6, "nanoseconds", 150.0) == "milliseconds"
    assert likely_time_unit(165e3, "nanoseconds", 150.0) == "microseconds"
    assert likely_time_unit(2e-3, "microseconds", 2.0) == "nanoseconds"
    # A 1 kHz INS log in nanoseconds passes; the same at 100 kHz does not.
    check_time_unit(np.arange(1000) * 1e6, "ins", declared="nanoseconds", nominal_rate_hz=100.0)
    with pytest.raises(LogError, match="looks like microseconds"):
        check_time_unit(np.arange(1000) * 1e4, "ins", declared="nanoseconds", nominal_rate_hz=100.0)
    assert MAX_POSE_RATE_HZ == 10_000.0


def test_dedupe_keeps_first_of_each_timestamp_and_treats_nan_as_equal():
    ts = np.array([0, 0, 1, 2, 2, 2])
    vals = np.array([[1.0, np.nan], [1.0, np.nan], [2.0, 0.0], [3.0, 1.0], [3.0, 1.0], [3.0, 1.0]])
    assert dedupe_timestamps(ts, vals, ("a", "b"), "log").tolist() == [0, 2, 3]
    vals[4, 0] = 3.5
    with pytest.raises(LogError, match=r"timestamp 2 appears in row 3, row 4, row 5 with different poses \(a 3 vs 3.5\)"):
        dedupe_timestamps(ts, vals, ("a", "b"), "log")
