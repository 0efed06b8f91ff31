"""Argoverse 2 forecasting scenarios: files written by the av2 package, read by priorkit, cross-checked."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from priorkit.config import FramesConfig, config_from_dict
from priorkit.errors import ConfigError, LogError
from priorkit.pipeline import extract
from priorkit.shards.parquet import read_parquet_shard
from priorkit.sources.av2 import read_av2_log
from priorkit.sources.av2_scenario import read_av2_scenario

sys.path.insert(0, str(Path(__file__).parents[1] / "data"))
from av2_scenarios import DEMO_LOG, FOCAL_AHEAD, TIMESTEPS, demo_states, write_scenario  # noqa: E402

serialization = pytest.importorskip("av2.datasets.motion_forecasting.scenario_serialization")
ROOT = Path(__file__).parents[2]
OSM = ROOT / "examples/pittsburgh/data/pittsburgh.osm.pbf"
SID = "0a1b2c3d-0000-4000-8000-00000000feed"


@pytest.fixture(scope="module")
def scenario_dir(tmp_path_factory) -> Path:
    return write_scenario(tmp_path_factory.mktemp("scen") / "train", SID, first=5)


def test_av_track_matches_the_av2_packages_own_reader(scenario_dir):
    frames = read_av2_scenario(scenario_dir)
    ref = serialization.load_argoverse_scenario_parquet(scenario_dir / f"scenario_{SID}.parquet")
    av = next(t for t in ref.tracks if t.track_id == "AV")
    assert frames.log_id == SID == ref.scenario_id
    assert len(frames) == TIMESTEPS == len(av.object_states)
    assert frames.frame_index.tolist() == [s.timestep for s in av.object_states] == list(range(TIMESTEPS))
    np.testing.assert_array_equal(frames.x_m, [s.position[0] for s in av.object_states])
    np.testing.assert_array_equal(frames.y_m, [s.position[1] for s in av.object_states])
    np.testing.assert_allclose(frames.yaw_rad, [s.heading for s in av.object_states], atol=1e-12)
    # The package interpolates (float64) timestamps between start and end; priorkit counts 100 ms steps
    # from start_timestamp: the same to the double's 64 ns resolution.
    assert np.abs(frames.timestamp_ns - ref.timestamps_ns).max() <= 64
    assert np.all(np.diff(frames.timestamp_ns) == 100_000_000)
    assert frames.crs.name == "av2:PIT" and ref.city_name == "pittsburgh"
    assert frames.split[0] == "train"  # the scenario's parent folder
    assert frames.source_path.name == f"scenario_{SID}.parquet"
    assert frames.map_path is not None and frames.map_path.name == f"log_map_archive_{SID}.json"


def test_start_timestamp_stored_as_a_double(tmp_path, scenario_dir):
    """The released dataset stores start/end_timestamp as doubles: frame times are round(start) + k * 100 ms."""
    table = pq.read_table(next(scenario_dir.glob("scenario_*.parquet")))
    start = int(table["start_timestamp"][0].as_py())
    for name in ("start_timestamp", "end_timestamp"):
        table = table.set_column(table.schema.get_field_index(name), name, table[name].cast(pa.float64(), safe=False))
    (tmp_path / "d").mkdir()
    pq.write_table(table, tmp_path / "d" / f"scenario_{SID}.parquet")
    frames = read_av2_scenario(tmp_path / "d")
    as_double = int(round(float(start)))
    assert abs(as_double - start) <= 64
    assert frames.timestamp_ns.tolist() == [as_double + k * 100_000_000 for k in range(TIMESTEPS)]


def test_av_frames_are_the_demo_logs_poses(scenario_dir):
    """The scenario was built from the demo log's 10 Hz poses 5..114: same place, time and heading."""
    frames = read_av2_scenario(scenario_dir)
    log = read_av2_log(DEMO_LOG, rate_hz=10.0)
    sl = slice(5, 5 + TIMESTEPS)
    np.testing.assert_allclose(frames.x_m, log.x_m[sl], atol=1e-9)
    np.testing.assert_allclose(frames.yaw_rad, log.yaw_rad[sl], atol=1e-9)
    np.testing.assert_array_equal(frames.timestamp_ns, log.timestamp_ns[sl])
    np.testing.assert_allclose(frames.lat_deg, log.lat_deg[sl], atol=1e-12)
    np.testing.assert_allclose(frames.lon_deg, log.lon_deg[sl], atol=1e-12)


def test_focal_track(scenario_dir):
    frames = read_av2_scenario(scenario_dir, ego_track="focal")
    _, states = demo_states()
    np.testing.assert_allclose(frames.x_m, states[5 + FOCAL_AHEAD : 5 + FOCAL_AHEAD + TIMESTEPS, 0], atol=1e-9)
    assert frames.log_id == SID and len(frames) == TIMESTEPS
    # 2 Hz: every 5th timestep; frame 22 (11.0 s) takes the last timestep (10.9 s, within 0.25 s).
    two = read_av2_scenario(scenario_dir, ego_track="focal", rate_hz=2.0)
    assert two.frame_index.tolist() == list(range(23))
    np.testing.assert_allclose(two.x_m[:22], frames.x_m[::5], atol=1e-9)
    assert two.x_m[22] == frames.x_m[109]


@pytest.mark.parametrize("name,code", [("palo-alto", "PAO"), ("washington-dc", "WDC"), ("dearborn", "DTW"),
                                       ("austin", "ATX"), ("miami", "MIA")])
def test_city_from_the_scenarios_city_column(tmp_path, name, code):
    folder = write_scenario(tmp_path, "s-" + code, city_name=name, with_map=False)
    frames = read_av2_scenario(folder)
    assert frames.crs.name == f"av2:{code}" and frames.map_path is None


def test_bad_scenarios_name_the_file(tmp_path, scenario_dir):
    with pytest.raises(LogError, match="no scenario_\\*.parquet"):
        read_av2_scenario(tmp_path)
    with pytest.raises(LogError, match="does not exist"):
        read_av2_scenario(tmp_path / "nope")
    table = pq.read_table(next(scenario_dir.glob("scenario_*.parquet")))
    no_av = tmp_path / "no_av"
    no_av.mkdir()
    pq.write_table(table.filter(pa.compute.not_equal(table["track_id"], "AV")), no_av / "scenario_x.parquet")
    with pytest.raises(LogError, match=r"scenario_x.parquet has no rows of the AV's track .*ego_track = \"focal\""):
        read_av2_scenario(no_av)
    no_col = tmp_path / "no_col"
    no_col.mkdir()
    pq.write_table(table.drop(["heading"]), no_col / "scenario_y.parquet")
    with pytest.raises(LogError, match="scenario_y.parquet lacks column\\(s\\) heading"):
        read_av2_scenario(no_col)
    bad_city = tmp_path / "bad_city"
    bad_city.mkdir()
    pq.write_table(table.set_column(table.schema.get_field_index("city"), "city",
                                    pa.array(["boston"] * table.num_rows)), bad_city / "scenario_z.parquet")
    with pytest.raises(LogError, match="scenario_z.parquet: unknown Argoverse 2 city 'boston'"):
        read_av2_scenario(bad_city)
    assert read_av2_scenario(bad_city, city="PIT").crs.name == "av2:PIT"
    with pytest.raises(ConfigError, match="ego_track"):
        FramesConfig(source="av2-scenario", ego_track="ego")


def _shard_rows(out: Path) -> dict[int, dict]:
    rows = {}
    for path in sorted(out.glob("*.parquet")):
        table, _ = read_parquet_shard(path)
        for r in table.to_pylist():
            rows[(r["log_id"], r["frame_index"])] = r
    return rows


def test_extract_scenarios_hd_and_sd_equal_the_demo_logs(tmp_path, scenario_dir):
    """End to end: a scenario's frames get the same HD, ground truth and SD as the demo log's same poses."""
    second = write_scenario(scenario_dir.parent, "second-scenario", first=0)
    cfg = config_from_dict({
        "frames": {"source": "av2-scenario", "logs": [str(scenario_dir.parent / "*")]},
        "sd": {"osm": str(OSM)}, "hd": {}, "output": {"frames_per_shard": 100},
    })
    report = extract(cfg, tmp_path / "scen")
    assert report.ok, report.failures
    assert report.frames_written == 2 * TIMESTEPS
    ref_cfg = config_from_dict({
        "frames": {"source": "av2", "logs": [str(DEMO_LOG)], "rate_hz": 10.0},
        "sd": {"osm": str(OSM)}, "hd": {}, "output": {"frames_per_shard": 100},
    })
    assert extract(ref_cfg, tmp_path / "log").ok
    scen, log = _shard_rows(tmp_path / "scen"), _shard_rows(tmp_path / "log")
    for k in (0, 37, 109):
        a, b = scen[(SID, k)], log[(DEMO_LOG.name, k + 5)]
        for col in ("hd_points", "hd_class", "gt_points", "gt_class", "sd_points", "sd_class", "present"):
            assert a[col] == b[col], (k, col)
        assert a["present"]["hd"] and a["present"]["gt"] and a["present"]["sd"]
        assert a["timestamp_ns"] == b["timestamp_ns"]
    assert scen[("second-scenario", 0)]["ego_x"] == log[(DEMO_LOG.name, 0)]["ego_x"]
    assert second.name == "second-scenario"


def test_scenario_ego_future_from_its_own_timesteps(tmp_path, scenario_dir):
    """A scenario's ego future: at 10 Hz, waypoint k (t + 0.5 k s) is the AV's state 5 k timesteps on,
    rotated into the frame's heading; valid up to the scenario's last timestep. Pinned against the
    scenario file read with pyarrow alone."""
    cfg = config_from_dict({
        "frames": {"source": "av2-scenario", "logs": [str(scenario_dir)]},
        "hd": {}, "output": {"frames_per_shard": 200},
    })
    assert extract(cfg, tmp_path / "out").ok
    rows = _shard_rows(tmp_path / "out")
    raw = pq.read_table(next(scenario_dir.glob("scenario_*.parquet"))).to_pandas()
    av = raw[raw["track_id"] == "AV"].sort_values("timestep")
    px, py, hd = (av[c].to_numpy(np.float64) for c in ("position_x", "position_y", "heading"))
    last = len(px) - 1
    for t in (0, 40, 100, last):
        row = rows[(SID, t)]
        c, s = np.cos(hd[t]), np.sin(hd[t])
        for k in range(1, 7):
            j = t + 5 * k
            assert row["ego_future_valid"][k - 1] == (j <= last), (t, k)
            if j <= last:
                dx, dy = px[j] - px[t], py[j] - py[t]
                want = (c * dx + s * dy, -s * dx + c * dy)
                np.testing.assert_allclose(row["ego_future"][k - 1], want, atol=1e-3)
        assert row["command"] in ("turn_left", "turn_right", "go_straight")
        assert row["ego_absent_reason"] is None
