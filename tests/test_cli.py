"""The CLI through typer's CliRunner, and the installed console script's exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from priorkit.cli import app

ROOT = Path(__file__).parents[1]
DEMO = ROOT / "examples/pittsburgh/demo.toml"
runner = CliRunner()


@pytest.mark.parametrize(
    "command", [[], ["extract"], ["plan"], ["inspect"], ["render"], ["fetch"], ["validate"], ["align"]]
)
def test_every_command_has_help(command):
    result = runner.invoke(app, [*command, "--help"])
    assert result.exit_code == 0
    assert "Usage" in result.output
    if command:
        assert "--verbose" in result.output and "--quiet" in result.output


def test_extract_inspect_render_plan(tmp_path):
    out = tmp_path / "out"
    result = runner.invoke(app, ["extract", str(DEMO), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "160 frames" in result.output
    again = runner.invoke(app, ["extract", str(DEMO), "--out", str(out)])
    assert again.exit_code == 0 and "skipped 2 finished shard(s)" in again.output
    summary = runner.invoke(app, ["inspect", str(out), "--json"])
    assert summary.exit_code == 0
    s = json.loads(summary.output)
    assert s["frames"] == 160 and s["presence"]["sd"] == {"present": 160}
    assert s["presence"]["hd"] == {"present": 160} and s["presence"]["satellite"] == {"absent: not configured": 160}
    assert s["sd_polylines_per_class"].keys() == {"primary", "residential"}
    assert s["window"]["resolution_m"] == 0.3 and s["crs"][next(iter(s["crs"]))]["name"] == "av2:PIT"
    text = runner.invoke(app, ["inspect", str(out)])
    assert text.exit_code == 0 and "presence per prior" in text.output and "attribution" in text.output
    png = tmp_path / "frame.png"
    rendered = runner.invoke(app, ["render", str(out), "--frame", "80", "--out", str(png)])
    assert rendered.exit_code == 0, rendered.output
    import cv2

    image = cv2.imread(str(png))
    assert image is not None and image.shape[0] > 600 and image.shape[1] > 900
    missing = runner.invoke(app, ["render", str(out), "--frame", "999", "--out", str(png)])
    assert missing.exit_code == 1 and "has no frame 999" in missing.output
    plan = runner.invoke(app, ["plan", str(DEMO), "--json"])
    assert plan.exit_code == 0
    entry = json.loads(plan.output.strip().splitlines()[0])
    assert entry["frames"] == 160 and entry["sd"]["frames_in_coverage"] == 160


def test_failures_are_one_line_and_non_zero(tmp_path):
    result = runner.invoke(app, ["extract", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")])
    assert result.exit_code == 1
    lines = [l for l in result.output.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and "does not exist" in lines[0]
    bad = tmp_path / "bad.toml"
    bad.write_text('[frames]\nsource = "av2"\nlogs = ["nowhere"]\n[satellite]\ntoken = "pk.secret"\n')
    result = runner.invoke(app, ["extract", str(bad), "--out", str(tmp_path / "o")])
    assert result.exit_code == 1 and "secret" in result.output and "pk.secret" not in result.output
    result = runner.invoke(app, ["inspect", str(tmp_path)])
    assert result.exit_code == 1 and "manifest.json does not exist" in result.output.replace("\n", "")


def test_console_script_exit_codes(tmp_path):
    ok = subprocess.run([sys.executable, "-m", "priorkit.cli", "--help"], capture_output=True, text=True)
    assert ok.returncode == 0 and "extract" in ok.stdout
    cfg = tmp_path / "c.toml"
    cfg.write_text('[frames]\nsource = "av2"\nlogs = ["missing-log"]\n')
    bad = subprocess.run(
        [sys.executable, "-m", "priorkit.cli", "extract", str(cfg), "--out", str(tmp_path / "o")],
        capture_output=True, text=True,
    )
    assert bad.returncode == 1
    assert "missing-log does not exist" in bad.stderr.replace("\n", "")


def test_mcap_only_output_inspects_renders_and_validates(tmp_path):
    out = tmp_path / "mcap"
    result = runner.invoke(app, ["extract", str(DEMO), "--out", str(out), "--format", "mcap"])
    assert result.exit_code == 0, result.output
    assert sorted(p.suffix for p in out.iterdir() if p.name[0] not in "._") == [".mcap", ".mcap"]
    s = json.loads(runner.invoke(app, ["inspect", str(out), "--json"]).stdout)
    assert s["frames"] == 160 and s["formats"] == ["mcap"] and s["presence"]["sd"] == {"present": 160}
    assert runner.invoke(app, ["render", str(out), "--frame", "5", "--out", str(tmp_path / "f.png")]).exit_code == 0
    valid = runner.invoke(app, ["validate", str(out)])
    assert valid.exit_code == 0 and valid.stdout.strip().endswith("ok")
    (out / "stray.parquet").write_bytes(b"not a shard")
    invalid = runner.invoke(app, ["validate", str(out)])
    assert invalid.exit_code == 1 and "stray.parquet" in invalid.output


def test_align_on_the_real_log():
    result = runner.invoke(app, ["align", str(DEMO), "--json"])
    assert result.exit_code == 0, result.output
    r = json.loads(result.stdout.strip().splitlines()[0])
    # OSM (2018) against the Argoverse 2 map of this log: a metre-level lateral offset, well determined.
    assert abs(r["dx_m"]) < 1.5 and -4.0 < r["dy_m"] < -1.0 and abs(r["dtheta_deg"]) < 1.0
    assert r["sigma_dy_m"] < 1.0 and r["residual_rms_m"] < r["residual_before_rms_m"]
    assert r["matched"] > 300
    text = runner.invoke(app, ["align", str(DEMO)])
    assert text.exit_code == 0 and "OSM = HD moved by dx_m" in text.stdout and "residual RMS" in text.stdout
