"""The SD side of a fleet run's per-log fixed cost: this tree against a baseline commit, same run.

    .venv/bin/python benchmarks/bench_sd_per_log.py [--logs 50] [--frames 200] [--baseline-ref 4001871] [--rounds 3]

K synthetic GPS logs (random drives along the real Pittsburgh roads, ``tests/data/drive.py``, 10 Hz,
each its own transverse Mercator CRS as every GPS log has) with SD vector + SD raster from the bundled
Pittsburgh extract. Measured for both versions (the baseline is ``git archive <ref>`` run with the same
venv, imported first), interleaved round by round:

1. ``sd_build_ms``: the per-log build of the SD source (``SdSource._build``: the log's roads, projected
   and indexed, coverage, the bulk window query), in one process over all K logs, the extract already
   parsed (the first log is left out): the fixed SD cost of a log that shares its city with others;
2. ``cli_s``: ``priorkit extract CONFIG --out DIR -q`` end to end over the K logs (``-j 1``).

Prints JSON (medians over rounds). Not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "data"))

#: Every child imports priorkit from $BENCH_SRC: the venv's editable-install finder is taken out first.
_LAUNCH = (
    "import os, sys; sys.meta_path[:] = [f for f in sys.meta_path if '__editable__' not in repr(f)]; "
    "sys.path.insert(0, os.environ['BENCH_SRC']); "
)

_SD_BUILD = _LAUNCH + r"""
import json, sys, time
from priorkit.config import load_config
from priorkit.pipeline.frames import iter_log_frames
from priorkit.priors.sd_vector import SdSource
config = load_config(sys.argv[1])
times = []
for frames in iter_log_frames(config):
    t = time.perf_counter()
    SdSource._build(config, frames)
    times.append(time.perf_counter() - t)
print(json.dumps(times))
"""


def layout(dest: Path, ref: str | None) -> Path:
    """The installed package layout (priorkit/, its cli/ and schemas/ as the wheel places them) of a commit,
    or of the working tree (``ref`` None), in ``dest``."""
    raw = dest / "raw"
    raw.mkdir(parents=True)
    if ref is None:
        for d in ("priorkit", "cli", "schemas"):
            shutil.copytree(ROOT / d, raw / d, ignore=shutil.ignore_patterns("__pycache__"))
    else:
        subprocess.run(f"git -C {ROOT} archive {ref} priorkit cli schemas | tar -x -C {raw}", shell=True, check=True)
    (raw / "priorkit").rename(dest / "priorkit")
    (raw / "cli").rename(dest / "priorkit" / "cli")
    (raw / "schemas").rename(dest / "priorkit" / "schemas")
    raw.rmdir()
    return dest


def make_fleet(work: Path, logs: int, frames: int) -> Path:
    """K GPS logs along the real Pittsburgh roads and a config that extracts SD vector + SD raster."""
    from drive import drive_poses, write_gps_log

    from priorkit.geometry.projection import av2_city_crs
    from priorkit.sources.osm import project_roads, read_osm_roads

    osm = ROOT / "examples/pittsburgh/data/pittsburgh.osm.pbf"
    crs = av2_city_crs("PIT")
    network = project_roads(read_osm_roads(osm), crs)
    (work / "logs").mkdir(parents=True)
    for k in range(logs):
        poses = drive_poses(network, frames, spacing_m=1.0, seed=k)
        write_gps_log(work / "logs" / f"drive_{k:04d}.parquet", crs, poses)
    cfg = work / "fleet.toml"
    cfg.write_text(
        f'[frames]\nsource = "gps"\nlogs = ["{work}/logs/*.parquet"]\n\n[sd]\nosm = "{osm}"\n\n'
        f'[output]\nframes_per_shard = 1000\n\n[cache]\ndir = "{work}/cache"\n'
    )
    return cfg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", type=int, default=50)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--baseline-ref", default="4001871", help="the commit to compare against")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-sd-per-log-"))
    base_src, this_src = layout(work / "baseline-src", args.baseline_ref), layout(work / "this-src", None)
    cfg = make_fleet(work, args.logs, args.frames)
    envs = {
        "baseline": {**os.environ, "BENCH_SRC": str(base_src)},
        "this": {**os.environ, "BENCH_SRC": str(this_src)},
    }
    for name, env in envs.items():  # each version imports its own priorkit
        where = subprocess.run([sys.executable, "-c", _LAUNCH + "import priorkit; print(priorkit.__file__)"], env=env,
                               capture_output=True, text=True, check=True).stdout.strip()
        assert where.startswith(str(base_src if name == "baseline" else this_src)), (name, where)
    results: dict[str, dict[str, list[float]]] = {n: {"sd_build_ms": [], "cli_s": []} for n in envs}
    for r in range(args.rounds):
        for name, env in envs.items():
            out = subprocess.run([sys.executable, "-c", _SD_BUILD, str(cfg)], env=env, capture_output=True, text=True, check=True)
            per_log = json.loads(out.stdout)[1:]
            results[name]["sd_build_ms"].append(1000 * statistics.median(per_log))
            t = time.perf_counter()
            subprocess.run(
                [sys.executable, "-c", _LAUNCH + "from priorkit.cli import main; main()", "extract", str(cfg), "--out",
                 str(work / f"out-{name}-{r}"), "-q"],
                env=env, check=True, capture_output=True,
            )
            results[name]["cli_s"].append(time.perf_counter() - t)
    summary = {n: {k: round(statistics.median(v), 3) for k, v in m.items()} for n, m in results.items()}
    frames_total = args.logs * args.frames
    for n in summary:
        summary[n]["frames_per_s"] = round(frames_total / summary[n]["cli_s"], 1)
    summary["ratio_sd_build_baseline_over_this"] = round(summary["baseline"]["sd_build_ms"] / summary["this"]["sd_build_ms"], 2)
    summary["ratio_cli_baseline_over_this"] = round(summary["baseline"]["cli_s"] / summary["this"]["cli_s"], 2)
    summary["logs"], summary["frames_per_log"], summary["rounds"] = args.logs, args.frames, args.rounds
    summary["raw"] = results
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
