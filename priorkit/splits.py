"""Train / validation split by area: square map tiles, with a buffer between train and val areas.

The log CRS is cut into tiles of ``tile_m`` metres aligned on multiples of ``tile_m``. The tiles that
hold frames form the areas: the val area is one compact group of them, seeded at the tile with the
smallest hash of (seed, tile x, tile y) and grown by distance while that brings its share of the frames
closer to ``val_fraction`` (at least one tile); the rest are train. A compact val area keeps the buffer, and so the frames
it drops, small. The split is a pure function
of the frames' positions and the seed. A train frame is dropped (label None) when its ego lies closer than
``2 * buffer_m`` to a val ego: with ``buffer_m`` at least the window's half diagonal, the discs of radius
``buffer_m`` around the kept train egos (which hold their windows, whatever the yaw) and those around the
val egos are apart, so no val window overlaps a train window. Val frames are all kept.

Pure NumPy, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely

from priorkit.errors import ConfigError

__all__ = ["AreaSplit", "area_split", "split_report", "tile_hash"]

_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _mix(z: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on uint64 arrays."""
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def tile_hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """A uniform draw in [0, 1) per tile (integer indices): a pure function of (seed, ix, iy)."""
    ix = np.asarray(ix, dtype=np.int64).astype(np.uint64)
    iy = np.asarray(iy, dtype=np.int64).astype(np.uint64)
    with np.errstate(over="ignore"):
        h = _mix(np.uint64(seed & 0xFFFFFFFFFFFFFFFF) + np.uint64(0x9E3779B97F4A7C15))
        h = _mix(h ^ ix)
        h = _mix(h ^ (iy * np.uint64(0x9E3779B97F4A7C15)))
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


@dataclass(frozen=True)
class AreaSplit:
    """Labels of frames: ``labels`` [F] object ("train" / "val" / None = dropped in the buffer),
    ``keep`` [F] bool, and the parameters used."""

    labels: np.ndarray
    keep: np.ndarray
    tile_m: float
    val_fraction: float
    seed: int
    buffer_m: float

    def report(self) -> dict[str, Any]:
        """How many frames each split keeps, and how many the buffer drops (JSON-able)."""
        out = split_report(self.labels)
        out.update({"tile_m": self.tile_m, "val_fraction": self.val_fraction, "seed": self.seed, "buffer_m": self.buffer_m})
        return out


def _train_near_val(x: np.ndarray, y: np.ndarray, val: np.ndarray, train: np.ndarray, radius: float) -> np.ndarray:
    """[F] bool: train points closer than ``radius`` to a val point (one bulk nearest-neighbour query)."""
    out = np.zeros(x.shape[0], dtype=bool)
    if radius <= 0 or not val.any() or not train.any():
        return out
    val_idx, train_idx = np.flatnonzero(val), np.flatnonzero(train)
    tree = shapely.STRtree(shapely.points(x[val_idx], y[val_idx]))
    pairs = tree.query_nearest(shapely.points(x[train_idx], y[train_idx]), max_distance=radius, all_matches=False)
    if pairs.shape[1]:
        t, v = train_idx[pairs[0]], val_idx[pairs[1]]
        close = (x[t] - x[v]) ** 2 + (y[t] - y[v]) ** 2 < radius * radius  # strictly closer, as documented
        out[t[close]] = True
    return out


def split_report(labels: np.ndarray) -> dict[str, Any]:
    """Frames per split: {"train": n, "val": n, "test": n, "dropped": n (label None), "total": n}."""
    labels = np.asarray(labels, dtype=object)
    out: dict[str, Any] = {name: int(np.count_nonzero(labels == name)) for name in ("train", "val", "test")}
    out["dropped"] = int(sum(1 for v in labels if v is None))
    out["total"] = int(labels.shape[0])
    return out


def area_split(
    x_m: np.ndarray,
    y_m: np.ndarray,
    *,
    tile_m: float = 100.0,
    val_fraction: float = 0.2,
    seed: int = 0,
    buffer_m: float,
) -> AreaSplit:
    """Split ego positions (log-CRS metres) by area.

    Args:
        x_m, y_m: [F] ego positions.
        tile_m: tile side, metres (> 0).
        val_fraction: share of the frames whose tiles form the val area, in [0, 1].
        seed: the tiles' draw.
        buffer_m: minimum distance from a kept ego to the area of the other split (use at least
            ``EgoWindow.half_diagonal_m``).

    Raises:
        ConfigError: a parameter is out of range.
    """
    if not (tile_m > 0 and math.isfinite(tile_m)):
        raise ConfigError(f"[frames] split_tile_m must be a positive number of metres, got {tile_m!r}")
    if not 0.0 <= val_fraction <= 1.0:
        raise ConfigError(f"[frames] split_val_fraction must be within [0, 1], got {val_fraction!r}")
    if not buffer_m >= 0:
        raise ConfigError(f"split buffer must be >= 0 metres, got {buffer_m!r}")
    x = np.asarray(x_m, dtype=np.float64)
    y = np.asarray(y_m, dtype=np.float64)
    ix = np.floor(x / tile_m).astype(np.int64)
    iy = np.floor(y / tile_m).astype(np.int64)
    # Val tiles: one compact area. The occupied tile with the smallest draw seeds it; the other occupied
    # tiles join by distance from it (ties by draw) until the area holds val_fraction of the frames (at
    # least one tile when val_fraction > 0 and two tiles or more are occupied).
    tiles, tile_of = np.unique(np.column_stack([ix, iy]), axis=0, return_inverse=True) if x.size else (np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
    tile_of = np.asarray(tile_of).reshape(-1)
    n_tiles = tiles.shape[0]
    draw = tile_hash(tiles[:, 0], tiles[:, 1], seed)
    if n_tiles:
        first = int(np.argmin(draw))
        dist = np.hypot(*(tiles - tiles[first]).T.astype(np.float64))
        order = np.lexsort((draw, dist))
    else:
        order = np.zeros(0, dtype=np.int64)
    per_tile = np.bincount(tile_of, minlength=n_tiles)
    taken = np.cumsum(per_tile[order])
    target = val_fraction * x.shape[0]
    n_val = int(np.argmin(np.abs(taken - target))) + 1 if (val_fraction > 0 and n_tiles) else 0
    n_val = min(n_val, max(n_tiles - 1, 0)) if val_fraction < 1 else n_tiles
    tile_val = np.zeros(n_tiles, dtype=bool)
    tile_val[order[:n_val]] = True
    is_val = tile_val[tile_of] if x.size else np.zeros(0, dtype=bool)
    # The buffer: no kept train ego within 2 * buffer_m of a val ego, so the discs of radius buffer_m
    # around them (their windows, with buffer_m >= the half diagonal) never overlap. Val frames are kept.
    near_other = _train_near_val(x, y, is_val, ~is_val, 2.0 * buffer_m)
    keep = ~near_other
    labels = np.where(is_val, "val", "train").astype(object)
    labels[~keep] = None
    return AreaSplit(labels=labels, keep=keep, tile_m=float(tile_m), val_fraction=float(val_fraction), seed=int(seed), buffer_m=float(buffer_m))
