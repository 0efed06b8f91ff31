"""Synthetic long drives along real roads: poses on the Pittsburgh OSM network, as a GPS log.

The positions are real road centrelines (a random walk over connected ways); the headings follow the
road. Used by the interruption test and by ``benchmarks/bench_sd.py``.

    python tests/data/drive.py OUT.parquet --frames 5000
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from priorkit.geometry.polylines import resample_pieces
from priorkit.geometry.projection import LogCRS
from priorkit.sources.osm import RoadNetwork


def drive_poses(network: RoadNetwork, n_frames: int, spacing_m: float = 1.0, seed: int = 0) -> np.ndarray:
    """A random walk along connected ways, sampled every ``spacing_m``; returns [n, 3] (x, y, yaw)."""
    rng = np.random.default_rng(seed)
    offsets = network.offsets
    key = lambda p: (round(float(p[0]), 2), round(float(p[1]), 2))  # noqa: E731
    ends: dict[tuple[float, float], list[tuple[int, bool]]] = {}
    for w in range(len(offsets) - 1):
        a, b = network.coords[offsets[w]], network.coords[offsets[w + 1] - 1]
        ends.setdefault(key(a), []).append((w, True))  # enter at start, walk forward
        ends.setdefault(key(b), []).append((w, False))  # enter at end, walk backward
    way = int(rng.integers(len(offsets) - 1))
    forward = True
    path = []
    length = 0.0
    while length < n_frames * spacing_m + 1.0:
        pts = network.coords[offsets[way] : offsets[way + 1]]
        if not forward:
            pts = pts[::-1]
        path.append(pts if not path else pts[1:])
        length += float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        options = [o for o in ends.get(key(pts[-1]), []) if o[0] != way] or [(way, not forward)]
        way, forward = options[int(rng.integers(len(options)))]
    coords = np.concatenate(path)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(coords, axis=0), axis=1) > 1e-6])
    coords = coords[keep]
    total = float(np.linalg.norm(np.diff(coords, axis=0), axis=1).sum())
    count = int(total / spacing_m)
    pts = resample_pieces(coords, np.array([0, len(coords)]), count + 1)[0][: n_frames + 1]
    d = np.diff(pts, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    return np.column_stack([pts[:-1], yaw])[:n_frames]


def write_gps_log(path: Path, crs: LogCRS, poses: np.ndarray, rate_hz: float = 10.0) -> Path:
    """Write poses (x, y, yaw in ``crs``) as a GPS log (timestamp_ns, lat, lon, heading_deg clockwise from north)."""
    lon, lat = crs.to_lonlat(poses[:, 0], poses[:, 1])
    gamma = crs.meridian_convergence_rad(lon, lat)
    heading = np.degrees(math.pi / 2 - poses[:, 2] + gamma - crs.rotation_rad) % 360.0
    t = (np.arange(len(poses)) * (1e9 / rate_hz)).astype(np.int64) + 1_600_000_000_000_000_000
    pq.write_table(pa.table({"timestamp_ns": t, "lat": lat, "lon": lon, "heading_deg": heading}), path)
    return path


def main() -> None:
    from priorkit.geometry.projection import av2_city_crs
    from priorkit.sources.osm import project_roads, read_osm_roads

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("out", type=Path)
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    root = Path(__file__).parents[2]
    crs = av2_city_crs("PIT")
    network = project_roads(read_osm_roads(root / "examples/pittsburgh/data/pittsburgh.osm.pbf"), crs)
    write_gps_log(args.out, crs, drive_poses(network, args.frames, seed=args.seed))


if __name__ == "__main__":
    main()
