"""The ego state in the shards, end to end: the real Argoverse 2 demo log against an independent computation
from its raw ``city_SE3_egovehicle.feather`` (pyarrow + scipy, not priorkit's reader), the synthetic nuScenes
scenes (with their sample tokens), and lane frames (null, with the reason)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pyarrow.feather as feather
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation

import priorkit
from priorkit.shards.validate import validate_dir

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "data"))
from ego_fixtures import make_nuscenes_module  # noqa: E402

LOG = ROOT / "examples" / "pittsburgh" / "data" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


def _extract(tmp: Path, frames_toml: str, extra: str = "") -> Path:
    cfg = tmp / "run.toml"
    cfg.write_text(f"[frames]\n{frames_toml}\n{extra}")
    out = tmp / "out"
    report = priorkit.extract(priorkit.load_config(cfg), out)
    assert report.ok, report
    assert validate_dir(out).ok
    return out


def _rows(out: Path) -> list[dict]:
    rows = []
    for path in sorted(out.glob("*.parquet")):
        rows.extend(pq.read_table(path).to_pylist())
    return rows


@pytest.fixture(scope="module")
def av2_rows(tmp_path_factory: pytest.TempPathFactory) -> list[dict]:
    out = _extract(tmp_path_factory.mktemp("ego-av2"), f'source = "av2"\nlogs = ["{LOG}"]\nrate_hz = 10.0')
    return _rows(out)


def test_av2_ego_future_against_the_raw_feather(av2_rows: list[dict]) -> None:
    raw = feather.read_table(LOG / "city_SE3_egovehicle.feather").to_pandas().sort_values("timestamp_ns")
    t = raw["timestamp_ns"].to_numpy(np.int64)
    xy = raw[["tx_m", "ty_m"]].to_numpy(np.float64)
    # scipy's quaternions are scalar-last; Argoverse 2's scalar-first
    yaw = Rotation.from_quat(raw[["qx", "qy", "qz", "qw"]].to_numpy()).as_euler("ZYX")[:, 0]
    assert len(av2_rows) == 160
    checked = 0
    for row in av2_rows:
        i = int(np.argmin(np.abs(t - row["timestamp_ns"])))  # the frame's own pose
        assert (row["ego_x"], row["ego_y"]) == pytest.approx(tuple(xy[i]), abs=1e-9)
        c, s = np.cos(yaw[i]), np.sin(yaw[i])
        fut = np.asarray(row["ego_future"], np.float64)
        assert fut.shape == (6, 2)
        for k in range(1, 7):
            tk = t[i] + k * 500_000_000
            valid = tk <= t[-1]
            assert row["ego_future_valid"][k - 1] == valid
            if not valid:
                continue
            j = int(np.searchsorted(t, tk))  # t[j-1] < tk <= t[j]
            w = 0.0 if t[j] == tk else (tk - t[j - 1]) / (t[j] - t[j - 1])
            p = xy[j] if t[j] == tk else (1 - w) * xy[j - 1] + w * xy[j]
            d = p - xy[i]
            expect = (c * d[0] + s * d[1], -s * d[0] + c * d[1])
            np.testing.assert_allclose(fut[k - 1], expect, atol=2e-5)  # float32 metres
            checked += 1
    assert checked > 600  # 160 frames x 6, less the last 3 s
    # the log's last 3 s: waypoints past its last pose are invalid, the first frames' all valid
    assert all(av2_rows[0]["ego_future_valid"]) and not any(av2_rows[-1]["ego_future_valid"])


def test_av2_velocity_and_yaw_rate_against_the_raw_poses(av2_rows: list[dict]) -> None:
    raw = feather.read_table(LOG / "city_SE3_egovehicle.feather").to_pandas().sort_values("timestamp_ns")
    t = raw["timestamp_ns"].to_numpy(np.int64) * 1e-9
    xy = raw[["tx_m", "ty_m"]].to_numpy(np.float64)
    yaw = np.unwrap(Rotation.from_quat(raw[["qx", "qy", "qz", "qw"]].to_numpy()).as_euler("ZYX")[:, 0])
    h = 0.1
    for row in av2_rows[5:-5:7]:  # interior frames: central differences
        t0 = row["timestamp_ns"] * 1e-9
        i = int(np.argmin(np.abs(t - t0)))
        tp, tm = t[i] + h, t[i] - h
        pp = np.array([np.interp(tp, t, xy[:, 0]), np.interp(tp, t, xy[:, 1])])
        pm = np.array([np.interp(tm, t, xy[:, 0]), np.interp(tm, t, xy[:, 1])])
        v = (pp - pm) / (2 * h)
        c, s = np.cos(yaw[i]), np.sin(yaw[i])
        np.testing.assert_allclose(row["ego_velocity"], (c * v[0] + s * v[1], -s * v[0] + c * v[1]), atol=1e-4)
        w = (np.interp(tp, t, yaw) - np.interp(tm, t, yaw)) / (2 * h)
        assert row["ego_yaw_rate"] == pytest.approx(w, abs=1e-5)
        assert row["command"] in ("turn_left", "turn_right", "go_straight")
        assert row["sample_token"] is None and row["ego_absent_reason"] is None


@pytest.fixture(scope="module")
def nuscenes_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    mk = make_nuscenes_module()
    tmp = tmp_path_factory.mktemp("ego-nuscenes")
    dataroot = mk.make_nuscenes(tmp / "nuscenes")
    return _extract(tmp, f'source = "nuscenes"\nlogs = ["{dataroot}"]\nnuscenes_version = "v1.0-mini"')


def test_nuscenes_ego_state_and_sample_tokens(nuscenes_out: Path) -> None:
    mk = make_nuscenes_module()
    rows = _rows(nuscenes_out)
    assert len(rows) == 2 * mk.KEYFRAMES
    for row in rows:
        k = row["frame_index"]
        scene = 0 if row["log_id"] == "scene-0061" else 1
        assert row["sample_token"] == f"sample-{scene}-{k:03d}"
        # both scenes drive straight at SPEED_MPS (east, and west at yaw pi): 3 m per 0.5 s, forward
        t_left = (mk.KEYFRAMES - 1 - k) * 0.5  # seconds of log after the frame (the last key frame ends it)
        valid = np.arange(1, 7) * 0.5 <= t_left + 1e-9
        assert row["ego_future_valid"] == list(valid)
        fut = np.asarray(row["ego_future"])
        np.testing.assert_allclose(fut[valid], np.column_stack([mk.SPEED_MPS * 0.5 * np.arange(1, 7), np.zeros(6)])[valid], atol=1e-4)
        np.testing.assert_allclose(row["ego_velocity"], (mk.SPEED_MPS, 0.0), atol=1e-4)
        np.testing.assert_allclose(row["ego_acceleration"], (0.0, 0.0), atol=1e-3)
        assert row["ego_yaw_rate"] == pytest.approx(0.0, abs=1e-6)
        assert row["command"] == "go_straight"


def test_lane_frames_have_no_ego_state_with_the_reason(tmp_path: Path) -> None:
    out = _extract(tmp_path, f'source = "lanes"\nlogs = ["{LOG}"]\nlane_spacing_m = 20.0', "[hd]\n")
    rows = _rows(out)
    assert rows
    for row in rows:
        assert row["ego_future"] is None and row["ego_velocity"] is None and row["command"] is None
        assert "not a recorded drive" in row["ego_absent_reason"]


def test_ego_settings_from_the_config(tmp_path: Path) -> None:
    out = _extract(
        tmp_path,
        f'source = "av2"\nlogs = ["{LOG}"]\nrate_hz = 2.0',
        "[ego]\nfuture_horizon_s = 2.0\nfuture_rate_hz = 5.0\ncommand_threshold_m = 0.5\n",
    )
    rows = _rows(out)
    assert {len(r["ego_future"]) for r in rows} == {10}
    md = pq.read_schema(sorted(out.glob("*.parquet"))[0]).metadata[b"priorkit"]
    assert b'"future_rate_hz": 5.0' in md


def test_ego_config_errors_and_hash(tmp_path: Path) -> None:
    from priorkit.errors import ConfigError

    base = f'[frames]\nsource = "av2"\nlogs = ["{LOG}"]\n'
    cfg = tmp_path / "a.toml"
    cfg.write_text(base)
    plain = priorkit.load_config(cfg).config_hash()
    cfg.write_text(base + "[ego]\nfuture_horizon_s = 3.0\n")  # the defaults, spelled out: the same hash
    assert priorkit.load_config(cfg).config_hash() == plain
    cfg.write_text(base + "[ego]\nfuture_rate_hz = 10.0\n")
    assert priorkit.load_config(cfg).config_hash() != plain
    for bad, words in (("future_rate_hz = 0.7", "whole number of waypoints"), ("command_threshold_m = -1.0", "> 0"),
                       ("horizon = 3.0", "unknown key")):
        cfg.write_text(base + f"[ego]\n{bad}\n")
        with pytest.raises(ConfigError, match=words) as info:
            priorkit.load_config(cfg)
        assert str(cfg) in str(info.value)


def test_gps_log_future_from_every_fix_against_pyproj(tmp_path: Path) -> None:
    """A GPS log at 10 Hz extracted at 1 Hz: the future comes from every fix (projected with pyproj's
    transverse Mercator at the first fix, independently of priorkit), not from the 1 Hz frames."""
    import csv

    import pyproj

    gps = ROOT / "examples/pittsburgh/data/gps_drive.csv"
    out = _extract(tmp_path, f'source = "gps"\nlogs = ["{gps}"]\nrate_hz = 1.0')
    rows = _rows(out)
    with gps.open() as fh:
        fixes = list(csv.DictReader(fh))
    t = np.array([round(float(f["timestamp_s"]) * 1e9) for f in fixes], np.int64)
    lat = np.array([float(f["lat"]) for f in fixes])
    lon = np.array([float(f["lon"]) for f in fixes])
    tm = pyproj.Proj(proj="tmerc", lat_0=lat[0], lon_0=lon[0], k=1, ellps="WGS84")
    x, y = tm(lon, lat)
    checked = 0
    for row in rows:
        i = int(np.argmin(np.abs(t - (row["timestamp_ns"] - rows[0]["timestamp_ns"] + t[0]))))
        assert (row["ego_x"], row["ego_y"]) == pytest.approx((x[i], y[i]), abs=1e-3)
        c, s = np.cos(row["yaw"]), np.sin(row["yaw"])
        for k, (pt, ok) in enumerate(zip(row["ego_future"], row["ego_future_valid"]), start=1):
            j = i + 5 * k  # 0.5 s at 10 Hz: a fix, not a frame
            assert ok == (j < len(t))
            if ok:
                d = (x[j] - x[i], y[j] - y[i])
                np.testing.assert_allclose(pt, (c * d[0] + s * d[1], -s * d[0] + c * d[1]), atol=2e-3)
                checked += 1
    assert len(rows) == 17 and checked > 60  # 0 .. 16 s from fixes at 0 .. 15.9 s


def test_nuscenes_at_a_rate_gives_tokens_to_key_frames_only(tmp_path: Path) -> None:
    from priorkit.sources.nuscenes import read_nuscenes_scenes

    mk = make_nuscenes_module()
    east = read_nuscenes_scenes(mk.make_nuscenes(tmp_path / "nuscenes"), "v1.0-mini", rate_hz=10.0)[0]
    key = [tok is not None for tok in east.sample_token]
    # key frames every 0.5 s: every fifth 10 Hz frame
    assert key == [k % 5 == 0 for k in range(len(east))]
    assert east.sample_token[10] == "sample-0-002" and len(east.track) > len(east)
