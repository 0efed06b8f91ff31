"""HD prior + ground truth frames/s per core once the map is loaded, against a naive baseline, and the
Argoverse 2 map-archive parse time.

    .venv/bin/python benchmarks/bench_hd.py [--frames 3000] [--repeat 5]

Frames: the demo log's map sampled along its lanes (``priorkit.sources.lanes``, 2 m), so the windows
cover the whole map rather than one street. Both paths run in one process on one core; each is timed over several rounds and the best round is
reported (the median beside it), since a shared machine's load only ever slows a round down.
Frames per CPU second (process time) are printed too: on a loaded machine they are closer to what
one free core does.
``--tile-map N`` replicates the map N x N times (400 m apart) to show how each path scales with the
map's size (the baseline intersects every element in every frame; priorkit queries an index).

- priorkit: ``HdVectorPrior.extract`` + ``GroundTruthPrior.extract`` over shards of 1,000 frames (one bulk STRtree query of segment chunks,
  a vectorised transform, Liang-Barsky clip and resample per frame).
- baseline "naive-shapely": per frame, build the rotated window polygon and ``shapely.intersection`` it
  with every map element (all boundary rings, dividers and crossing rings, as shapely lines in the log
  CRS), then move the parts into the ego frame and resample the boundaries to P points.
- parse: ``read_av2_map`` of the demo archive (JSON, painted-divider merge, drivable-area union, lane
  centrelines, STRtree), best of ``--repeat``; the road centrelines, built on first use by ``align``
  only, are timed apart.

Targets: >= 2,000 frames/s per core for HD + GT, parse < 100 ms. Not a timed test: prints figures only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import shapely

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from priorkit.config import EgoWindow  # noqa: E402
from priorkit.geometry.polylines import resample_pieces  # noqa: E402
from priorkit.geometry.se2 import world_to_ego  # noqa: E402
from priorkit.priors.ground_truth import GroundTruthPrior  # noqa: E402
from priorkit.priors.hd_vector import HdSource, HdVectorPrior  # noqa: E402
from priorkit.sources.av2 import read_av2_log  # noqa: E402
from priorkit.sources.av2_map import read_av2_map  # noqa: E402
from priorkit.sources.lanes import lane_frames  # noqa: E402

LOG = Path(__file__).resolve().parents[1] / "examples/pittsburgh/data/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


def _naive(lines: np.ndarray, classes: np.ndarray, window: EgoWindow, pose) -> int:
    c, s = np.cos(pose.yaw_rad), np.sin(pose.yaw_rad)
    corners = window.corners_ego() @ np.array([[c, -s], [s, c]]).T + [pose.x_m, pose.y_m]
    win = shapely.Polygon(corners)
    parts = shapely.intersection(lines, win)
    n = 0
    for geom, cls in zip(parts, classes):
        if geom.is_empty:
            continue
        for part in shapely.get_parts(shapely.line_merge(geom) if geom.geom_type == "MultiLineString" else geom):
            if part.geom_type != "LineString" or part.length <= 1e-6:
                continue
            ego = world_to_ego(shapely.get_coordinates(part), pose.x_m, pose.y_m, pose.yaw_rad)
            if cls == 2:
                resample_pieces(ego, np.array([0, ego.shape[0]]), window.points_per_polyline)
            n += 1
    return n


def _tiled(hd, n: int):
    """The map replicated n x n times, 400 m apart (a bigger map with the same local density)."""
    from priorkit.sources.hd_map import HdMap

    shifts = [np.array([400.0 * i, 400.0 * j]) for i in range(n) for j in range(n)]

    def lines(k):
        c, o = hd.polylines(k)
        return [c[o[i] : o[i + 1]] + d for d in shifts for i in range(len(o) - 1)]

    drivable = shapely.union_all([shapely.transform(hd.coverage, lambda xy, d=d: xy + d) for d in shifts])
    return HdMap.from_layers(
        dataset=hd.dataset, name=f"{hd.name}x{n}", source_path=hd.source_path, crs=hd.crs, dividers=lines(0),
        ped_crossings=lines(1), boundaries=lines(2), lanes=[], lane_two_way=[], lane_ids=[], roads=[],
        drivable=drivable, attribution=hd.attribution, log_id=hd.log_id,
    )


def _time_roads(log) -> float:
    """Time to build the road centrelines (done on first use, by ``align`` only)."""
    hd = read_av2_map(log.map_path, log.crs)
    t = time.perf_counter()
    hd.road_offsets
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--tile-map", type=int, default=1, help="replicate the demo map N x N (400 m apart) to mimic a city map")
    args = ap.parse_args()
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass
    log = read_av2_log(LOG)
    parse_s = []
    parse_cpu = []
    for _ in range(args.repeat):
        t = time.perf_counter()
        tc = time.process_time()
        hd = read_av2_map(log.map_path, log.crs)
        parse_s.append(time.perf_counter() - t)
        parse_cpu.append(time.process_time() - tc)
    hd = hd.for_log(log.log_id)
    if args.tile_map > 1:
        hd = _tiled(hd, args.tile_map)
    window = EgoWindow()
    frames = lane_frames(read_av2_map(log.map_path, log.crs), 2.0, split_val_fraction=0.0)
    take = np.arange(args.frames) % len(frames)
    poses = [frames.pose(i) for i in take.tolist()]
    frames = frames.subset(take)
    shards = np.array_split(np.arange(args.frames), max(1, args.frames // 1000))

    def run() -> int:
        # Built per round, as per log in a run: the source's one-shard crop cache starts empty.
        source = HdSource.from_map(hd, window, frames)
        prior, gt = HdVectorPrior(source), GroundTruthPrior(source)
        n = 0
        for positions in shards:
            prior.extract(positions)
            n += sum(e.count for e in gt.extract(positions))
        return n

    run()  # warm-up
    rounds = []
    cpu_rounds = []
    n_ours = 0
    for _ in range(args.repeat):
        t = time.perf_counter()
        tc = time.process_time()
        n_ours = run()
        rounds.append(time.perf_counter() - t)
        cpu_rounds.append(time.process_time() - tc)
    ours_s = min(rounds)
    el = hd.elements
    lines = np.array(
        [shapely.LineString(el.coords[el.offsets[i] : el.offsets[i + 1]]) for i in range(el.count)], dtype=object
    )
    n_naive_frames = min(args.frames, 1000)
    naive_rounds = []
    naive_cpu = []
    n_naive = 0
    for _ in range(max(1, args.repeat // 2)):
        t = time.perf_counter()
        tc = time.process_time()
        n_naive = 0
        for p in poses[:n_naive_frames]:
            n_naive += _naive(lines, el.classes, window, p)
        naive_rounds.append(time.perf_counter() - t)
        naive_cpu.append(time.process_time() - tc)
    naive_s = min(naive_rounds)
    ours_fps = args.frames / ours_s
    naive_fps = n_naive_frames / naive_s
    print(
        json.dumps(
            {
                "frames": args.frames,
                "baseline": "naive-shapely: per frame, shapely.intersection of every map element with the rotated window",
                "map_tiles": args.tile_map**2,
                "map_elements": el.count,
                "map_segments": int(el.seg_start.shape[0]),
                "priorkit_hd_plus_gt_frames_per_s": round(ours_fps, 1),
                "priorkit_median_round_frames_per_s": round(args.frames / float(np.median(rounds)), 1),
                "priorkit_frames_per_cpu_s": round(args.frames / min(cpu_rounds), 1),
                "baseline_naive_shapely_frames_per_s": round(naive_fps, 1),
                "baseline_frames_per_cpu_s": round(n_naive_frames / min(naive_cpu), 1),
                "speedup": round(ours_fps / naive_fps, 1),
                "gt_elements_per_frame": round(n_ours / args.frames, 2),
                "av2_archive_parse_ms_best": round(min(parse_s) * 1e3, 1),
                "av2_archive_parse_ms_median": round(float(np.median(parse_s)) * 1e3, 1),
                "av2_archive_parse_cpu_ms_best": round(min(parse_cpu) * 1e3, 1),
                "road_centrelines_ms": round(_time_roads(log) * 1e3, 1),
                "targets": {"frames_per_s": 2000, "parse_ms": 100},
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
