"""Whole-run ergonomics: the run's progress bar, the per-city extract summary, and plan's per-city summary."""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import pytest
from rich.console import Console
from typer.testing import CliRunner

from priorkit.cli import app
from priorkit.config import load_config
from priorkit.geometry.projection import av2_city_crs, transverse_mercator_crs
from priorkit.pipeline import extract
from priorkit.pipeline.progress import RunProgress, city_of_crs, plan_summary

sys.path.insert(0, str(Path(__file__).parent / "data"))
from av2_scenarios import demo_states, write_scenario  # noqa: E402

pytest.importorskip("av2.datasets.motion_forecasting.scenario_serialization")
ROOT = Path(__file__).parents[1]
OSM = ROOT / "examples/pittsburgh/data/pittsburgh.osm.pbf"
runner = CliRunner()


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> Path:
    """3 Pittsburgh scenarios with their map, 2 scenarios that say Miami with no map (outside the OSM extract)."""
    root = tmp_path_factory.mktemp("mixed")
    states = demo_states()
    for i in range(3):
        write_scenario(root / "val", f"pit-{i}", first=i, states=states)
    for i in range(2):
        write_scenario(root / "val", f"mia-{i}", first=i, city_name="miami", with_map=False, states=states)
    cfg = root / "cfg.toml"
    cfg.write_text(f'[frames]\nsource = "av2-scenario"\nlogs = ["val/*"]\n\n[sd]\nosm = "{OSM}"\n\n[hd]\n')
    return cfg


def test_city_of_crs_hand_worked():
    assert city_of_crs(av2_city_crs("PIT").to_json()) == "PIT"
    assert city_of_crs({"name": "nuscenes:boston-seaport", "crs": "x"}) == "boston-seaport"
    assert city_of_crs(transverse_mercator_crs(40.44, -79.99).to_json()) == "40.5N 80.0W"
    assert city_of_crs(transverse_mercator_crs(-33.87, 151.21).to_json()) == "34.0S 151.0E"
    assert city_of_crs(transverse_mercator_crs(40.74, -79.99).to_json()) == "40.5N 80.0W"  # 40.74 rounds to 40.5
    assert city_of_crs(transverse_mercator_crs(40.76, -79.99).to_json()) == "41.0N 80.0W"


def test_plan_summary_json_per_city(mixed):
    result = runner.invoke(app, ["plan", str(mixed), "--summary", "--json"])
    assert result.exit_code == 0, result.output
    s = json.loads(result.stdout)
    assert s["logs"] == 5 and s["frames"] == 550 and s["shards"] == 5
    assert s["cities"]["PIT"] == {"logs": 3, "frames": 330, "shards": 3, "missing": {},
                                  "sd_frames_in_coverage": 330, "hd_frames_in_map": 330}
    mia = s["cities"]["MIA"]
    assert (mia["logs"], mia["frames"], mia["sd_frames_in_coverage"], mia["hd_frames_in_map"]) == (2, 220, 0, 0)
    assert mia["missing"] == {"frames outside the SD extract": 220, "logs without HD: no HD map for this log": 2}


def test_plan_summary_text_and_the_default(mixed):
    result = runner.invoke(app, ["plan", str(mixed), "--summary"])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0] == "5 log(s), 550 frames, 5 shard(s) in 2 cities"
    assert lines[1].split() == ["city", "logs", "frames", "SD", "cover", "HD", "map", "sat", "tiles"]
    assert lines[2].split() == ["MIA", "2", "220", "0%", "0%", "-"]
    assert lines[3].split() == ["PIT", "3", "330", "100%", "100%", "-"]
    assert lines[4:] == ["missing:", "  MIA: 220 frames outside the SD extract, 2 logs without HD: no HD map for this log"]
    # Five logs: the default lists each in full; --json stays one object per log.
    full = runner.invoke(app, ["plan", str(mixed)])
    assert full.stdout.count("\nlog ") + full.stdout.startswith("log ") == 5
    per_log = [json.loads(x) for x in runner.invoke(app, ["plan", str(mixed), "--json"]).stdout.splitlines()]
    assert sorted(e["log_id"] for e in per_log) == ["mia-0", "mia-1", "pit-0", "pit-1", "pit-2"]
    assert plan_summary(per_log)["cities"]["PIT"]["frames"] == 330


def test_plan_of_many_logs_fits_a_screen(tmp_path):
    states = demo_states()
    for i in range(12):
        write_scenario(tmp_path / "train", f"s{i:02d}", first=i, states=states, with_map=False)
    cfg = tmp_path / "cfg.toml"
    cfg.write_text('[frames]\nsource = "av2-scenario"\nlogs = ["train/*"]\n')
    result = runner.invoke(app, ["plan", str(cfg)])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0] == "12 log(s), 1,320 frames, 12 shard(s) in 1 city" and len(lines) == 4
    assert lines[2].split() == ["PIT", "12", "1,320", "-", "-", "-"] and lines[3] == "missing: nothing"
    assert "log s00" in runner.invoke(app, ["plan", str(cfg), "--per-log"]).stdout


def test_extract_per_city_summary_and_json(mixed, tmp_path):
    result = runner.invoke(app, ["extract", str(mixed), "--out", str(tmp_path / "o"), "--json"])
    assert result.exit_code == 0, result.output
    cities = json.loads(result.stdout)["cities"]
    assert cities["PIT"]["logs"] == 3 and cities["PIT"]["frames"] == 330 and cities["PIT"]["failures"] == 0
    assert cities["PIT"]["presence"]["hd"] == {"present": 330}
    assert cities["MIA"]["presence"]["sd"] == {"outside OSM coverage": 220}
    assert cities["MIA"]["presence"]["gt"] == {"no HD map for this log": 220}
    text = runner.invoke(app, ["extract", str(mixed), "--out", str(tmp_path / "o2")])
    assert text.exit_code == 0, text.output
    lines = text.stdout.splitlines()
    at = lines.index("per city (shards written now; frames with each prior present):")
    assert lines[at + 1].split() == ["city", "logs", "frames", "sd", "sd_raster", "hd", "gt", "failed"]
    assert lines[at + 2].split() == ["MIA", "2", "220", "0%", "0%", "0%", "0%", "0"]
    assert lines[at + 3].split() == ["PIT", "3", "330", "100%", "100%", "100%", "100%", "0"]


def test_progress_bar_counts_logs_and_frames_and_draws_only_on_a_terminal(mixed, tmp_path):
    config = load_config(mixed)
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=160)
    with RunProgress(console) as bar:
        report = extract(config, tmp_path / "a", progress=bar)
    assert report.ok
    assert (bar.logs_total, bar.logs_done, bar.frames_total, bar.frames_done) == (5, 5, 550, 550)
    assert bar.eta_s() == 0.0 and bar.rate_fps() > 0
    drawn = buf.getvalue()
    assert "5/5 logs" in drawn and "550/550 frames" in drawn and "frames/s" in drawn and "ETA" in drawn
    # Not a terminal (CI, a pipe): nothing drawn, the counts still kept.
    quiet = io.StringIO()
    with RunProgress(Console(file=quiet, force_terminal=False)) as bar2:
        extract(config, tmp_path / "b", progress=bar2)
    assert quiet.getvalue() == "" and bar2.frames_done == 550
    # Disabled (--quiet / --json) even on a terminal.
    off = io.StringIO()
    with RunProgress(Console(file=off, force_terminal=True), enabled=False) as bar3:
        extract(config, tmp_path / "c", progress=bar3)
    assert off.getvalue() == "" and bar3.city_summary()["PIT"]["frames"] == 330
