"""How well an 11-point polyline keeps its source's shape, per ``[window] max_polyline_length_m``.

On the real demo log (160 frames) and on frames along its map's lanes (every ``--lane-spacing`` m),
perturbation off, for the HD prior (the map's road boundaries) and the SD prior (OSM roads): the worst and
95th-percentile one-sided Hausdorff distances (source -> prior, prior -> source; see
``tests/priors/shape_check.py``), and polylines per frame. Run::

    .venv/bin/python benchmarks/bench_polyline_shape.py --lengths inf 20 10 5 3

The default (``priorkit.config.DEFAULT_MAX_POLYLINE_LENGTH_M``) is chosen from this table: the longest
limit whose worst case stays within one pixel (0.3 m).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "priors"))

from shape_check import frame_shape_error, source_lines  # noqa: E402

from priorkit.config import load_config  # noqa: E402
from priorkit.pipeline import LogExtractor, read_log_frames  # noqa: E402

EXAMPLES = REPO / "examples" / "pittsburgh"


def frame_sets(lane_spacing_m: float) -> dict[str, tuple]:
    """{name: (config without window override, frames)}: the demo log and its lane frames, unperturbed."""
    out = {}
    demo = load_config(EXAMPLES / "demo.toml")
    out["demo log"] = (demo, read_log_frames(demo, demo.frames.logs[0])[0])
    lanes = load_config(EXAMPLES / "lanes.toml")
    lanes = lanes.replace(
        hd=dataclasses.replace(lanes.hd, perturb=None),
        frames=dataclasses.replace(lanes.frames, lane_spacing_m=lane_spacing_m),
    )
    out["lane frames"] = (lanes, read_log_frames(lanes, lanes.frames.logs[0])[0])
    return out


def measure(config, frames, max_len: float) -> dict[str, dict[str, float]]:
    """Per prior: worst / p95 of both one-sided distances and the mean polylines per frame."""
    config = config.replace(window=dataclasses.replace(config.window, max_polyline_length_m=max_len))
    ex = LogExtractor.for_log(config, frames)
    values = ex.values(np.arange(len(frames)))
    hd_map = ex.priors["hd"].source.hd_map
    net = ex.priors["sd"].source.network
    sources = {"hd": source_lines(*hd_map.polylines(2)), "sd": source_lines(net.coords, net.offsets)}
    out = {}
    for name in ("hd", "sd"):
        lines, tree = sources[name]
        a, b, n = [], [], []
        for i, v in enumerate(values[name]):
            if not hasattr(v, "points"):
                continue
            e = frame_shape_error(lines, tree, config.window, frames.x_m[i], frames.y_m[i], frames.yaw_rad[i], v.points)
            a.append(e.source_to_prior_m)
            b.append(e.prior_to_source_m)
            n.append(v.count)
        out[name] = {
            "frames": len(a),
            "src->prior max": max(a), "src->prior p95": float(np.percentile(a, 95)),
            "prior->src max": max(b), "prior->src p95": float(np.percentile(b, 95)),
            "polylines/frame": float(np.mean(n)),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lengths", nargs="+", type=float, default=[math.inf, 20.0, 10.0, 5.0])
    ap.add_argument("--lane-spacing", type=float, default=1.0)
    args = ap.parse_args()
    sets = frame_sets(args.lane_spacing)
    print(f"{'frames':12} {'L m':>5} {'prior':5} {'n':>5} {'src->prior max':>15} {'p95':>6} {'prior->src max':>15} {'p95':>6} {'lines/frame':>11}")
    for name, (config, frames) in sets.items():
        for max_len in args.lengths:
            for prior, r in measure(config, frames, max_len).items():
                print(f"{name:12} {max_len:>5g} {prior:5} {r['frames']:>5} {r['src->prior max']:>15.3f} {r['src->prior p95']:>6.3f} "
                      f"{r['prior->src max']:>15.3f} {r['prior->src p95']:>6.3f} {r['polylines/frame']:>11.1f}")


if __name__ == "__main__":
    main()
