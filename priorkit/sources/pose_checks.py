"""Checks on the poses a log holds, so that a wrong pose fails loudly instead of passing silently.

The frame sources (Argoverse 2, nuScenes, GPS logs) call these on every row they read, before frames are
picked:

- :func:`check_quaternion_norms`: a rotation is a unit quaternion; one whose norm is off by more than
  :data:`QUATERNION_NORM_TOLERANCE` (an all-zero quaternion included) is refused.
- :func:`check_time_unit`: the rows per second implied by a log's span must be a rate a vehicle log can
  have. Timestamps in milliseconds read as nanoseconds are 10^6 times too fast (a 16 s log spans
  16,000 "ns" and gives 1 frame instead of 160); the message names the likely unit.
- :func:`dedupe_timestamps`: one pose per timestamp. Rows repeated exactly are dropped (counted in a
  WARNING); one timestamp with two different poses is refused, naming the timestamp and rows.
- :func:`check_lat_lon` and :func:`check_heading` (GPS logs): (0, 0) fixes, latitudes/longitudes out of
  range or swapped, and headings that are not degrees clockwise from true north (radians, yaw
  counter-clockwise from east), found by comparing the heading with the direction of travel.

Every check is a pure function of arrays; each error is a :class:`~priorkit.errors.LogError` that names
the file, the row(s) or timestamp, and what to do.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence

import numpy as np

from priorkit.errors import LogError

__all__ = [
    "QUATERNION_NORM_TOLERANCE",
    "MAX_POSE_RATE_HZ",
    "TIME_UNITS_NS",
    "HEADING_CHORD_M",
    "MIN_HEADING_CHORDS",
    "MAX_HEADING_DISAGREEMENT_DEG",
    "SPARSE_FIX_SPACING_S",
    "check_quaternion_norms",
    "rows_per_second",
    "likely_time_unit",
    "check_time_unit",
    "dedupe_timestamps",
    "warn_if_sparse",
    "check_lat_lon",
    "track_bearings_deg",
    "check_heading",
]

log = logging.getLogger(__name__)

RowLabel = Callable[[int], str]

#: Largest accepted | ||q|| - 1 | of a rotation quaternion (dimensionless). Real poses are unit to rounding:
#: the demo Argoverse 2 log is off by 1.1e-16, a float32 column by ~1e-7, a quaternion printed with 4
#: decimals by at most ~2e-4. A quaternion off by more than 1e-3 is not a rotation that was stored
#: carelessly but a value that is not one (all zero: a pose the recorder did not have; a column that holds
#: something else).
QUATERNION_NORM_TOLERANCE = 1e-3

#: Most rows per second a vehicle pose log can have, Hz. An INS writes a few hundred poses per second at
#: most (the demo Argoverse 2 log: 165 per second; nuScenes LIDAR_TOP: 20). Times in microseconds,
#: milliseconds or seconds read as nanoseconds are 10^3, 10^6 or 10^9 times faster than the truth.
MAX_POSE_RATE_HZ = 10_000.0

#: Nanoseconds per unit, from the finest.
TIME_UNITS_NS: dict[str, float] = {"nanoseconds": 1.0, "microseconds": 1e3, "milliseconds": 1e6, "seconds": 1e9}

#: Straight-line length of the stretches of track whose bearing a GPS heading is compared with, metres:
#: long enough that a few metres of GPS noise move the bearing by little, short enough for a curve.
HEADING_CHORD_M = 10.0

#: Fewest such stretches for the comparison to decide anything (below: the log barely moves).
MIN_HEADING_CHORDS = 10

#: Median disagreement between heading and direction of travel above which a GPS log is refused, degrees.
#: A correct heading agrees within a few degrees on straights (magnetic declination, at most ~20 degrees,
#: included); radians, swapped coordinates or a yaw counter-clockwise from east disagree by far more.
MAX_HEADING_DISAGREEMENT_DEG = 45.0

#: Mean spacing of GPS fixes above which the reader warns that a seconds column may hold milliseconds, s.
SPARSE_FIX_SPACING_S = 60.0

#: Largest time in seconds that int64 nanoseconds can hold (about the year 2262).
_MAX_SECONDS_AS_NS = (2**63 - 1) / 1e9


def _plain_label(row: int) -> str:
    return f"row {row}"


def _join(labels: Sequence[str], limit: int = 5) -> str:
    shown = list(labels[:limit])
    more = f" and {len(labels) - limit} more" if len(labels) > limit else ""
    if len(shown) == 2 and not more:
        return f"{shown[0]} and {shown[1]}"
    return ", ".join(shown) + more


# --------------------------------------------------------------------------------------------- rotations


def check_quaternion_norms(
    q_wxyz: np.ndarray,
    where: str,
    label: RowLabel = _plain_label,
    timestamps: np.ndarray | None = None,
    tolerance: float = QUATERNION_NORM_TOLERANCE,
) -> None:
    """Refuse quaternions whose norm is off 1 by more than ``tolerance`` (an all-zero one included).

    Args:
        q_wxyz: [N, 4] scalar-first quaternions (qw, qx, qy, qz), finite.
        where: the file (and record) they came from, for the message.
        label: row position → how the user finds it ("row 17", "ego_pose tok-1").
        timestamps: [N] the rows' timestamps, named in the message where given.

    Raises:
        LogError: naming the first bad row, its quaternion and norm, and how many rows are bad.
    """
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > tolerance)
    if bad.size == 0:
        return
    r = int(bad[0])
    when = f" (timestamp {int(timestamps[r])})" if timestamps is not None else ""
    what = "all zero, which usually marks a pose the recorder did not have" if norm[r] == 0 else f"norm {norm[r]:.6g}"
    raise LogError(
        f"{where}: {label(r)}{when} has the quaternion (qw, qx, qy, qz) = "
        f"({', '.join(f'{v:.6g}' for v in q[r])}), {what}; {bad.size} of {q.shape[0]} row(s) are off unit norm "
        f"by more than {tolerance:g}. A rotation is a unit quaternion: drop or repair those rows and rerun"
    )


# ------------------------------------------------------------------------------------------------ time


def rows_per_second(t_sorted: np.ndarray, ns_per_unit: float) -> float | None:
    """Rows per second of a sorted time column read in its declared unit, from its span and row count.

    Args:
        t_sorted: [T] times in the declared unit, ascending.
        ns_per_unit: nanoseconds per unit of the column as declared (1 for ``timestamp_ns``).

    Returns:
        (T - 1) / span in seconds, or None when there are under two rows or they span no time.
    """
    t = np.asarray(t_sorted, dtype=np.float64)
    if t.size < 2:
        return None
    span_s = (float(t[-1]) - float(t[0])) * ns_per_unit / 1e9
    return (t.size - 1) / span_s if span_s > 0 else None


def likely_time_unit(rate_hz: float, declared: str, nominal_rate_hz: float) -> str:
    """The unit (a key of :data:`TIME_UNITS_NS`, other than ``declared``) that brings a log's rate nearest
    the source's nominal rate (on a log scale).

    Args:
        rate_hz: rows per second with the times read as ``declared``.
        declared: the unit the column claims.
        nominal_rate_hz: the rows per second this source usually has.
    """
    declared_ns = TIME_UNITS_NS[declared]

    def distance(unit: str) -> float:
        true_rate = rate_hz * declared_ns / TIME_UNITS_NS[unit]
        return abs(math.log10(true_rate / nominal_rate_hz))

    return min((u for u in TIME_UNITS_NS if u != declared), key=distance)


def _conversion(unit: str, declared: str) -> str:
    factor = TIME_UNITS_NS[unit] / TIME_UNITS_NS[declared]
    return f"multiply by {factor:,.0f}" if factor > 1 else f"divide by {1 / factor:,.0f}"


def check_time_unit(
    t_sorted: np.ndarray,
    where: str,
    *,
    declared: str,
    nominal_rate_hz: float,
    max_rate_hz: float = MAX_POSE_RATE_HZ,
    min_rate_hz: float | None = None,
    frame_rate_hz: float | None = None,
) -> None:
    """Refuse a time column whose rows per second say it is not in the unit it claims.

    The rate is (rows - 1) / span: a log in milliseconds read as nanoseconds is 10^6 times faster than any
    vehicle log. A column in ``seconds`` must also fit int64 nanoseconds.

    Args:
        t_sorted: [T] the column's times, ascending, in its declared unit (float or int).
        where: the file (or scene) for the message.
        declared: the unit the column claims (a key of :data:`TIME_UNITS_NS`).
        nominal_rate_hz: rows per second this source usually has (to name the likely unit).
        max_rate_hz / min_rate_hz: the plausible range of rows per second (None: no lower bound).
        frame_rate_hz: the configured frame rate, to say how many frames the wrong unit gives.

    Raises:
        LogError: "... look like milliseconds; convert them to nanoseconds (multiply by 1,000,000)".
    """
    t = np.asarray(t_sorted, dtype=np.float64)
    if t.size == 0:
        return
    declared_ns = TIME_UNITS_NS[declared]
    rate = rows_per_second(t, declared_ns)
    if declared_ns > 1 and float(np.max(np.abs(t))) * declared_ns / 1e9 > _MAX_SECONDS_AS_NS:
        unit = likely_time_unit(rate, declared, nominal_rate_hz) if rate else "milliseconds or finer"
        raise LogError(
            f"{where}: times up to {float(np.max(np.abs(t))):.6g} {declared} do not fit in nanoseconds (past "
            f"the year 2262): they look like {unit}; convert them to {declared}"
            + (f" ({_conversion(unit, declared)})" if rate else "")
            + " and rerun"
        )
    if rate is None:
        return
    too_fast = rate > max_rate_hz
    too_slow = min_rate_hz is not None and rate < min_rate_hz
    if not (too_fast or too_slow):
        return
    unit = likely_time_unit(rate, declared, nominal_rate_hz)
    span = float(t[-1] - t[0])
    bound = f"at most {max_rate_hz:,.0f}" if too_fast else f"at least {min_rate_hz:g}"
    frames = ""
    if frame_rate_hz is not None:
        n_frames = int(math.floor(span * declared_ns / 1e9 * frame_rate_hz + 0.5)) + 1
        frames = f"; read as {declared} they give {n_frames} frame(s) at {frame_rate_hz:g} Hz"
    raise LogError(
        f"{where}: {t.size} poses span {span:,.6g} {declared}, {rate:.3g} poses per second ({bound} expected, "
        f"about {nominal_rate_hz:g} for this source): looks like {unit}; convert to {declared} "
        f"({_conversion(unit, declared)}) and rerun{frames}"
    )


def warn_if_sparse(t_sorted_s: np.ndarray, where: str, spacing_s: float = SPARSE_FIX_SPACING_S) -> None:
    """WARN when a seconds column has one row per more than ``spacing_s`` seconds on average.

    Times in milliseconds labelled seconds are 1,000 times too sparse, but so sparse a log can be real (a
    fleet tracker), so this warns rather than refuses.

    Args:
        t_sorted_s: [T] times in seconds, ascending.
    """
    rate = rows_per_second(t_sorted_s, 1e9)
    if rate is not None and 1.0 / rate > spacing_s:
        log.warning(
            "%s: one fix every %.3g s on average; if the times are milliseconds (or finer), not seconds, "
            "convert them to seconds (divide by 1,000) or write them as timestamp_ns", where, 1.0 / rate,
        )


# ------------------------------------------------------------------------------------------ duplicates


def _differs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Element-wise a != b with NaN equal to NaN."""
    return ~((a == b) | (np.isnan(a) & np.isnan(b)))


def dedupe_timestamps(
    ts_sorted: np.ndarray,
    values: np.ndarray,
    names: Sequence[str],
    where: str,
    label: RowLabel = _plain_label,
) -> np.ndarray:
    """One pose per timestamp: drop rows that repeat another exactly, refuse a timestamp with two poses.

    Args:
        ts_sorted: [T] int64 timestamps, ascending (a stable sort of the file's rows).
        values: [T, K] float64 pose values of those rows (columns ``names``), same order.
        where: the file for the message; ``label`` maps a position in these arrays to how the user finds
            the row (its row number in the file).

    Returns:
        [T'] int64 positions to keep (the first row of each timestamp), ascending. Dropped exact
        duplicates are counted in one WARNING.

    Raises:
        LogError: a timestamp with different poses, naming it, its rows and the values that differ.
    """
    ts = np.asarray(ts_sorted, dtype=np.int64)
    if ts.size < 2:
        return np.arange(ts.size, dtype=np.int64)
    first = np.concatenate([[True], np.diff(ts) != 0])
    if first.all():
        return np.arange(ts.size, dtype=np.int64)
    vals = np.asarray(values, dtype=np.float64).reshape(ts.size, -1)
    group = np.cumsum(first) - 1
    head = np.flatnonzero(first)
    conflict = _differs(vals, vals[head[group]]).any(axis=1)
    if conflict.any():
        bad_groups = np.unique(group[conflict])
        g = int(bad_groups[0])
        members = np.flatnonzero(group == g)
        other = int(members[np.flatnonzero(conflict[members])[0]])
        cols = np.flatnonzero(_differs(vals[head[g]], vals[other]))
        diffs = ", ".join(f"{names[c]} {vals[head[g], c]:.6g} vs {vals[other, c]:.6g}" for c in cols[:3])
        raise LogError(
            f"{where}: timestamp {int(ts[head[g]])} appears in {_join([label(int(m)) for m in members])} with "
            f"different poses ({diffs}); {bad_groups.size} timestamp(s) in all have conflicting poses. A "
            "timestamp must have one pose: remove the wrong rows (or re-export the log) and rerun"
        )
    dropped = int(ts.size - head.size)
    log.warning(
        "%s: dropped %d exact duplicate row(s) (same timestamp and pose as another row); %d pose(s) kept",
        where, dropped, head.size,
    )
    return head.astype(np.int64)


# --------------------------------------------------------------------------------------------- GPS fixes


def check_lat_lon(lat: np.ndarray, lon: np.ndarray, where: str, label: RowLabel = _plain_label) -> None:
    """Refuse fixes at (0, 0) and latitudes/longitudes out of range, saying when they look swapped.

    Args:
        lat, lon: [T] WGS84 degrees, finite, in file order.

    Raises:
        LogError: naming the first bad row, its values and how many rows are bad.
    """
    lat = np.asarray(lat, dtype=np.float64)
    lon = np.asarray(lon, dtype=np.float64)
    null = np.flatnonzero((lat == 0) & (lon == 0))
    if null.size:
        raise LogError(
            f"{where}: {label(int(null[0]))} is at lat = lon = 0, the usual marker of a fix the receiver did "
            f"not have; {null.size} row(s) in all. Drop those rows and rerun"
        )
    bad = np.flatnonzero((np.abs(lat) > 90) | (np.abs(lon) > 180))
    if bad.size == 0:
        return
    r = int(bad[0])
    swapped = bool(np.all(np.abs(lon[bad]) <= 90) and np.all(np.abs(lat[bad]) <= 180))
    hint = (
        "latitude and longitude look swapped: swap the lat and lon columns"
        if swapped
        else "latitude must be within [-90, 90] and longitude within [-180, 180] degrees (WGS84)"
    )
    raise LogError(
        f"{where}: {label(r)} has lat/lon out of range ({lat[r]}, {lon[r]}); {bad.size} row(s) in all: {hint}"
    )


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-180, 180) degrees."""
    return (np.asarray(a, dtype=np.float64) + 180.0) % 360.0 - 180.0


def track_bearings_deg(lat: np.ndarray, lon: np.ndarray, chord_m: float = HEADING_CHORD_M) -> tuple[np.ndarray, np.ndarray]:
    """Direction of travel along a track: the compass bearing of each stretch of about ``chord_m`` metres.

    From each fix i, the stretch ends at the first fix j whose distance along the track reaches
    ``chord_m``; stretches shorter than ``chord_m / 2`` in a straight line (jitter while standing) are
    left out. Positions use a local equirectangular approximation (exact enough over metres).

    Args:
        lat, lon: [T] WGS84 degrees, in time order.

    Returns:
        ``mid`` [C] int64 the fix at the middle of each stretch, ``bearing`` [C] degrees clockwise from
        true north.
    """
    lat = np.asarray(lat, dtype=np.float64)
    lon = np.asarray(lon, dtype=np.float64)
    if lat.size < 2:
        return np.zeros(0, np.int64), np.zeros(0)
    radius_m = 6_371_008.8
    x = radius_m * np.radians(_wrap_deg(lon - lon[0])) * math.cos(math.radians(float(np.median(lat))))
    y = radius_m * np.radians(lat - lat[0])
    along = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    i = np.arange(lat.size)
    j = np.searchsorted(along, along + chord_m, side="left")
    ok = j < lat.size
    i, j = i[ok], j[ok]
    dx, dy = x[j] - x[i], y[j] - y[i]
    straight = np.hypot(dx, dy) >= chord_m / 2.0
    i, j, dx, dy = i[straight], j[straight], dx[straight], dy[straight]
    return ((i + j) // 2).astype(np.int64), np.degrees(np.arctan2(dx, dy))


def _disagreement_deg(bearing: np.ndarray, heading_deg: np.ndarray) -> float:
    return float(np.median(np.abs(_wrap_deg(bearing - heading_deg))))


def check_heading(heading_deg: np.ndarray, lat: np.ndarray, lon: np.ndarray, where: str) -> None:
    """Check that a GPS log's heading is degrees clockwise from true north, against its direction of travel.

    The rule: over every stretch of :data:`HEADING_CHORD_M` metres of track (at least
    :data:`MIN_HEADING_CHORDS` of them), the median angle between the heading and the stretch's bearing
    must be at most :data:`MAX_HEADING_DISAGREEMENT_DEG`. Where it is not, the message says which reading
    agrees: radians (only when every |heading| <= 2π), swapped lat/lon, or a yaw counter-clockwise from
    east. A log that barely moves cannot be checked; if then every |heading| <= 2π (which in degrees is a
    heading within 6° of north throughout) a WARNING says it may be radians.

    Args:
        heading_deg, lat, lon: [T] finite, in time order, one row per timestamp.

    Raises:
        LogError: the heading disagrees with the direction of travel.
    """
    h = np.asarray(heading_deg, dtype=np.float64)
    within_2pi = bool(h.size) and bool(np.all(np.abs(h) <= 2.0 * math.pi + 1e-9))
    mid, bearing = track_bearings_deg(lat, lon)
    if mid.size < MIN_HEADING_CHORDS:
        if within_2pi and np.ptp(h) > 0:
            log.warning(
                "%s: every heading is within ±2π and the log moves too little to check them against its "
                "track; heading_deg must be degrees clockwise from true north: if these are radians, "
                "convert them (multiply by 180/π)", where,
            )
        return
    error = _disagreement_deg(bearing, h[mid])
    if error <= MAX_HEADING_DISAGREEMENT_DEG:
        return
    readings: list[tuple[float, str]] = []
    if within_2pi:
        readings.append((
            _disagreement_deg(bearing, np.degrees(h[mid])),
            "it looks like radians: write heading_deg in degrees (multiply by 180/π)",
        ))
    if np.all(np.abs(np.asarray(lon)) <= 90):
        mid_s, bearing_s = track_bearings_deg(lon, lat)
        if mid_s.size >= MIN_HEADING_CHORDS:
            readings.append((
                _disagreement_deg(bearing_s, h[mid_s]),
                "latitude and longitude look swapped: swap the lat and lon columns",
            ))
    readings.append((
        _disagreement_deg(bearing, 90.0 - h[mid]),
        "it looks like a yaw counter-clockwise from east: write the compass heading (90° minus that, in degrees)",
    ))
    best_error, best = min(readings)
    if best_error <= MAX_HEADING_DISAGREEMENT_DEG:
        hint = f"{best} (read so, it agrees within a median {best_error:.0f}°)"
    else:
        hint = (
            "heading_deg must be the compass heading, degrees clockwise from true north; check the column "
            "(a constant heading usually means the receiver gave none)"
        )
    raise LogError(
        f"{where}: the heading disagrees with the direction of travel by a median {error:.0f}° over "
        f"{mid.size} stretches of {HEADING_CHORD_M:g} m of track; {hint}"
    )
