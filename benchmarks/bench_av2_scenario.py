"""Per-scenario overhead of ``[frames] source = "av2-scenario"`` runs, measured through the CLI end to end.

Writes N Argoverse 2 forecasting scenarios with the av2 package (tests/data/av2_scenarios.py: the demo
log's poses and map, 110 timesteps each, the map hard-linked per scenario but parsed per scenario as a
real run must), then runs ``priorkit extract CONFIG -j 1`` with SD vector + HD at two scenario counts and
two frame rates (every timestep: 110 frames; 1 Hz: 11 frames), interleaved. The wall time is fitted as
``T = c + N * (a + b * F)``: ``a`` is the per-scenario overhead (reading the scenario and its map,
building the log's sources, writing its shard), ``b`` the per-frame cost, ``c`` the run's fixed cost.

    python benchmarks/bench_av2_scenario.py --scenarios 50 200 --repeat 1
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "data"))

from av2_scenarios import demo_states, write_scenario  # noqa: E402

OSM = ROOT / "examples/pittsburgh/data/pittsburgh.osm.pbf"


def make_scenarios(root: Path, n: int) -> float:
    """Write n scenarios under root/train; returns seconds per scenario spent writing (av2 + pandas)."""
    states = demo_states()
    t0 = time.perf_counter()
    for i in range(n):
        write_scenario(root / "train", f"scen-{i:05d}", first=i % 31, link_map=True, states=states)
    return (time.perf_counter() - t0) / max(n, 1)


def write_config(path: Path, logs_glob: str, rate_hz: float | None) -> None:
    rate = f"rate_hz = {rate_hz}\n" if rate_hz else ""
    path.write_text(
        f'[frames]\nsource = "av2-scenario"\nlogs = ["{logs_glob}"]\n{rate}\n'
        f'[sd]\nosm = "{OSM}"\n\n[hd]\n\n[output]\nframes_per_shard = 1000\n'
    )


def run_extract(config: Path, out: Path) -> tuple[float, int]:
    t0 = time.perf_counter()
    proc = subprocess.run([str(Path(sys.executable).parent / "priorkit"), "extract", str(config), "--out", str(out),
                           "--overwrite", "-j", "1", "--json"], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"extract failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return wall, int(json.loads(proc.stdout)["frames_written"])


def breakdown(root: Path, n: int = 31) -> None:
    """In process, per scenario: read it, parse its map, build the log's sources, extract + write (medians)."""
    from priorkit.config import config_from_dict
    from priorkit.pipeline import LogExtractor, shard_tasks
    from priorkit.pipeline.writer import write_shard
    from priorkit.sources.av2_scenario import read_av2_scenario
    from priorkit.sources.hd_loader import load_hd_map

    states = demo_states()
    dirs = [write_scenario(root / "bd" / "train", f"s{i:03d}", first=i % 31, states=states, link_map=True) for i in range(n)]
    for label, sections in (("SD + HD", {"sd": {"osm": str(OSM)}, "hd": {}}), ("HD only", {"hd": {}})):
        cfg = config_from_dict({"frames": {"source": "av2-scenario", "logs": [str(d) for d in dirs]}, **sections})
        out = root / "bd" / label.replace(" ", "").replace("+", "")
        out.mkdir(parents=True)
        rows = []
        for i, d in enumerate(dirs):
            t0 = time.perf_counter()
            frames = read_av2_scenario(d)
            t1 = time.perf_counter()
            load_hd_map(frames, cfg.hd)
            t2 = time.perf_counter()
            ex = LogExtractor.for_log(cfg, frames)
            t3 = time.perf_counter()
            for si, pos in shard_tasks(frames, 1000):
                assert write_shard(ex, out, si, pos).error is None
            t4 = time.perf_counter()
            if i:  # the first pays the imports and the OSM parse
                rows.append([t1 - t0, t2 - t1, t3 - t2, t4 - t3])
        r = np.median(np.array(rows), axis=0) * 1e3
        print(f"in process, {label}: read scenario {r[0]:.1f} ms, parse its map {r[1]:.1f} ms, build sources "
              f"{r[2]:.1f} ms, its 110 frames + shard {r[3]:.1f} ms (medians of {len(rows)})", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, nargs=2, default=[50, 200], metavar=("N1", "N2"))
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--breakdown-only", action="store_true", help="only the in-process per-scenario breakdown")
    args = ap.parse_args()
    n1, n2 = args.scenarios
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        breakdown(tmp)
        if args.breakdown_only:
            return
        write_s = make_scenarios(tmp / "big", n2)
        (tmp / "small" / "train").mkdir(parents=True)
        for p in sorted((tmp / "big" / "train").iterdir())[:n1]:
            (tmp / "small" / "train" / p.name).symlink_to(p)
        rows = []
        for rep in range(args.repeat):
            for n, sub in ((n1, "small"), (n2, "big")):
                for rate in (None, 1.0):
                    cfg = tmp / f"cfg-{sub}-{rate}.toml"
                    write_config(cfg, str(tmp / sub / "train" / "*"), rate)
                    wall, frames = run_extract(cfg, tmp / f"out-{sub}-{rate}")
                    rows.append((n, frames / n, wall))
                    print(f"N={n:5d} frames/scenario={frames / n:6.1f} wall={wall:7.2f} s "
                          f"({frames / wall:,.0f} frames/s)", flush=True)
        # Least squares: wall = c + N * a + (N * F) * b
        A = np.array([[1.0, n, n * f] for n, f, _ in rows])
        y = np.array([w for _, _, w in rows])
        (c, a, b), *_ = np.linalg.lstsq(A, y, rcond=None)
        print(f"\nwriting scenarios with the av2 package: {write_s * 1e3:.1f} ms each")
        print(f"fit over {len(rows)} runs: run fixed cost c = {c:.2f} s, per-scenario overhead a = {a * 1e3:.1f} ms, "
              f"per-frame b = {b * 1e3:.2f} ms ({1 / b:,.0f} frames/s/core)")


if __name__ == "__main__":
    main()
