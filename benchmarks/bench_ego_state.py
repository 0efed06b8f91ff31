"""What schema v1.1's ego state costs, on the real demo log (160 frames at 10 Hz, 2,600 full-rate poses).

    .venv/bin/python benchmarks/bench_ego_state.py [--rounds 7]

One process, one core (torch, OpenCV and pyarrow limited to one thread). Interleaved rounds, best and
median of each:

1. extract: ``LogExtractor.ego(positions)`` (the ego state of a shard's frames from the full-rate poses)
   against ``LogExtractor.records(positions)`` (the whole per-shard extraction it is part of: SD, SD raster,
   HD, ground truth and the ego state), for the demo's 100-frame shard; reported as the ego state's share.
2. read: ``PriorDataset(dir, decode_images=False)`` reading every sample with a cold cache, on the demo
   shards (v1.1: ego columns decoded into every item) against the same shards rewritten as schema v1.0
   (no ego columns: items carry the absent ego state), as the ratio v1.1 / v1.0.

Not a timed test; the machine may be shared (say so with the figures).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "data"))
os.environ.setdefault("OMP_NUM_THREADS", "1")


def _time(fn, repeat: int) -> float:
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat



def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()
    import cv2
    import numpy as np
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    import pyarrow as pa

    pa.set_cpu_count(1)
    sys.path.insert(0, str(ROOT))
    import priorkit
    from priorkit.pipeline.extractor import LogExtractor
    from priorkit.pipeline.frames import read_log_frames
    from priorkit.torch import PriorDataset
    from ego_fixtures import as_v1_0

    config = priorkit.load_config(ROOT / "examples" / "pittsburgh" / "demo.toml")
    frames = read_log_frames(config, config.frames.logs[0])[0]
    ex = LogExtractor.for_log(config, frames)
    positions = np.arange(100)
    ego_t, rec_t = [], []
    for _ in range(args.rounds):
        ego_t.append(_time(lambda: ex.ego(positions), 20))
        rec_t.append(_time(lambda: ex.records(positions), 1))
    print(f"poses in the track: {len(frames.track)}, frames: {len(frames)}")
    print(f"ego state of 100 frames: best {min(ego_t) * 1e3:.2f} ms (median {statistics.median(ego_t) * 1e3:.2f})")
    print(f"records() of 100 frames: best {min(rec_t) * 1e3:.1f} ms (median {statistics.median(rec_t) * 1e3:.1f})")
    print(f"ego state share of the per-shard extraction: {min(ego_t) / min(rec_t):.2%} (best / best)")

    with tempfile.TemporaryDirectory() as tmp:
        new = Path(tmp) / "v11"
        priorkit.extract(config, new)
        old = Path(tmp) / "v10"
        as_v1_0(new, old)

        def read_all(root: Path) -> None:
            ds = PriorDataset(root, decode_images=False, cache_row_groups=1)
            for i in range(len(ds)):
                ds[i]

        t_new, t_old = [], []
        for _ in range(args.rounds):
            t_new.append(_time(lambda: read_all(new), 1))
            t_old.append(_time(lambda: read_all(old), 1))
        print(f"read 160 samples, v1.1 shards: best {min(t_new) * 1e3:.1f} ms (median {statistics.median(t_new) * 1e3:.1f})")
        print(f"read 160 samples, v1.0 shards: best {min(t_old) * 1e3:.1f} ms (median {statistics.median(t_old) * 1e3:.1f})")
        print(f"ratio v1.1 / v1.0: {min(t_new) / min(t_old):.2f} (best / best), "
              f"{statistics.median(t_new) / statistics.median(t_old):.2f} (median / median)")


if __name__ == "__main__":
    main()
