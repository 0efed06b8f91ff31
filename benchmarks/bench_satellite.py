"""Warm-cache satellite extraction speed (200 x 100 canvas), against a naive baseline in the same run.

    .venv/bin/python benchmarks/bench_satellite.py [--frames 3000] [--tile 512] [--encoding jpeg]

Both paths run in one process on one core (OpenCV limited to one thread), from decoded tiles already in
memory (the LRU is warmed by a first pass), and both encode the canvas the same way. Each is timed over
``--repeats`` passes; the best pass is the headline figure (the median is printed beside it):

- priorkit: ``SatelliteRenderer.extract`` (corner range + margin, one ``cv2.warpAffine``).
- baseline "naive-pil-rotate": stitch the 3 x 3 block of tiles around the ego's tile, rotate the whole
  mosaic with PIL about the ego, crop the window's box, resize to the canvas, encode.

Targets: >= 4,000 frames/s per core and >= 50x the baseline. Not a timed test: prints figures only.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from priorkit.config import EgoWindow, SatelliteConfig  # noqa: E402
from priorkit.fetch import plan_tiles  # noqa: E402
from priorkit.geometry.projection import av2_city_crs  # noqa: E402
from priorkit.geometry.tiles import choose_zoom, lonlat_to_global_px  # noqa: E402
from priorkit.priors.base import Pose  # noqa: E402
from priorkit.priors.satellite import SatelliteRenderer  # noqa: E402
from priorkit.sources.tiles import TileCache, decode_tile, parse_tile_source  # noqa: E402


def _texture(seed: int, size: int) -> bytes:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, size=(size // 8, size // 8, 3), dtype=np.uint8)
    img = cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def _drive(n: int, crs) -> list[Pose]:
    """A 10 Hz drive at ~10 m/s along a winding road near the Pittsburgh city origin."""
    t = np.arange(n) / 10.0
    yaw = 0.6 * np.sin(t / 7.0) + t * 0.05
    x = np.cumsum(np.cos(yaw)) * 1.0
    y = np.cumsum(np.sin(yaw)) * 1.0
    lon, lat = crs.to_lonlat(x, y)
    return [Pose(i, int(t[i] * 1e9), float(x[i]), float(y[i]), float(yaw[i]), float(lon[i]), float(lat[i]))
            for i in range(n)]


def baseline_extract(tiles: dict, pose: Pose, window: EgoWindow, crs, ts: int, quality: int) -> bytes:
    """Naive: 3 x 3 stitch, PIL rotate of the whole mosaic, crop, resize, encode."""
    z = choose_zoom(pose.lat_deg, window.resolution_m, ts)
    gx, gy = lonlat_to_global_px(pose.lon_deg, pose.lat_deg, z, ts)
    gx, gy = float(gx), float(gy)
    tx, ty = int(gx // ts), int(gy // ts)
    mosaic = np.empty((3 * ts, 3 * ts, 3), dtype=np.uint8)
    for j in range(3):
        for i in range(3):
            mosaic[j * ts:(j + 1) * ts, i * ts:(i + 1) * ts] = tiles[(z, tx - 1 + i, ty - 1 + j)]
    cx, cy = gx - (tx - 1) * ts, gy - (ty - 1) * ts
    # yaw is CCW from east; rotating the image by (90° - yaw) CCW puts the heading up
    rotated = Image.fromarray(mosaic).rotate(math.degrees(math.pi / 2 - pose.yaw_rad), resample=Image.BILINEAR,
                                             center=(cx, cy))
    res = float(ts) and 156543.03392804097 * math.cos(math.radians(pose.lat_deg)) / 2**z * 256 / ts
    half_w, half_h = window.half_width_m / res, window.half_length_m / res
    crop = rotated.crop((round(cx - half_w), round(cy - half_h), round(cx + half_w), round(cy + half_h)))
    canvas = np.asarray(crop.resize((window.width_px, window.height_px), Image.BILINEAR))
    ok, buf = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return buf.tobytes()


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--baseline-frames", type=int, default=150)
    ap.add_argument("--tile", type=int, default=512, choices=(256, 512))
    ap.add_argument("--encoding", default="jpeg", choices=("jpeg", "png"))
    ap.add_argument("--repeats", type=int, default=3, help="timed passes; the best is reported")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    window = EgoWindow()
    crs = av2_city_crs("PIT")
    cfg = SatelliteConfig(tiles="mapbox-satellite", encoding=args.encoding, tile_size_px=args.tile)
    poses = _drive(args.frames, crs)
    with tempfile.TemporaryDirectory() as tmp:
        cache_dir = Path(tmp)
        spec = parse_tile_source(cfg.tiles, cfg.tile_size_px)
        cache = TileCache(cache_dir, spec)
        x = np.array([p.x_m for p in poses])
        y = np.array([p.y_m for p in poses])
        yaw = np.array([p.yaw_rad for p in poses])
        plan = plan_tiles(cfg, window, crs, x, y, yaw, cache_dir)
        # the baseline's 3 x 3 blocks too
        needed = set(plan.tiles)
        for p in poses:
            z = choose_zoom(p.lat_deg, window.resolution_m, args.tile)
            gx, gy = lonlat_to_global_px(p.lon_deg, p.lat_deg, z, args.tile)
            tx, ty = int(gx // args.tile), int(gy // args.tile)
            needed.update((z, tx + i, ty + j) for i in (-1, 0, 1) for j in (-1, 0, 1))
        for k, t in enumerate(sorted(needed)):
            cache.put(*t, _texture(k, args.tile))
        prior = SatelliteRenderer(cfg, window, crs, cache_dir, lru_tiles=max(64, len(needed) + 8))
        for p in poses:  # warm the decoded-tile LRU
            prior.extract(p)
        fast_runs = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            for p in poses:
                prior.extract(p)
            fast_runs.append(time.perf_counter() - t0)
        fast_s = min(fast_runs)
        decoded = {t: decode_tile(cache.lookup(*t), args.tile) for t in needed}
        base_poses = poses[:: max(1, len(poses) // args.baseline_frames)][: args.baseline_frames]
        q = cfg.jpeg_quality
        for p in base_poses[:5]:
            baseline_extract(decoded, p, window, crs, args.tile, q)
        base_runs = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            for p in base_poses:
                baseline_extract(decoded, p, window, crs, args.tile, q)
            base_runs.append(time.perf_counter() - t0)
        base_s = min(base_runs)
    fast_fps = len(poses) / fast_s
    base_fps = len(base_poses) / base_s
    result = {
        "benchmark": "satellite warm-cache extraction, 200x100 canvas, 1 core",
        "tile_size_px": args.tile,
        "encoding": args.encoding,
        "tiles_in_plan": len(plan.tiles),
        "priorkit_frames": len(poses),
        "priorkit_frames_per_s": round(fast_fps, 1),
        "priorkit_us_per_frame": round(1e6 / fast_fps, 1),
        "priorkit_frames_per_s_median": round(len(poses) / sorted(fast_runs)[len(fast_runs) // 2], 1),
        "baseline": "naive-pil-rotate (3x3 stitch, PIL rotate whole mosaic, crop, resize, encode)",
        "baseline_frames": len(base_poses),
        "baseline_frames_per_s": round(base_fps, 1),
        "baseline_frames_per_s_median": round(len(base_poses) / sorted(base_runs)[len(base_runs) // 2], 1),
        "speedup": round(fast_fps / base_fps, 1),
        "targets": {"frames_per_s": 4000, "speedup": 50},
    }
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
