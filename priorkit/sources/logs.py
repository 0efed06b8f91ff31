"""Frames of a driving log, and the generic GPS log reader.

:class:`LogFrames` is what every frame source returns: one log's frames as arrays, in the log's metric
CRS. :func:`select_frames` is the design's rule: frame k has time t0 + k / rate_hz and takes the nearest
pose within half a period (none: no frame k).

GPS logs are CSV or Parquet files with one fix per row:

- a time column: ``timestamp_ns`` (integer nanoseconds) or ``timestamp_s`` / ``timestamp`` (seconds);
- ``lat`` / ``latitude`` and ``lon`` / ``longitude``: WGS84 degrees;
- ``heading_deg`` / ``heading``: compass heading, **degrees clockwise from true north** (0 = north,
  90 = east), as GNSS receivers report it.

The log's CRS is a transverse Mercator centred on its first fix; headings become grid yaw with the
meridian convergence (:meth:`priorkit.geometry.projection.LogCRS.heading_to_yaw`).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from priorkit.errors import LogError
from priorkit.geometry.ego_state import PoseTrack
from priorkit.geometry.projection import LogCRS, transverse_mercator_crs
from priorkit.geometry.pose import Pose
from priorkit.sources.pose_checks import (
    check_heading,
    check_lat_lon,
    check_time_unit,
    dedupe_timestamps,
    warn_if_sparse,
)

__all__ = ["LogFrames", "select_frames", "split_from_path", "read_gps_log", "check_finite"]

SPLIT_NAMES = ("train", "val", "test")


@dataclass(frozen=True)
class LogFrames:
    """One log's frames in its metric CRS.

    Arrays are [F]: ``frame_index`` int64, ``timestamp_ns`` int64 (frame time), ``x_m``, ``y_m`` (log CRS
    metres), ``yaw_rad`` (CCW from the CRS's +x), ``lon_deg``, ``lat_deg`` (WGS84). ``split``: [F] object
    array of "train" / "val" / "test" / None. ``frame_source``: "log" or "lanes". ``map_path``: the log's
    HD map file where the dataset has one. ``track``: the log's full-rate poses (every pose, not only the
    frames'), from which the ego state is computed; None where the frames are not a recorded drive
    (lanes). ``sample_token``: [F] object array of nuScenes key-frame sample tokens (None elsewhere).
    """

    log_id: str
    source_path: Path
    crs: LogCRS
    frame_index: np.ndarray
    timestamp_ns: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    lon_deg: np.ndarray
    lat_deg: np.ndarray
    split: np.ndarray
    frame_source: str = "log"
    map_path: Path | None = None
    track: PoseTrack | None = None
    sample_token: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.frame_index.shape[0])

    def pose(self, i: int) -> Pose:
        """The i-th frame's pose (i is a position in these arrays, not a frame_index)."""
        return Pose(
            frame_index=int(self.frame_index[i]),
            timestamp_ns=int(self.timestamp_ns[i]),
            x_m=float(self.x_m[i]),
            y_m=float(self.y_m[i]),
            yaw_rad=float(self.yaw_rad[i]),
            lon_deg=float(self.lon_deg[i]),
            lat_deg=float(self.lat_deg[i]),
        )

    def subset(self, positions: np.ndarray) -> "LogFrames":
        """The frames at the given positions (a new LogFrames)."""
        arrays = {
            name: getattr(self, name)[positions]
            for name in ("frame_index", "timestamp_ns", "x_m", "y_m", "yaw_rad", "lon_deg", "lat_deg", "split")
        }
        return LogFrames(
            log_id=self.log_id,
            source_path=self.source_path,
            crs=self.crs,
            frame_source=self.frame_source,
            map_path=self.map_path,
            track=self.track,
            sample_token=None if self.sample_token is None else self.sample_token[positions],
            **arrays,
        )


def select_frames(timestamps_ns: np.ndarray, rate_hz: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pick frames at a fixed rate from sorted pose timestamps.

    Frame k has time ``t0 + k / rate_hz`` (t0 the first pose's time) and takes the nearest pose within half
    a period; where none is that close there is no frame k. With ``rate_hz`` None every pose is a frame.

    Args:
        timestamps_ns: [T] int64, strictly increasing.
        rate_hz: frames per second, or None.

    Returns:
        ``frame_index`` [F] int64 (k), ``frame_time_ns`` [F] int64, ``pose_index`` [F] int64 into the input.
    """
    ts = np.asarray(timestamps_ns, dtype=np.int64)
    if ts.size == 0:
        return (np.zeros(0, np.int64),) * 3
    if rate_hz is None:
        idx = np.arange(ts.size, dtype=np.int64)
        return idx, ts.copy(), idx
    period_ns = 1e9 / rate_hz
    t0 = int(ts[0])
    k_max = int(math.floor((int(ts[-1]) - t0) / period_ns + 0.5))
    k = np.arange(k_max + 1, dtype=np.int64)
    frame_t = t0 + np.round(k * period_ns).astype(np.int64)
    right = np.clip(np.searchsorted(ts, frame_t), 1, ts.size - 1) if ts.size > 1 else np.zeros_like(k)
    left = np.maximum(right - 1, 0)
    pick = np.where(np.abs(ts[right] - frame_t) < np.abs(frame_t - ts[left]), right, left)
    ok = np.abs(ts[pick] - frame_t) < period_ns / 2.0
    return k[ok], frame_t[ok], pick[ok].astype(np.int64)


def split_from_path(path: Path) -> str | None:
    """The official split where the log's parent folder says it (``.../train/<log>``, ``val``, ``test``).

    Only the immediate parent counts: a ``test`` folder further up (``/data/test/runs/<log>``) says
    nothing about the log.
    """
    parent = path.resolve().parent.name.lower()
    return parent if parent in SPLIT_NAMES else None


def _row(path: Path, row: int) -> str:
    """How a user finds data row ``row`` (0-based): in a CSV also its line number (the header is line 1)."""
    return f"row {row} (line {row + 2})" if path.suffix.lower() == ".csv" else f"row {row}"


def check_finite(values: dict[str, np.ndarray], path: Path) -> None:
    """Raise a :class:`LogError` naming the file, column and row of the first non-finite value."""
    for name, arr in values.items():
        bad = ~np.isfinite(np.asarray(arr, dtype=np.float64))
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise LogError(
                f"{path}: {_row(path, row)} has a non-finite {name} ({arr[row]!r}); "
                f"{int(bad.sum())} row(s) in all. Remove or repair those rows and rerun"
            )


_TIME_COLUMNS = {"timestamp_ns": 1, "timestamp_s": 1_000_000_000, "timestamp": 1_000_000_000}

#: Fixes per second of a typical GNSS log (1 to 20 Hz receivers): names the likely unit of a wrong time column.
GPS_FIX_RATE_HZ = 10.0

_ALIASES = {"lat": ("lat", "latitude"), "lon": ("lon", "longitude", "lng"), "heading": ("heading_deg", "heading")}


def _read_table(path: Path) -> dict[str, np.ndarray]:
    if not path.exists():
        raise LogError(f"GPS log {path} does not exist; check [frames] logs in the config")
    suffix = path.suffix.lower()
    try:
        if suffix == ".parquet":
            table = pq.read_table(path)
            return {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
        if suffix == ".csv":
            with path.open(newline="", encoding="utf-8") as fh:
                reader = csv.DictReader(fh)
                rows = list(reader)
                names = reader.fieldnames or []
            return {n.strip(): np.array([r[n] for r in rows], dtype=object) for n in names}
    except (pa.ArrowInvalid, OSError, csv.Error, UnicodeDecodeError) as exc:
        raise LogError(f"GPS log {path} cannot be read ({exc}); is it a complete CSV / Parquet file?") from None
    raise LogError(f"GPS log {path} must be a .csv or .parquet file")


def _column(table: dict[str, np.ndarray], names: tuple[str, ...], path: Path, what: str) -> np.ndarray:
    for n in names:
        if n in table:
            return table[n]
    raise LogError(
        f"GPS log {path} has no {what} column (looked for {', '.join(names)}; found {', '.join(table) or 'none'})"
    )


def _as_float(values: np.ndarray, name: str, path: Path) -> np.ndarray:
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        for row, v in enumerate(values):
            try:
                float(v)
            except (TypeError, ValueError):
                raise LogError(f"{path}: {_row(path, row)} has a {name} that is not a number: {v!r}") from None
        raise


def _as_ns(values: np.ndarray, path: Path) -> np.ndarray:
    """Integer nanoseconds from a column of ints or numeric strings ("1700000000000000000", "1.7e18")."""
    arr = np.asarray(values)
    if arr.dtype.kind in "iu":
        return arr.astype(np.int64)
    out = np.empty(arr.shape[0], dtype=np.int64)
    for row, v in enumerate(arr.tolist()):
        try:
            out[row] = int(v)
        except (TypeError, ValueError):
            try:
                out[row] = int(round(float(v)))
            except (TypeError, ValueError, OverflowError):
                raise LogError(f"{path}: {_row(path, row)} has a timestamp_ns that is not a number: {v!r}") from None
    return out


def read_gps_log(path: str | Path, rate_hz: float | None = None) -> LogFrames:
    """Read a GPS log (CSV or Parquet; see the module docstring for its columns) into frames.

    The fixes are checked (:mod:`priorkit.sources.pose_checks`): no (0, 0) fix, latitude/longitude in
    range (saying when they look swapped), times whose rows per second fit the column's unit, one fix per
    timestamp (exact repeats are dropped with a WARNING), and a heading that agrees with the direction of
    travel (degrees clockwise from true north, not radians).

    Raises:
        LogError: missing file or column, an empty log, non-numeric or non-finite values (naming the
            row), latitudes/longitudes out of range or swapped, times in the wrong unit, one timestamp with
            different fixes, or a heading that disagrees with the track.
    """
    path = Path(path)
    table = _read_table(path)
    time_name = next((n for n in _TIME_COLUMNS if n in table), None)
    if time_name is None:
        raise LogError(
            f"GPS log {path} has no time column (timestamp_ns, timestamp_s or timestamp; found "
            f"{', '.join(repr(c) for c in table) or 'none'}); a CSV must be comma-separated with a header row"
        )
    lat = _as_float(_column(table, _ALIASES["lat"], path, "latitude"), "lat", path)
    lon = _as_float(_column(table, _ALIASES["lon"], path, "longitude"), "lon", path)
    heading = _as_float(_column(table, _ALIASES["heading"], path, "heading"), "heading", path)
    t_raw = _as_float(table[time_name], time_name, path)
    if lat.size == 0:
        raise LogError(f"GPS log {path} has no rows")
    check_finite({time_name: t_raw, "lat": lat, "lon": lon, "heading": heading}, path)
    check_lat_lon(lat, lon, str(path), lambda r: _row(path, r))
    declared = "nanoseconds" if time_name == "timestamp_ns" else "seconds"
    check_time_unit(np.sort(t_raw), str(path), declared=declared, nominal_rate_hz=GPS_FIX_RATE_HZ, frame_rate_hz=rate_hz)
    if declared == "seconds":
        warn_if_sparse(np.sort(t_raw), str(path))
    if time_name == "timestamp_ns":
        ts = _as_ns(table[time_name], path)
    else:
        ts = np.round(t_raw * _TIME_COLUMNS[time_name]).astype(np.int64)
    order = np.argsort(ts, kind="stable")
    ts, lat, lon, heading = ts[order], lat[order], lon[order], heading[order]
    keep = dedupe_timestamps(
        ts, np.column_stack([lat, lon, heading]), ("lat", "lon", "heading_deg"), str(path),
        lambda i: _row(path, int(order[i])),
    )
    ts, lat, lon, heading = ts[keep], lat[keep], lon[keep], heading[keep]
    check_heading(heading, lat, lon, str(path))
    crs = transverse_mercator_crs(float(lat[0]), float(lon[0]), name="tmerc@first-fix")
    frame_index, frame_t, pick = select_frames(ts, rate_hz)
    x_all, y_all = crs.to_metric(lon, lat)
    yaw_all = crs.heading_to_yaw(heading, lon, lat)
    x, y, yaw = np.asarray(x_all)[pick], np.asarray(y_all)[pick], np.asarray(yaw_all)[pick]
    split = split_from_path(path)
    return LogFrames(
        log_id=path.stem,
        source_path=path,
        crs=crs,
        frame_index=frame_index,
        timestamp_ns=frame_t,
        x_m=np.asarray(x, dtype=np.float64),
        y_m=np.asarray(y, dtype=np.float64),
        yaw_rad=np.asarray(yaw, dtype=np.float64),
        lon_deg=lon[pick],
        lat_deg=lat[pick],
        split=np.array([split] * frame_index.size, dtype=object),
        track=PoseTrack(ts, np.asarray(x_all, np.float64), np.asarray(y_all, np.float64), np.asarray(yaw_all, np.float64)),
    )
