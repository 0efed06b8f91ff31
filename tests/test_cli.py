"""The CLI through typer's CliRunner and the installed console script: exit codes, one-line errors, help,
``--json``, human output, and the docs' figures checked against what the commands print."""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import priorkit
from priorkit.cli import EXIT_DATA, EXIT_INTERNAL, EXIT_OK, EXIT_USAGE, app

ROOT = Path(__file__).parents[1]
EXAMPLES = ROOT / "examples/pittsburgh"
DEMO = EXAMPLES / "demo.toml"
LOG = EXAMPLES / "data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
OSM = EXAMPLES / "data/pittsburgh.osm.pbf"
runner = CliRunner()
COMMANDS = ["extract", "plan", "inspect", "render", "fetch", "validate", "align", "eval"]


def _cli(*args: str, env: dict[str, str] | None = None, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """The real console entry point in a child process (``python -m priorkit.cli``)."""
    return subprocess.run([sys.executable, "-m", "priorkit.cli", *args], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, cwd=cwd, timeout=300)


def _lines(text: str) -> list[str]:
    return [line for line in text.strip().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "demo"
    result = runner.invoke(app, ["extract", str(DEMO), "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


# --------------------------------------------------------------------------------------- help and flags
@pytest.mark.parametrize("command", [[], *[[c] for c in COMMANDS]])
def test_every_command_has_help_with_honest_metavars(command):
    result = runner.invoke(app, [*command, "--help"])
    assert result.exit_code == 0
    assert "Usage" in result.output
    if command:
        assert "--verbose" in result.output and "--quiet" in result.output
        assert "--json" in result.output, f"{command[0]} reports something: it takes --json"
    # Flags take no value, so none shows one; arguments are named in capitals, not {config}.
    for wrong in ("<bool>", "<int>", "<list[str]>", "{config}", "{out_dir}", "<str>"):
        assert wrong not in result.output, (command, wrong)


def test_help_shows_brackets_as_written():
    result = runner.invoke(app, ["extract", "--help"], terminal_width=200)
    # The help column wraps where rich likes: read it as one text.
    text = " ".join(line.strip().strip("│").strip() for line in result.output.splitlines())
    assert "(overrides [output] format" in text
    assert "Usage: priorkit extract [OPTIONS] CONFIG" in result.output


def test_every_command_turns_errors_into_exit_codes():
    """Each command's callback goes through the one error boundary (PriorkitError 1, anything else 3)."""
    names = set()
    for info in app.registered_commands:
        names.add(info.name or info.callback.__name__)
        assert getattr(info.callback, "__wrapped__", None) is not None, info.callback.__name__
    assert names >= {"extract", "plan", "inspect", "render", "fetch", "validate", "align", "eval"}


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.stdout.strip() == f"priorkit {priorkit.__version__}"
    real = _cli("--version")
    assert real.returncode == 0 and real.stdout.strip() == f"priorkit {priorkit.__version__}"


# ------------------------------------------------------------------------------------------ exit codes
@pytest.mark.parametrize("command", COMMANDS)
def test_an_unknown_flag_is_a_usage_error_in_every_command(command, tmp_path):
    result = runner.invoke(app, [command, "--no-such-flag"])
    assert result.exit_code == EXIT_USAGE, result.output
    assert "No such option" in result.output


@pytest.mark.parametrize(
    "args",
    [
        ["render", "DIR", "--frame", "5", "--out", "x.png", "--scale", "-2"],
        ["render", "DIR", "--frame", "5", "--out", "x.png", "--scale", "0"],
        ["render", "DIR", "--frame", "5", "--out", "x.png", "--scale", "1.5"],
        ["render", "DIR", "--frame", "5", "--out", "x.jpg"],
        ["extract", str(DEMO), "--out", "o", "--format", "csv"],
        ["extract", str(DEMO), "--out", "o", "--workers", "-1"],
        ["extract", str(DEMO), "--out", "o", "--executor", "spark"],
        ["extract", str(DEMO), "--out", "o", "--offline"],  # gone: extract never uses the network anyway
        ["inspect", "DIR", "--json", "true"],  # --json is a flag: "true" is an extra argument
        ["plan"],  # missing argument
    ],
)
def test_bad_option_values_are_usage_errors(args, demo_out, tmp_path):
    args = [str(demo_out) if a == "DIR" else a for a in args]
    args = [str(tmp_path / a) if a in ("x.png", "x.jpg", "o") else a for a in args]
    result = runner.invoke(app, args)
    assert result.exit_code == EXIT_USAGE, result.output
    assert not (tmp_path / "o").exists() and not (tmp_path / "x.png").exists()


def test_data_and_path_problems_exit_1_with_one_line(tmp_path, demo_out):
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    cases = [
        (["extract", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")], "none.toml does not exist"),
        (["extract", str(DEMO), "--out", str(afile / "sub")], "lies under a file"),
        (["extract", str(DEMO), "--out", str(afile)], "is a file"),
        (["render", str(demo_out), "--frame", "5", "--out", str(afile / "x.png")], "lies under a file"),
        (["render", str(demo_out), "--frame", "999", "--out", str(tmp_path / "x.png")], "has no frame 999"),
        (["inspect", str(tmp_path)], "__priorkit__/manifest.json does not exist"),
        (["validate", str(tmp_path / "nowhere")], "no such folder"),
        (["plan", str(afile)], "is not valid TOML"),
    ]
    for args, said in cases:
        result = runner.invoke(app, args)
        assert result.exit_code == EXIT_DATA, (args, result.output)
        lines = _lines(result.stderr)
        assert len(lines) == 1 and said in lines[0] and lines[0].startswith("error: "), (args, result.stderr)
        assert result.stdout == "", (args, result.stdout)
    assert not (tmp_path / "x.png").exists()


def test_a_secret_in_the_config_is_refused_and_never_printed(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[frames]\nsource = "av2"\nlogs = ["nowhere"]\n[satellite]\ntoken = "pk.secret"\n')
    result = runner.invoke(app, ["extract", str(bad), "--out", str(tmp_path / "o")])
    assert result.exit_code == EXIT_DATA and "secret" in result.output and "pk.secret" not in result.output
    # A token written into the tile URL template is refused when the config loads, by every command.
    tmpl = tmp_path / "tmpl.toml"
    tmpl.write_text(f'[frames]\nsource = "av2"\nlogs = ["{LOG}"]\n'
                    '[satellite]\ntiles = "https://tiles.example/{z}/{x}/{y}.jpg?access_token=pk.abc123"\n')
    for command in (["plan", str(tmpl)], ["extract", str(tmpl), "--out", str(tmp_path / "o2")], ["fetch", str(tmpl)]):
        result = runner.invoke(app, command)
        assert result.exit_code == EXIT_DATA, result.output
        assert "access_token" in result.stderr and "pk.abc123" not in result.output
        assert len(_lines(result.stderr)) == 1
    assert not (tmp_path / "o2").exists()


def test_a_missing_log_reads_the_same_in_every_command(tmp_path):
    deep = tmp_path / ("a-rather-long-folder-name-" * 4) / "missing-log"
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[frames]\nsource = "av2"\nlogs = ["{deep}"]\n[sd]\nosm = "{OSM}"\n')
    said = {}
    for command in (["plan", str(cfg)], ["align", str(cfg)], ["fetch", str(cfg)],
                    ["extract", str(cfg), "--out", str(tmp_path / "o")]):
        result = _cli(*command, env={"COLUMNS": "40"})
        assert result.returncode == EXIT_DATA, result.stderr
        lines = _lines(result.stderr)
        assert len(lines) == 1, (command, result.stderr)
        said[command[0]] = lines[0]
    assert len(set(said.values())) == 1, said
    assert said["plan"] == f"error: Argoverse 2 log folder {deep} does not exist; check [frames] logs in the config"
    # In a terminal 40 columns wide the line is still one line (never wrapped at the terminal's width).
    tty = _cli("plan", str(cfg), env={"COLUMNS": "40", "TTY_COMPATIBLE": "1"})
    assert [re.sub(r"\x1b\[[0-9;]*m", "", line) for line in _lines(tty.stderr)] == [said["plan"]]
    # An existing file given as a log folder says so.
    cfg.write_text(f'[frames]\nsource = "av2"\nlogs = ["{DEMO}"]\n')
    result = runner.invoke(app, ["plan", str(cfg)])
    assert result.exit_code == EXIT_DATA and f"{DEMO} is a file, not an Argoverse 2 log folder" in result.stderr


def test_failing_shards_are_listed_first_first(tmp_path):
    log = tmp_path / "badlog"
    shutil.copytree(LOG, log)
    (archive,) = (log / "map").glob("log_map_archive_*.json")
    archive.write_bytes(archive.read_bytes()[:5000])  # truncated: every shard of the log fails
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[frames]\nsource = "av2"\nlogs = ["{log}"]\n[hd]\n[output]\nframes_per_shard = 100\n')
    result = runner.invoke(app, ["extract", str(cfg), "--out", str(tmp_path / "o")])
    assert result.exit_code == EXIT_DATA
    lines = _lines(result.stderr)
    assert len(lines) == 2 and all(line.startswith("error: shard badlog-0000") for line in lines)
    assert lines[0].startswith("error: shard badlog-00000: ") and "is not valid JSON" in lines[0]
    assert result.stdout == ""


def test_internal_errors_exit_3_in_one_line():
    """A bug (here a real ZeroDivisionError in a command behind the real error boundary, in a child
    process through the console entry point) is one line and exit 3; -vv adds the traceback."""
    code = (
        "import sys, typer, priorkit.cli as cli\n"
        "@cli.app.command('boom', cls=cli._Command)\n"
        "@cli._handles_errors\n"
        "def boom(verbose: int = cli.VERBOSE, quiet: bool = cli.QUIET):\n"
        "    cli._logging(verbose, quiet)\n"
        "    1 / 0\n"
        "sys.argv = ['priorkit', 'boom', *sys.argv[1:]]\n"
        "cli.main()\n"
    )
    quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert quiet.returncode == EXIT_INTERNAL
    (line,) = _lines(quiet.stderr)
    assert line.startswith("internal error: ZeroDivisionError: division by zero") and "-vv" in line
    loud = subprocess.run([sys.executable, "-c", code, "-vv"], capture_output=True, text=True, timeout=120)
    assert loud.returncode == EXIT_INTERNAL and "Traceback" in loud.stderr


def test_console_script_exit_codes(tmp_path):
    ok = _cli("--help")
    assert ok.returncode == EXIT_OK and "extract" in ok.stdout
    cfg = tmp_path / "c.toml"
    cfg.write_text('[frames]\nsource = "av2"\nlogs = ["missing-log"]\n')
    bad = _cli("extract", str(cfg), "--out", str(tmp_path / "o"))
    assert bad.returncode == EXIT_DATA and len(_lines(bad.stderr)) == 1
    assert "missing-log does not exist" in bad.stderr
    usage = _cli("extract", str(cfg))
    assert usage.returncode == EXIT_USAGE and "--out" in usage.stderr


def test_a_closed_pipe_is_not_an_error():
    """``priorkit plan CONFIG --json | head -0``: the reader left; no traceback, no internal error."""
    proc = subprocess.Popen([sys.executable, "-m", "priorkit.cli", "plan", str(DEMO), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # before plan has printed anything (it reads the map and the OSM extract first)
    stderr = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == EXIT_OK and stderr == ""


# ------------------------------------------------------------------------------- --json: JSON on stdout
def test_json_is_all_that_goes_to_stdout(demo_out, tmp_path):
    """Every reporting command with --json (and -v, so there are logs): stdout parses as JSON, logs on stderr."""
    one_object = {
        "extract": ["extract", str(DEMO), "--out", str(demo_out)],
        "inspect": ["inspect", str(demo_out)],
        "render": ["render", str(demo_out), "--frame", "5", "--out", str(tmp_path / "f.png")],
        "validate": ["validate", str(demo_out)],
    }
    json_lines = {"plan": ["plan", str(DEMO)], "fetch": ["fetch", str(DEMO)]}
    seen = {}
    for name, args in {**one_object, **json_lines}.items():
        result = runner.invoke(app, [*args, "--json", "-v"])
        assert result.exit_code == 0, (name, result.output)
        if name in one_object:
            seen[name] = json.loads(result.stdout)
        else:
            seen[name] = [json.loads(line) for line in result.stdout.splitlines()]
    real = _cli("extract", str(DEMO), "--out", str(demo_out), "--json", "-v")  # a fresh process logs its OSM read
    assert real.returncode == 0 and "INFO priorkit.sources.osm: read 29807 road ways" in real.stderr
    assert json.loads(real.stdout)["shards_skipped"] == seen["extract"]["shards_skipped"]
    ex = seen["extract"]
    assert ex["ok"] and ex["shards_written"] == 0 and len(ex["shards_skipped"]) == 2
    assert ex["presence"]["sd"] == {"present": 160} and ex["failures"] == []
    assert seen["inspect"]["frames"] == 160
    assert seen["render"]["frame_index"] == 5 and seen["render"]["width_px"] > 900
    v = seen["validate"]
    assert v["ok"] and (v["shards"], v["files"], v["frames"]) == (2, 2, 160) and v["problems"] == []
    (plan,) = seen["plan"]
    assert plan["frames"] == 160 and plan["sd"]["frames_in_coverage"] == 160
    (fetched,) = seen["fetch"]  # a local OSM extract and no satellite: nothing to fetch, and it says so
    assert fetched["osm"] == {"file": "pittsburgh.osm.pbf", "local": True}
    assert fetched["satellite"] == {"reason": "not configured"}
    assert "nothing to fetch" in runner.invoke(app, ["fetch", str(DEMO)]).stdout


def test_json_lines_carry_the_failures_too(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[frames]\nsource = "av2"\nlogs = ["{LOG}", "{tmp_path / "missing"}"]\n[sd]\nosm = "{OSM}"\n')
    result = runner.invoke(app, ["plan", str(cfg), "--json"])
    assert result.exit_code == EXIT_DATA
    entries = [json.loads(line) for line in result.stdout.splitlines()]
    assert [("error" in e) for e in entries] == [False, True] and entries[0]["frames"] == 160
    assert len(_lines(result.stderr)) == 1 and "missing does not exist" in result.stderr


# -------------------------------------------------------------------------------------- human output
def test_extract_inspect_render_plan(demo_out, tmp_path):
    again = runner.invoke(app, ["extract", str(DEMO), "--out", str(demo_out)])
    assert again.exit_code == 0
    assert again.stdout.startswith("wrote 0 shard(s) (0 file(s)), 0 frames in ")
    assert "skipped 2 finished shard(s)" in again.stdout
    text = runner.invoke(app, ["inspect", str(demo_out)])
    assert text.exit_code == 0 and "presence per prior" in text.stdout and "attribution" in text.stdout
    assert "160 frames of 1 log(s) in 2 shard(s) (parquet)" in text.stdout
    assert "splits: no split 160; frame sources: log 160" in text.stdout
    assert "SD polylines per class: primary 2,080, residential 695" in text.stdout
    assert "ego state: present 160" in text.stdout
    assert re.search(r"satellite\s*│\s*0\s*│\s*160\s*│\s*not configured \(160\)", text.stdout)
    for dict_or_json in ("{", "}", "'", '"'):
        assert dict_or_json not in text.stdout, dict_or_json
    png = tmp_path / "frame.png"
    rendered = runner.invoke(app, ["render", str(demo_out), "--frame", "80", "--out", str(png)])
    assert rendered.exit_code == 0, rendered.output
    import cv2

    image = cv2.imread(str(png))
    assert image is not None and image.shape[0] > 600 and image.shape[1] > 900


def test_plan_speaks_in_words(tmp_path):
    result = runner.invoke(app, ["plan", str(EXAMPLES / "lanes.toml")])
    assert result.exit_code == 0, result.output
    for json_or_cut in ("{", "}", "[", "]", '"', "...", "…"):
        assert json_or_cut not in result.stdout, json_or_cut
    assert "  splits       train 1,542, val 560\n" in result.stdout
    assert "  frames       2,102 frames along the map's lanes (lanes), in 5 shard(s)\n" in result.stdout
    assert "  HD elements  divider 31, ped_crossing 11, boundary 8\n" in result.stdout
    assert all(line == line.rstrip() for line in result.stdout.splitlines())


def test_adding_mcap_to_a_parquet_folder_converts_without_extracting(tmp_path):
    """``--format parquet,mcap`` on a Parquet output: the MCAP twins are written from the finished Parquet
    shards (which stay as they are), byte for byte the files a two-format extract writes."""
    out = tmp_path / "out"
    assert runner.invoke(app, ["extract", str(DEMO), "--out", str(out)]).exit_code == 0
    parquet = sorted(out.glob("*.parquet"))
    before = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns, p.read_bytes()) for p in parquet}
    added = runner.invoke(app, ["extract", str(DEMO), "--out", str(out), "--format", "parquet,mcap"])
    assert added.exit_code == 0, added.output
    assert added.stdout.startswith("wrote 0 shard(s) (0 file(s)), 0 frames in ")
    assert "skipped 0 finished shard(s); added mcap to 2 finished shard(s) (2 file(s))" in added.stdout
    assert {p.name: (p.stat().st_ino, p.stat().st_mtime_ns, p.read_bytes()) for p in parquet} == before
    both = tmp_path / "both"
    assert runner.invoke(app, ["extract", str(DEMO), "--out", str(both), "--format", "parquet,mcap"]).exit_code == 0
    for f in sorted(both.glob("*.*")):
        if not f.name.startswith((".", "_")):
            assert (out / f.name).read_bytes() == f.read_bytes(), f.name
    valid = runner.invoke(app, ["validate", str(out), "--json"])
    assert valid.exit_code == 0 and json.loads(valid.stdout)["files"] == 4
    again = runner.invoke(app, ["extract", str(DEMO), "--out", str(out), "--format", "parquet,mcap"])
    assert "skipped 2 finished shard(s)" in again.stdout and "added" not in again.stdout
    # And the other way: an MCAP-only folder gets its Parquet files from the MCAP shards.
    mcap = tmp_path / "mcap"
    assert runner.invoke(app, ["extract", str(DEMO), "--out", str(mcap), "--format", "mcap"]).exit_code == 0
    result = runner.invoke(app, ["extract", str(DEMO), "--out", str(mcap), "--format", "parquet,mcap", "--json"])
    report = json.loads(result.stdout)
    assert report["shards_written"] == 0 and sorted(report["files_converted"]) == sorted(p.name for p in parquet)
    for p in parquet:
        assert (mcap / p.name).read_bytes() == before[p.name][2]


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
    assert "2 shard(s) in 2 file(s) checked, 160 frames: ok" in valid.stdout
    (out / "stray.parquet").write_bytes(b"not a shard")
    invalid = runner.invoke(app, ["validate", str(out)])
    assert invalid.exit_code == 1 and "stray.parquet" in invalid.output


def test_validate_a_truncated_mcap_folder_says_it_once_per_file(tmp_path):
    out = tmp_path / "mcap"
    assert runner.invoke(app, ["extract", str(DEMO), "--out", str(out), "--format", "mcap"]).exit_code == 0
    for f in out.glob("*.mcap"):
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    for quick in ([], ["--quick"]):
        result = runner.invoke(app, ["validate", str(out), *quick])
        assert result.exit_code == EXIT_DATA
        lines = _lines(result.stderr)
        assert len(lines) == 3, result.stderr  # one per file, then the summary
        assert all("truncated" in line for line in lines[:2]) and "priorkit validate" not in result.stderr
        assert lines[2].startswith("error: ") and "0 of 160 frames in shards without a problem; 2 problem(s)" in lines[2]
    # A damaged file that keeps its size: one line, from decoding, without advice to run validate again.
    assert runner.invoke(app, ["extract", str(DEMO), "--out", str(out), "--format", "mcap"]).exit_code == 0
    victim = sorted(out.glob("*.mcap"))[0]
    data = bytearray(victim.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)
    victim.write_bytes(bytes(data))
    result = runner.invoke(app, ["validate", str(out)])
    lines = _lines(result.stderr)
    assert len(lines) == 2 and "sha256 does not match" in lines[0] and "60 of 160 frames" in lines[1]  # shards of 100 frames


def test_render_scale_one_fits_its_texts(demo_out, tmp_path):
    from priorkit.render import fit_text, font_scale, text_width

    png = tmp_path / "small.png"
    result = runner.invoke(app, ["render", str(demo_out), "--frame", "80", "--out", str(png), "--scale", "1", "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert info["width_px"] == 3 * 100 + 2 * 4 and info["scale"] == 1
    # Texts are cut into lines that fit their panel (100 px at scale 1), long ids included.
    for scale in (1, 2, 3):
        fs = font_scale(scale)
        for text in ("SD raster, 1 SD polyline", "adcf7d18-0510-35b0-a2fa-b4cea13a6d76 frame 80 (log, split none)",
                     "absent: window reaches the HD map's crop edge"):
            lines = fit_text(text, 100 * scale, fs)
            assert all(text_width(line, fs) <= 100 * scale - 12 for line in lines), (scale, lines)
            assert "".join(lines).replace(" ", "") == text.replace(" ", "")


# ----------------------------------------------------------------------------- docs that match what runs
def test_the_docs_figures_are_what_plan_and_align_print(tmp_path):
    hd_doc = " ".join((ROOT / "docs/hd_map.md").read_text(encoding="utf-8").split())
    readme = " ".join((ROOT / "README.md").read_text(encoding="utf-8").split())
    lanes = json.loads(runner.invoke(app, ["plan", str(EXAMPLES / "lanes.toml"), "--json"]).stdout.splitlines()[0])
    a = lanes["area_split"]
    assert (lanes["frames"], a["train"], a["val"], a["dropped"], a["total"]) == (2102, 1542, 560, 2053, 4155)
    assert "4,155 poses of `examples/pittsburgh/lanes.toml` (every 0.5 m) train keeps 1,542, val 560, and 2,053" in hd_doc
    assert "0.5 m (2,102 frames: train 1,542, val 560" in readme
    two_m = tmp_path / "lanes2.toml"
    two_m.write_text((EXAMPLES / "lanes.toml").read_text().replace("lane_spacing_m = 0.5", "lane_spacing_m = 2.0")
                     .replace('"data/', f'"{EXAMPLES}/data/'))
    entry = json.loads(runner.invoke(app, ["plan", str(two_m), "--json"]).stdout.splitlines()[0])
    a = entry["area_split"]
    assert f"gives {a['total'] + a['at_crop_cut']:,} distinct poses at 2 m, of which {a['total']:,} are clear" in hd_doc
    assert f"{a['at_crop_cut']:,} are at one and not sampled" in hd_doc
    assert f"of the {a['total']:,} poses at 2 m train keeps {a['train']}, val {a['val']}, and {a['dropped']} are dropped" in hd_doc
    hd = entry["hd"]
    assert (hd["elements"], hd["painted_boundary_pieces"], hd["lanes"]) == (
        {"divider": 31, "ped_crossing": 11, "boundary": 8}, 110, 199)
    assert ("8 boundary rings (8 drivable areas merge into one polygon with 7 holes), 110 distinct painted boundary "
            "pieces merged into 31 dividers, 11 crossings, 199 lane centrelines and 47 road-centreline") in hd_doc
    from priorkit.sources.av2 import read_av2_log
    from priorkit.sources.hd_loader import load_hd_map

    assert load_hd_map(read_av2_log(LOG)).road_offsets.shape[0] - 1 == 47


def test_align_on_the_real_log_and_its_figures_in_the_docs():
    result = runner.invoke(app, ["align", str(DEMO), "--json"])
    assert result.exit_code == 0, result.output
    r = json.loads(result.stdout.strip().splitlines()[0])
    # OSM (2018) against the Argoverse 2 map of this log: a metre-level lateral offset, well determined.
    assert abs(r["dx_m"]) < 1.5 and -4.0 < r["dy_m"] < -1.0 and abs(r["dtheta_deg"]) < 1.0
    assert r["sigma_dy_m"] < 1.0 and r["residual_rms_m"] < r["residual_before_rms_m"]
    assert r["matched"] > 300
    doc = " ".join((ROOT / "docs/hd_map.md").read_text(encoding="utf-8").split())
    said = (f"dx = {r['dx_m']:+.2f} ± {r['sigma_dx_m']:.2f} m, dy = {r['dy_m']:+.2f} ± {r['sigma_dy_m']:.2f} m, "
            f"dθ = {r['dtheta_deg']:+.2f}° ± {r['sigma_dtheta_deg']:.2f}°, residual RMS {r['residual_rms_m']:.2f} m "
            f"(median {r['residual_median_m']:.2f} m; {r['residual_before_rms_m']:.2f} m before), {r['matched']} of "
            f"{r['samples']} samples on {r['roads']} road stretches matched")
    assert said.replace("-", "−") in doc
    text = runner.invoke(app, ["align", str(DEMO)])
    assert text.exit_code == 0 and "OSM = HD moved by dx_m" in text.stdout and "residual RMS" in text.stdout


def test_the_sd_raster_is_what_docs_schema_says(demo_out):
    """docs/schema.md (from schemas/frame.json): a palette PNG; what Pillow, OpenCV and priorkit give."""
    import cv2
    import pyarrow.parquet as pq
    from PIL import Image

    from priorkit.priors.base import EncodedImage
    from priorkit.render import decode_image
    from priorkit.schemas import SD_PALETTE_RGB

    doc = (ROOT / "docs/schema.md").read_text(encoding="utf-8")
    assert "8-bit palette PNG (colour type 3): index 0 is the background, index k + 1 SD class k" in doc
    data = pq.read_table(sorted(demo_out.glob("*.parquet"))[0], columns=["sd_raster"]).column(0)[80].as_py()
    im = Image.open(io.BytesIO(data))
    assert im.mode == "P" and np.asarray(im).shape == (200, 100)
    rgb = np.asarray(im.convert("RGB"))
    assert rgb.shape == (200, 100, 3)
    palette = np.asarray(im.getpalette()[: 3 * (len(SD_PALETTE_RGB) + 1)]).reshape(-1, 3)
    assert (palette[0] == 0).all() and (palette[1:] == np.asarray(SD_PALETTE_RGB)).all()
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert (bgr[..., ::-1] == rgb).all() and (decode_image(EncodedImage(data, "png")) == rgb).all()


# ------------------------------------------------------------------- found by the second new-user trial
def test_the_manifest_file_stands_for_its_folder(demo_out, tmp_path):
    manifest = demo_out / "__priorkit__" / "manifest.json"
    text = runner.invoke(app, ["inspect", str(manifest)])
    assert text.exit_code == 0 and f"{demo_out}: 160 frames" in text.stdout
    assert runner.invoke(app, ["render", str(manifest), "--frame", "3", "--out", str(tmp_path / "f.png")]).exit_code == 0
    valid = runner.invoke(app, ["validate", str(manifest)])
    assert valid.exit_code == 0 and valid.stdout.startswith(f"{demo_out}: 2 shard(s)")
    card = runner.invoke(app, ["inspect", str(manifest), "--card"])
    assert card.exit_code == 0 and card.stdout == (demo_out / "__priorkit__" / "dataset_card.md").read_text()
    other = runner.invoke(app, ["validate", str(DEMO)])
    assert other.exit_code == EXIT_DATA
    assert _lines(other.stderr) == [f"error: {DEMO}: a file, not an output folder; pass the --out folder of `priorkit extract`"]
    empty = runner.invoke(app, ["validate", str(tmp_path)])
    (line,) = _lines(empty.stderr)
    assert line.count(str(tmp_path / "__priorkit__" / "manifest.json")) == 1  # the path once, not twice


def test_priorkit_torch_without_torch_says_how_to_install_it():
    code = "import sys; sys.modules['torch'] = None\nimport priorkit.torch\n"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    assert 'priorkit.torch needs PyTorch' in result.stderr and 'pip install -e ".[torch]"' in result.stderr
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    reading = readme[readme.index("## Reading shards for training"):readme.index("```python", readme.index("## Reading shards"))]
    assert '.[torch]' in reading


def test_plan_of_a_gps_log_says_one_frame_per_row():
    result = runner.invoke(app, ["plan", str(EXAMPLES / "gps.toml")])
    assert result.exit_code == 0
    assert "  frames     160 frames of the log, one per row (gps), in 1 shard(s)\n" in result.stdout
    assert "  HD         absent: not configured\n" in result.stdout
