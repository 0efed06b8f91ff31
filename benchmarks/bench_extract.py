"""The whole extract as a user runs it: ``priorkit extract`` end to end, against named baselines in one run.

Workload: frames every ``--lane-spacing`` m (default 0.1: about 10,000 frames) along the lanes of the
bundled Argoverse 2 demo map, all four priors and the ground truth (SD from the real Pittsburgh OSM
extract, the HD prior perturbed as ``examples/pittsburgh/lanes.toml`` does, JPEG satellite from an XYZ
server on 127.0.0.1 that this script starts, serving generated 512 px JPEG tiles), Parquet shards of
1,000 frames. Run::

    .venv/bin/python benchmarks/bench_extract.py [--baseline /path/to/r1/.venv/bin/priorkit]

Reported (JSON on stdout), each measured here in this run:

- ``cli``: wall time of ``priorkit extract CONFIG --out DIR -j N`` for each ``--jobs`` value, for this
  checkout's ``priorkit`` and, with ``--baseline``, for another installed priorkit (round 1: commit
  ``baf0e9a`` installed the same way, ``pip install -e .`` in a venv of its own), with the ratios.
  Tiles are fetched into each version's own cache first (``priorkit fetch``, not timed).
- ``fixed_s``: the per-run cost that does not grow with frames (importing priorkit, reading the OSM
  extract, sampling and splitting the lane frames, building every prior's source), measured apart;
  ``steady_frames_per_s_per_core``: frames / (wall at -j 1 - fixed).
- ``stages_us_per_frame``: in-process, one core, the per-frame cost of each prior, of building the
  Arrow table and of writing Parquet; plus the cost of a PNG instead of a JPEG satellite canvas.
- ``naive``: a per-frame baseline over ``--naive-frames`` frames (shapely per frame for the SD, HD and
  ground-truth priors, PIL for the SD raster, PIL rotate of a 3 x 3 tile mosaic for the satellite) and
  its ratio to the steady state.

Not a test: it prints figures. The machine is shared, so compare ratios within one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "benchmarks"))

from servers import TileServer  # noqa: E402

EXAMPLES = REPO / "examples" / "pittsburgh" / "data"
LOG = EXAMPLES / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
OSM = EXAMPLES / "pittsburgh.osm.pbf"


def jpeg_tile(z: int, x: int, y: int, size: int) -> bytes:
    """A textured 512 px JPEG tile, different per tile (like aerial imagery, not a flat colour)."""
    rng = np.random.default_rng([z, x, y])
    small = rng.integers(0, 256, size=(size // 8, size // 8, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def write_config(folder: Path, tiles: str, spacing_m: float, cache: str) -> Path:
    """The benchmark's run config (data by absolute path; its own tile cache)."""
    path = folder / f"{cache}.toml"
    path.write_text(f"""
[frames]
source = "lanes"
logs = ["{LOG}"]
lane_spacing_m = {spacing_m}
split_tile_m = 100.0
split_val_fraction = 0.2

[sd]
osm = "{OSM}"

[hd.perturb]
sigma_x_m = 1.0
sigma_y_m = 1.0
sigma_theta_rad = 0.02
dropout = 0.1
seed = 0

[satellite]
tiles = "{tiles}"
encoding = "jpeg"

[output]
format = ["parquet"]
frames_per_shard = 1000

[cache]
dir = "{cache}"
""")
    return path


def run_cli(exe: str, args: list[str], env: dict[str, str]) -> float:
    """Wall seconds of one priorkit command (it must succeed)."""
    t = time.perf_counter()
    proc = subprocess.run([exe, *args], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"{exe} {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return wall


def fixed_costs(exe: str, config_path: Path) -> dict[str, float]:
    """The per-run cost apart from frames: imports (a fresh interpreter), OSM parse, lane frames, sources."""
    python = str(Path(exe).parent / "python")
    t = time.perf_counter()
    subprocess.run([python, "-c", "import priorkit.cli"], check=True)
    imports = time.perf_counter() - t
    from priorkit.config import load_config
    from priorkit.pipeline import LogExtractor, read_log_frames
    from priorkit.sources.osm import read_osm_roads

    config = load_config(config_path)
    t = time.perf_counter()
    read_osm_roads(OSM)
    osm = time.perf_counter() - t
    t = time.perf_counter()
    frames = read_log_frames(config, config.frames.logs[0])[0]
    lanes = time.perf_counter() - t
    t = time.perf_counter()
    extractor = LogExtractor.for_log(config, frames)
    sources = time.perf_counter() - t
    return {"imports_s": imports, "osm_read_s": osm, "lane_frames_s": lanes, "prior_sources_s": sources,
            "total_s": imports + osm + lanes + sources, "_extractor": extractor}


def stage_costs(extractor, out: Path) -> dict[str, float]:
    """Per-frame microseconds of each prior, the Arrow table and the Parquet write, one core."""
    from priorkit.pipeline import shard_tasks
    from priorkit.shards.parquet import write_parquet_shard
    from priorkit.shards.schema import arrow_schema, records_to_table

    frames = extractor.frames
    config = extractor.config
    totals: dict[str, float] = {}
    n = 0
    metadata = extractor.metadata()
    schema = arrow_schema(config.window.points_per_polyline, metadata)
    for shard_index, positions in shard_tasks(frames, config.output.frames_per_shard):
        n += positions.size
        for name, prior in extractor.priors.items():
            # The SD raster and the ground truth reuse a gather / crop their twin made: time them apart
            # by clearing the one-shard caches first.
            for src in {id(getattr(p, "source", None)): getattr(p, "source", None) for p in extractor.priors.values()}.values():
                if src is not None and hasattr(src, "_last"):
                    src._last.clear()
            t = time.perf_counter()
            prior.extract(positions)
            totals[name] = totals.get(name, 0.0) + time.perf_counter() - t
        t = time.perf_counter()
        records = extractor.records(positions)
        totals["all priors together"] = totals.get("all priors together", 0.0) + time.perf_counter() - t
        t = time.perf_counter()
        table = records_to_table(records, schema)
        totals["arrow table"] = totals.get("arrow table", 0.0) + time.perf_counter() - t
        t = time.perf_counter()
        write_parquet_shard(table, out / f"stage-{shard_index}.parquet")
        totals["parquet write"] = totals.get("parquet write", 0.0) + time.perf_counter() - t
    out_us = {k: round(v / n * 1e6, 1) for k, v in totals.items()}
    # The price of a lossless satellite canvas: PNG vs JPEG encode of one real canvas.
    sat = extractor.priors["satellite"].renderer
    lon, lat = extractor.priors["satellite"].lon_deg[0], extractor.priors["satellite"].lat_deg[0]
    canvas = sat._render_corners_bgr(lon, lat)
    for ext, params, key in ((".jpg", [cv2.IMWRITE_JPEG_QUALITY, 90], "jpeg encode"), (".png", [cv2.IMWRITE_PNG_COMPRESSION, 3], "png encode")):
        t = time.perf_counter()
        for _ in range(200):
            cv2.imencode(ext, canvas, params)
        out_us[key] = round((time.perf_counter() - t) / 200 * 1e6, 1)
    return out_us


def naive_rate(extractor, n_frames: int, tiles_dir: dict) -> float:
    """Frames/s of the per-frame baseline over the first ``n_frames`` frames (one core)."""
    import shapely
    from PIL import Image, ImageDraw

    from bench_hd import _naive as naive_hd
    from bench_satellite import baseline_extract

    from priorkit.schemas import SD_DRAW_ORDER, SD_PALETTE_RGB

    frames, window = extractor.frames, extractor.config.window
    net = extractor.priors["sd"].source.network
    hd = extractor.priors["hd"].source.hd_map
    el = hd.elements
    hd_lines = np.array([shapely.LineString(el.coords[el.offsets[i]: el.offsets[i + 1]]) for i in range(el.count)], dtype=object)
    # OSM ways near the log (prefiltered once, so the baseline is not charged for the whole city).
    b = hd.bounds_m()
    box = shapely.box(b[0] - 100, b[1] - 100, b[2] + 100, b[3] + 100)
    ways = [shapely.LineString(net.coords[a:e]) for a, e in zip(net.offsets[:-1], net.offsets[1:]) if e - a >= 2]
    keep = [i for i, w in enumerate(ways) if w.intersects(box)]
    ways = [ways[i] for i in keep]
    classes = [int(net.sd_class[i]) for i in keep]
    p = window.points_per_polyline
    t0 = time.perf_counter()
    for i in range(min(n_frames, len(frames))):
        pose = frames.pose(i)
        ex, ey, yaw = pose.x_m, pose.y_m, pose.yaw_rad
        rect = shapely.affinity.rotate(shapely.box(ex - 30, ey - 15, ex + 30, ey + 15), yaw, origin=(ex, ey), use_radians=True)
        img = Image.new("RGB", (window.width_px, window.height_px))
        draw = ImageDraw.Draw(img)
        per_class: dict[int, list] = {}
        for way, c in zip(ways, classes):
            if not way.intersects(rect):
                continue
            ego = shapely.affinity.rotate(shapely.affinity.translate(way.intersection(rect), -ex, -ey), -yaw, origin=(0, 0), use_radians=True)
            for part in getattr(ego, "geoms", [ego]):
                if part.geom_type == "LineString" and part.length > 0:
                    [part.interpolate(t, normalized=True) for t in np.linspace(0, 1, p)]
                    per_class.setdefault(c, []).append(list(part.coords))
        for c in SD_DRAW_ORDER:
            for coords in per_class.get(c, []):
                draw.line([((15 - yy) / 0.3 - 0.5, (30 - xx) / 0.3 - 0.5) for xx, yy in coords], fill=SD_PALETTE_RGB[c], width=5)
        img.save(__import__("io").BytesIO(), format="PNG")
        naive_hd(hd_lines, el.classes, window, pose)  # HD prior and ground truth
        baseline_extract(tiles_dir, pose, window, frames.crs, 512, 90)
    return min(n_frames, len(frames)) / (time.perf_counter() - t0)


class _Tiles(dict):
    """Decoded tiles by (z, x, y); a tile the fetch did not need reads as grey."""

    def __missing__(self, key: tuple) -> np.ndarray:
        return np.full((512, 512, 3), 128, np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lane-spacing", type=float, default=0.1)
    ap.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--baseline", help="another installed priorkit executable to run the same way (round 1)")
    ap.add_argument("--naive-frames", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3, help="CLI runs per setting, interleaved (the best is reported)")
    ap.add_argument("--keep", help="keep the work folder here")
    args = ap.parse_args()
    ours = str(Path(sys.executable).parent / "priorkit")
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-extract-"))
    work.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k != "MAPBOX_ACCESS_TOKEN"}
    versions = {"this": ours}
    if args.baseline:
        versions["baseline"] = args.baseline
    result: dict = {"workload": {"lane_spacing_m": args.lane_spacing, "satellite": "512 px JPEG tiles from 127.0.0.1, JPEG q90 canvas",
                                 "output": "parquet, 1000 frames/shard", "cpu_count": os.cpu_count()}, "cli": {}}
    with TileServer(make_tile=jpeg_tile) as server:
        configs = {name: write_config(work, server.template(), args.lane_spacing, f"cache-{name}") for name in versions}
        for name, exe in versions.items():
            run_cli(exe, ["fetch", str(configs[name])], env)
    tiles_dir = _Tiles()
    walls: dict[str, dict[int, list[float]]] = {name: {jobs: [] for jobs in args.jobs} for name in versions}
    # Interleaved (this, baseline, this, baseline, ...) so a busy spell of the machine hits both alike.
    for r in range(args.repeats):
        for jobs in args.jobs:
            for name, exe in versions.items():
                out = work / f"out-{name}-j{jobs}-{r}"
                shutil.rmtree(out, ignore_errors=True)
                walls[name][jobs].append(run_cli(exe, ["extract", str(configs[name]), "--out", str(out), "--workers", str(jobs)], env))
    for name in versions:
        result["cli"][name] = {f"j{jobs}_wall_s": round(min(w), 3) for jobs, w in walls[name].items()}
        result["cli"][name]["all_runs"] = {f"j{jobs}": [round(v, 3) for v in w] for jobs, w in walls[name].items()}
    import pyarrow.parquet as pq

    out1 = work / f"out-this-j{args.jobs[0]}-0"
    n_frames = sum(pq.ParquetFile(p).metadata.num_rows for p in out1.glob("*.parquet"))
    result["frames"] = n_frames
    fixed = fixed_costs(ours, configs["this"])
    extractor = fixed.pop("_extractor")
    result["fixed_s"] = {k: round(v, 3) for k, v in fixed.items()}
    this = result["cli"]["this"]
    if "j1_wall_s" in this:
        steady = n_frames / max(1e-9, this["j1_wall_s"] - fixed["total_s"])
        result["steady_frames_per_s_per_core"] = round(steady, 1)
        result["whole_run_frames_per_s_j1"] = round(n_frames / this["j1_wall_s"], 1)
        if "j2_wall_s" in this:
            result["speedup_j2_over_j1"] = round(this["j1_wall_s"] / this["j2_wall_s"], 2)
    if "baseline" in result["cli"]:
        base = result["cli"]["baseline"]
        result["speedup_over_baseline"] = {k: round(base[k] / this[k], 2) for k in this if k in base and k.endswith("_s")}
    stage_dir = work / "stages"
    stage_dir.mkdir(exist_ok=True)
    result["stages_us_per_frame"] = stage_costs(extractor, stage_dir)
    if args.naive_frames > 0:
        from priorkit.sources.tiles import decode_tile

        cache = work / "cache-this" / "tiles"
        for f in cache.rglob("*.png"):
            z, x = int(f.parent.parent.name), int(f.parent.name)
            y = int(f.name.split("@")[0].split(".")[0])
            tiles_dir[(z, x, y)] = decode_tile(f.read_bytes(), 512, str(f))
        rate = naive_rate(extractor, args.naive_frames, tiles_dir)
        result["naive"] = {"name": "naive per-frame: shapely per frame for SD/HD/GT, PIL draw, PIL rotate of a 3x3 mosaic",
                           "frames": args.naive_frames, "frames_per_s": round(rate, 1)}
        if "steady_frames_per_s_per_core" in result:
            result["naive"]["steady_over_naive"] = round(result["steady_frames_per_s_per_core"] / rate, 1)
    print(json.dumps(result, indent=2))
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
