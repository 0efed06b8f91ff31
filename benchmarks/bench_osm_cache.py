"""An OSM extract of any size, read once: the demo CLI on a 56 MB extract, against the city extract alone.

    .venv/bin/python benchmarks/bench_osm_cache.py [--copies 64] [--rounds 3] [--baseline-ref 4001871] [--extract F]

Builds (in a temp dir, never committed) the bundled Pittsburgh extract copied ``--copies`` times at
whole-degree offsets, the original in place (``tests/data/osm_synth.py``, written with pyosmium; 64
copies: about 56 MB), then runs ``priorkit extract examples/pittsburgh/demo.toml`` (the config copied
with ``[sd] osm`` pointed at one extract and ``[cache] dir`` in the temp dir) as a subprocess, measuring
wall time and peak RSS (``/usr/bin/time -v``) for:

  a. the city extract alone (the baseline; read directly, as ``osm_cache = "auto"`` does for small files);
  b. the big extract, first run: the road cache is built;
  c. the big extract, second run: the cache is warm;
  base-b. optionally (``--baseline-ref``) the big extract through the baseline commit's own code, once.

(a) and (c) are repeated ``--rounds`` times, interleaved; medians are reported. The SD columns of the
(a) and (c) shards are compared. Also a log's load from the warm cache alone (open the cache, load the
tiles of the demo log's windows), time and peak RSS in a fresh process. Prints JSON. Not a test.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "data"))
sys.path.insert(0, str(ROOT / "benchmarks"))

DEMO = ROOT / "examples/pittsburgh/demo.toml"
CITY = ROOT / "examples/pittsburgh/data/pittsburgh.osm.pbf"

_LOAD = r"""
import json, resource, sys, time
t0 = time.perf_counter()
from priorkit.config import load_config
from priorkit.pipeline.frames import iter_log_frames
from priorkit.sources.osm_log import choose_extract
config = load_config(sys.argv[1])
frames = next(iter(iter_log_frames(config)))
t1 = time.perf_counter()
extract, roads = choose_extract(config, frames)
t2 = time.perf_counter()
print(json.dumps({"load_s": round(t2 - t1, 4), "imports_and_log_s": round(t1 - t0, 3), "pieces": roads.count,
                  "tiles": len(extract.cache.tiles), "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def config_for(work: Path, name: str, osm: Path) -> Path:
    text = DEMO.read_text().replace('"data/', f'"{DEMO.parent}/data/')
    text = text.replace(f'osm = "{DEMO.parent}/data/pittsburgh.osm.pbf"', f'osm = "{osm}"')
    text = text.replace('dir = ".priorkit-cache"', f'dir = "{work / "cache"}"')
    cfg = work / f"{name}.toml"
    cfg.write_text(text)
    return cfg


def timed(cmd: list[str], env: dict[str, str] | None = None) -> dict[str, float]:
    """Wall time and peak RSS of a command (``/usr/bin/time -v``); fails loudly on a non-zero exit."""
    p = subprocess.run(["/usr/bin/time", "-v", *cmd], capture_output=True, text=True, env=env)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stdout}\n{p.stderr[-3000:]}")
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (?:(\d+):)?(\d+):([\d.]+)", p.stderr)
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr)
    h, m, s = (float(g) if g else 0.0 for g in wall.groups())
    return {"wall_s": round(3600 * h + 60 * m + s, 2), "peak_rss_mb": round(int(rss.group(1)) / 1024, 1)}


def sd_columns_equal(a: Path, b: Path) -> bool:
    import pyarrow.parquet as pq

    ta, tb = pq.read_table(a).sort_by("timestamp_ns"), pq.read_table(b).sort_by("timestamp_ns")
    cols = [c for c in ta.column_names if c.startswith("sd")]
    return bool(cols) and ta.num_rows == tb.num_rows and all(ta.column(c).equals(tb.column(c)) for c in cols)


def main() -> None:
    import os

    from bench_sd_per_log import _LAUNCH, layout
    from osm_synth import copy_on_grid

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--copies", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--baseline-ref", default=None, help="also run (b) once with this commit's code (slow: ~2 GB)")
    ap.add_argument("--extract", type=Path, default=None, help="reuse a grid extract made before")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-osm-cache-"))
    big = args.extract or copy_on_grid(CITY, work / f"pittsburgh-x{args.copies}.osm.pbf", args.copies)
    exe = [sys.executable, "-c", _LAUNCH + "from priorkit.cli import main; main()"]
    env = {**os.environ, "BENCH_SRC": str(layout(work / "this-src", None))}
    city_cfg, big_cfg = config_for(work, "city", CITY), config_for(work, "big", big)
    res: dict[str, object] = {"extract_mb": round(big.stat().st_size / 2**20, 1), "copies": args.copies}
    if args.baseline_ref:
        base_env = {**os.environ, "BENCH_SRC": str(layout(work / "baseline-src", args.baseline_ref))}
        res["base_b"] = timed([*exe, "extract", str(big_cfg), "--out", str(work / "out-base"), "-q"], base_env)
    a_runs, c_runs = [timed([*exe, "extract", str(city_cfg), "--out", str(work / "out-a"), "-q"], env)], []
    res["b"] = timed([*exe, "extract", str(big_cfg), "--out", str(work / "out-b"), "-q"], env)
    for r in range(args.rounds):
        c_runs.append(timed([*exe, "extract", str(big_cfg), "--out", str(work / f"out-c{r}"), "-q", "--overwrite"], env))
        if r + 1 < args.rounds:
            a_runs.append(timed([*exe, "extract", str(city_cfg), "--out", str(work / f"out-a{r}"), "-q", "--overwrite"], env))
    med = lambda runs, k: round(statistics.median(x[k] for x in runs), 2)  # noqa: E731
    res["a"] = {"wall_s": med(a_runs, "wall_s"), "peak_rss_mb": med(a_runs, "peak_rss_mb"), "runs": a_runs}
    res["c"] = {"wall_s": med(c_runs, "wall_s"), "peak_rss_mb": med(c_runs, "peak_rss_mb"), "runs": c_runs}
    res["c_over_a_time"] = round(res["c"]["wall_s"] / res["a"]["wall_s"], 2)
    res["c_over_a_rss"] = round(res["c"]["peak_rss_mb"] / res["a"]["peak_rss_mb"], 2)
    res["b_under_1_gib"] = res["b"]["peak_rss_mb"] < 1024
    res["sd_identical_a_c"] = sd_columns_equal(work / "out-a", work / "out-c0")
    res["sd_identical_a_b"] = sd_columns_equal(work / "out-a", work / "out-b")
    if args.baseline_ref:
        res["sd_identical_a_base_b"] = sd_columns_equal(work / "out-a", work / "out-base")
    load = subprocess.run([sys.executable, "-c", _LAUNCH + _LOAD, str(big_cfg)], env=env, capture_output=True, text=True, check=True)
    res["log_load_warm"] = json.loads(load.stdout)
    cache_dirs = list((work / "cache" / "osm" / "roads").glob("*/meta.json"))
    if cache_dirs:
        meta = json.loads(cache_dirs[0].read_text())
        res["cache"] = {"tiles": len(meta["tiles"]), "files": len(meta["files"]), "pieces": meta["pieces"],
                        "build_s": meta["build_s"], "node_index": meta["node_index"],
                        "mb": round(sum(p.stat().st_size for p in cache_dirs[0].parent.rglob("*.parquet")) / 2**20, 1)}
    print(json.dumps(res, indent=1))
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
