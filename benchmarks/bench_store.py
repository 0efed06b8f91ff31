"""PriorStore lookups/s (priors by (log_id, timestamp_ns)) against naive scans, in the same run, on the
real demo shards (160 frames of a real Argoverse 2 log, two Parquet shards, three 64-frame row groups).

    .venv/bin/python benchmarks/bench_store.py [--rounds 5] [--lookups 2000] [--shards DIR]

One process, one core (torch, OpenCV and pyarrow limited to one thread). Lookups are random keys of the
folder (seeded, with replacement). Each figure is the best of ``--rounds`` rounds (the median beside it).

- priorkit ``get``: ``PriorStore(dir, decode_images=False).get(log_id, t)`` -> the batch-contract sample
  (vector priors and ground truth as tensors, images left encoded). "warm": the default LRU (8 row
  groups) holds the whole demo after the first lookups; "cold": ``cache_row_groups=1``, so most lookups
  read and decode a row group again (the demo is small: a big folder behaves like "cold").
- priorkit ``get`` with decoded images (both 3 x H x W rasters decoded), warm.
- baseline "scan": per lookup, ``pyarrow.dataset`` over the folder's Parquet shards with a filter on
  ``log_id`` and ``timestamp_ns`` (pushdown to row-group statistics), the row as ``to_pylist()`` (no
  tensors, no resampling: less work than priorkit's).
- baseline "in-memory filter": the whole folder read once (not timed), then per lookup a boolean mask
  over the key columns, ``filter`` and ``to_pylist()``.

The ratio reported is priorkit warm ``get`` / each baseline. Not a timed test.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _best(fn: Callable[[], int], rounds: int) -> tuple[float, float]:
    """(best, median) lookups/s over ``rounds`` runs of ``fn`` (which returns the lookups it made)."""
    rates = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        n = fn()
        rates.append(n / (time.perf_counter() - t0))
    return max(rates), statistics.median(rates)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--lookups", type=int, default=2000, help="lookups per round for priorkit")
    ap.add_argument("--scan-lookups", type=int, default=100, help="lookups per round for the scan baseline")
    ap.add_argument("--shards", type=Path, help="an output folder to use instead of extracting the demo")
    args = ap.parse_args()

    import cv2
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.dataset as pads
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    pa.set_cpu_count(1)
    pa.set_io_thread_count(1)

    import priorkit
    from priorkit.shards.manifest import load_manifest
    from priorkit.torch import PriorStore

    tmp = None
    if args.shards is None:
        tmp = tempfile.TemporaryDirectory()
        out = Path(tmp.name) / "demo"
        report = priorkit.extract(priorkit.load_config(ROOT / "examples/pittsburgh/demo.toml"), out)
        assert report.ok, report
    else:
        out = args.shards

    t0 = time.perf_counter()
    warm = PriorStore(out, decode_images=False)
    build_s = time.perf_counter() - t0
    cold = PriorStore(out, decode_images=False, cache_row_groups=1)
    images = PriorStore(out, decode_images=True)
    keys = warm.keys()
    rng = np.random.default_rng(0)
    picks = [keys[i] for i in rng.integers(0, len(keys), size=max(args.lookups, args.scan_lookups))]

    def store_run(store: PriorStore, n: int) -> Callable[[], int]:
        def run() -> int:
            for log, t in picks[:n]:
                s = store.get(log, t)
                assert s["timestamp_ns"] == t
            return n
        return run

    files = [str(out / e.name) for e in load_manifest(out).shards.values() if e.format == "parquet"]
    dataset = pads.dataset(files, format="parquet")

    def scan_run() -> int:
        n = args.scan_lookups
        for log, t in picks[:n]:
            rows = dataset.to_table(filter=(pc.field("log_id") == log) & (pc.field("timestamp_ns") == t)).to_pylist()
            assert len(rows) == 1 and rows[0]["timestamp_ns"] == t
        return n

    table = dataset.to_table()
    log_col, ts_col = table.column("log_id"), table.column("timestamp_ns")

    def memory_run() -> int:
        n = min(args.lookups, 500)
        for log, t in picks[:n]:
            mask = pc.and_(pc.equal(log_col, log), pc.equal(ts_col, t))
            rows = table.filter(mask).to_pylist()
            assert len(rows) == 1
        return n

    results = {
        "priorkit get, warm": _best(store_run(warm, args.lookups), args.rounds),
        "priorkit get, cold (1 row group cached)": _best(store_run(cold, args.lookups), args.rounds),
        "priorkit get, warm, images decoded": _best(store_run(images, min(args.lookups, 500)), args.rounds),
        "baseline scan (pyarrow.dataset filter per lookup)": _best(scan_run, args.rounds),
        "baseline in-memory filter (folder read once)": _best(memory_run, args.rounds),
    }
    print(f"shards: {out} ({len(keys)} frames, {len(warm.logs)} log(s)); index built in {build_s * 1e3:.1f} ms")
    for name, (best, med) in results.items():
        print(f"  {name:<52} {best:>10,.0f} lookups/s (median {med:,.0f})")
    ref = results["priorkit get, warm"][0]
    print(f"ratio priorkit warm get / scan baseline:      {ref / results['baseline scan (pyarrow.dataset filter per lookup)'][0]:.1f}x")
    print(f"ratio priorkit warm get / in-memory baseline: {ref / results['baseline in-memory filter (folder read once)'][0]:.1f}x")
    cold_ratio = results["priorkit get, cold (1 row group cached)"][0] / results["baseline scan (pyarrow.dataset filter per lookup)"][0]
    print(f"ratio priorkit cold get / scan baseline:      {cold_ratio:.1f}x")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
