"""SD stage speed: priorkit against a naive baseline written the way research code does it, same run.

    python benchmarks/bench_sd.py [--frames 20000] [--naive-frames 40]

priorkit: the real Pittsburgh extract, loaded, projected and indexed once; per frame an index lookup,
a vectorised clip + resample, an OpenCV draw and a PNG encode; Parquet shards written. Baseline
("naive"): per frame, a Python loop over every way of the extract with a shapely intersection against the
rotated window, shapely affinity into the ego frame, shapely interpolation for the resampling, PIL
drawing, the same Parquet writer. Both run on one core over the same long drive along real roads.
Prints absolute figures and the ratio.
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import shapely
import shapely.affinity
from PIL import Image, ImageDraw

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(ROOT / "tests" / "data"))

from drive import drive_poses  # noqa: E402

from priorkit.config import EgoWindow, RunConfig, FramesConfig, SdConfig  # noqa: E402
from priorkit.geometry.projection import av2_city_crs  # noqa: E402
from priorkit.pipeline import LogExtractor, shard_tasks  # noqa: E402
from priorkit.pipeline.writer import write_shard  # noqa: E402
from priorkit.priors.base import Absent, EncodedImage, VectorPrior  # noqa: E402
from priorkit.schemas import SD_DRAW_ORDER, SD_PALETTE_RGB  # noqa: E402
from priorkit.shards.parquet import write_parquet_shard  # noqa: E402
from priorkit.shards.schema import FrameRecord, arrow_schema, records_to_table  # noqa: E402
from priorkit.sources.logs import LogFrames  # noqa: E402
from priorkit.sources.osm import _read, project_roads, read_osm_roads  # noqa: E402

OSM = ROOT / "examples/pittsburgh/data/pittsburgh.osm.pbf"


def _frames(crs, poses: np.ndarray) -> LogFrames:
    n = len(poses)
    lon, lat = crs.to_lonlat(poses[:, 0], poses[:, 1])
    return LogFrames(
        log_id="drive", source_path=Path("drive"), crs=crs, frame_index=np.arange(n), timestamp_ns=np.arange(n) * 100_000_000,
        x_m=poses[:, 0], y_m=poses[:, 1], yaw_rad=poses[:, 2], lon_deg=lon, lat_deg=lat, split=np.array([None] * n, dtype=object),
    )


def run_priorkit(frames: LogFrames, out: Path, frames_per_shard: int = 1000) -> float:
    config = RunConfig(frames=FramesConfig(source="gps"), sd=SdConfig(osm=OSM))
    config = config.replace(output=__import__("dataclasses").replace(config.output, frames_per_shard=frames_per_shard))
    read_osm_roads(OSM)  # parsed once per process (cached): a warm run, as the issue asks
    t0 = time.perf_counter()
    extractor = LogExtractor.for_log(config, frames)
    for shard_index, positions in shard_tasks(frames, config.output.frames_per_shard):
        result = write_shard(extractor, out, shard_index, positions)
        assert result.error is None, result.error
    return time.perf_counter() - t0


def run_naive(frames: LogFrames, roads, crs, window: EgoWindow, out: Path) -> float:
    """The research-code way: every way, every frame, shapely objects, PIL."""
    x, y = crs.to_metric(roads.lonlat[:, 0], roads.lonlat[:, 1])
    ways = [shapely.LineString(np.column_stack([x[a:b], y[a:b]])) for a, b in zip(roads.offsets[:-1], roads.offsets[1:])]
    classes = roads.sd_class.tolist()
    p = window.points_per_polyline
    t0 = time.perf_counter()
    records = []
    for i in range(len(frames)):
        ex, ey, yaw = frames.x_m[i], frames.y_m[i], frames.yaw_rad[i]
        rect = shapely.affinity.rotate(
            shapely.box(ex - 30, ey - 15, ex + 30, ey + 15), yaw, origin=(ex, ey), use_radians=True
        )
        polylines, cls = [], []
        img = Image.new("RGB", (window.width_px, window.height_px))
        draw = ImageDraw.Draw(img)
        per_class: dict[int, list] = {}
        for way, c in zip(ways, classes):
            if not way.intersects(rect):
                continue
            inter = way.intersection(rect)
            ego = shapely.affinity.rotate(shapely.affinity.translate(inter, -ex, -ey), -yaw, origin=(0, 0), use_radians=True)
            for part in getattr(ego, "geoms", [ego]):
                if part.geom_type != "LineString" or part.length == 0:
                    continue
                pts = [part.interpolate(t, normalized=True) for t in np.linspace(0, 1, p)]
                polylines.append([(q.x, q.y) for q in pts])
                cls.append(c)
                per_class.setdefault(c, []).append(list(part.coords))
        for c in SD_DRAW_ORDER:
            for coords in per_class.get(c, []):
                px = [((15 - yy) / 0.3 - 0.5, (30 - xx) / 0.3 - 0.5) for xx, yy in coords]
                draw.line(px, fill=SD_PALETTE_RGB[c], width=5)
        buf = io.BytesIO()
        img.save(buf, format="PNG")
        vec = VectorPrior(np.asarray(polylines, np.float32).reshape(-1, p, 2), np.asarray(cls, np.int8))
        records.append(
            FrameRecord("drive", i, 0, "log", None, 0.0, 0.0, yaw, ex, ey, Absent("not configured"), vec,
                        Absent("not configured"), EncodedImage(buf.getvalue(), "png"), Absent("not configured"))
        )
    write_parquet_shard(records_to_table(records, arrow_schema(p, {})), out / "naive.parquet")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--naive-frames", type=int, default=40)
    args = ap.parse_args()
    crs = av2_city_crs("PIT")
    window = EgoWindow()

    loads = []
    for _ in range(3):
        t0 = time.perf_counter()
        roads = _read(OSM)
        t1 = time.perf_counter()
        network = project_roads(roads, crs)
        loads.append((t1 - t0, time.perf_counter() - t1))
    load_s, index_s = min(loads, key=sum)
    print(f"load {OSM.name}: {roads.count} ways, parse {load_s * 1e3:.0f} ms + project/index {index_s * 1e3:.0f} ms "
          f"= {(load_s + index_s):.2f} s (best of 3)")

    poses = drive_poses(network, args.frames, spacing_m=1.0, seed=11)
    frames = _frames(crs, poses)
    print(f"drive: {len(frames)} frames, {len(frames) - 1} m along real Pittsburgh roads")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        run_priorkit(frames.subset(np.arange(min(500, len(frames)))), out)  # warm-up (imports, caches)
        fast_s = run_priorkit(frames, out)
        naive_frames = frames.subset(np.arange(args.naive_frames))
        naive_s = run_naive(naive_frames, roads, crs, window, out)
    fast_fps = len(frames) / fast_s
    naive_fps = args.naive_frames / naive_s
    print(f"priorkit SD stage (vector + raster + Parquet), 1 core: {fast_fps:,.0f} frames/s ({fast_s:.2f} s for {len(frames)})")
    print(f"naive baseline (per-frame loop over every way, shapely, PIL), 1 core: {naive_fps:,.1f} frames/s "
          f"({naive_s:.2f} s for {args.naive_frames})")
    print(f"ratio: {fast_fps / naive_fps:,.0f}x the naive baseline")


if __name__ == "__main__":
    main()
