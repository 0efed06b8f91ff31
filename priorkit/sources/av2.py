"""Argoverse 2 logs: ego poses from ``city_SE3_egovehicle.feather`` in the city's frame.

A log folder holds ``city_SE3_egovehicle.feather`` (columns timestamp_ns, qw, qx, qy, qz, tx_m, ty_m,
tz_m; quaternions scalar-first) and ``map/log_map_archive_<log>____<CITY>_city_<id>.json``, whose name
gives the city and so the CRS (the city's UTM zone minus the UTM of the city origin). The split is the
log's folder (``.../train/<log>``) where it says one.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc

from priorkit.errors import LogError
from priorkit.geometry.ego_state import PoseTrack
from priorkit.geometry.projection import AV2_CITY_ORIGINS, av2_city_crs
from priorkit.geometry.se2 import yaw_from_quaternion_wxyz
from priorkit.sources.logs import LogFrames, check_finite, select_frames, split_from_path
from priorkit.sources.pose_checks import check_quaternion_norms, check_time_unit, dedupe_timestamps

__all__ = ["read_av2_log", "av2_map_path", "av2_city_of", "AV2_ATTRIBUTION", "POSE_FILE"]

AV2_ATTRIBUTION = "Argoverse 2 data, CC BY-NC-SA 4.0"
POSE_FILE = "city_SE3_egovehicle.feather"


def _read_feather(path: Path) -> pa.Table:
    """A Feather v2 (Arrow IPC) file as a table; v1 files through ``pyarrow.feather``.

    ``pyarrow.feather`` imports pandas (0.2 s) on first use: Argoverse 2 writes Feather v2, which the
    IPC reader opens without it.
    """
    try:
        with pa.memory_map(str(path)) as source:
            return ipc.open_file(source).read_all()
    except pa.ArrowInvalid:
        import pyarrow.feather as feather

        return feather.read_table(path)
_POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m")
#: Poses per second of an Argoverse 2 sensor log (one per sensor timestamp; the demo log: 165): names the
#: likely unit of a wrong time column.
AV2_POSE_RATE_HZ = 150.0
_MAP_RE = re.compile(r"log_map_archive_.*____([A-Z]{3})_city_\d+\.json$")


def av2_map_path(log_dir: Path) -> Path | None:
    """The log's vector map archive (``map/log_map_archive_*.json``), or None."""
    map_dir = log_dir / "map"
    if not map_dir.is_dir():
        return None
    matches = sorted(map_dir.glob("log_map_archive_*.json"))
    return matches[0] if matches else None


def av2_city_of(log_dir: Path, city: str | None = None) -> str:
    """The log's city code (PIT, ATX, ...), from the map archive's file name unless given."""
    if city:
        return city.upper()
    map_path = av2_map_path(log_dir)
    if map_path is not None:
        m = _MAP_RE.search(map_path.name)
        if m and m.group(1) in AV2_CITY_ORIGINS:
            return m.group(1)
    raise LogError(
        f"cannot tell the city of Argoverse 2 log {log_dir}: no map/log_map_archive_*____<CITY>_city_*.json; "
        f"set [frames] city to one of {', '.join(sorted(AV2_CITY_ORIGINS))}"
    )


def read_av2_log(log_dir: str | Path, rate_hz: float | None = 10.0, city: str | None = None) -> LogFrames:
    """Read an Argoverse 2 log's poses into frames at ``rate_hz`` (10 Hz by default; None: every pose).

    Yaw comes from the scalar-first quaternion (rotation about +z, CCW from the city frame's +x).

    The poses are checked first (:mod:`priorkit.sources.pose_checks`): unit quaternions (within
    :data:`~priorkit.sources.pose_checks.QUATERNION_NORM_TOLERANCE`), timestamps whose rows per second fit
    nanoseconds, one pose per timestamp (rows repeated exactly are dropped with a WARNING).

    Raises:
        LogError: the folder or pose file is missing or truncated, a column is missing, the log is empty, a
            pose has a NaN, a quaternion is not unit, the timestamps are not nanoseconds, or one timestamp
            has different poses (the error names the file and row).
    """
    log_dir = Path(log_dir)
    pose_path = log_dir / POSE_FILE
    if log_dir.is_file():
        raise LogError(f"{log_dir} is a file, not an Argoverse 2 log folder; [frames] logs must name log folders "
                       "(for a GPS log file set [frames] source = \"gps\")")
    if not log_dir.is_dir():
        raise LogError(f"Argoverse 2 log folder {log_dir} does not exist; check [frames] logs in the config")
    if not pose_path.is_file():
        raise LogError(f"Argoverse 2 log {log_dir} has no {POSE_FILE}; is this a log folder?")
    try:
        table = _read_feather(pose_path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise LogError(f"{pose_path} cannot be read ({exc}); it may be truncated: re-download the log") from None
    missing = [c for c in _POSE_COLUMNS if c not in table.column_names]
    if missing:
        raise LogError(
            f"{pose_path} lacks column(s) {', '.join(missing)}; an Argoverse 2 pose file has {', '.join(_POSE_COLUMNS)}"
        )
    if table.num_rows == 0:
        raise LogError(f"{pose_path} has no poses")
    cols = {c: table.column(c).to_numpy(zero_copy_only=False) for c in _POSE_COLUMNS}
    check_finite({c: cols[c] for c in _POSE_COLUMNS[1:]}, pose_path)
    ts = cols["timestamp_ns"].astype(np.int64)
    quats = np.column_stack([cols[c] for c in ("qw", "qx", "qy", "qz")]).astype(np.float64)
    check_quaternion_norms(quats, str(pose_path), timestamps=ts)
    order = np.argsort(ts, kind="stable")
    ts = ts[order]
    check_time_unit(ts, str(pose_path), declared="nanoseconds", nominal_rate_hz=AV2_POSE_RATE_HZ, frame_rate_hz=rate_hz)
    names = _POSE_COLUMNS[1:] + (("tz_m",) if "tz_m" in table.column_names else ())
    pose_values = np.column_stack(
        [cols[c] if c in cols else table.column(c).to_numpy(zero_copy_only=False) for c in names]
    ).astype(np.float64)
    keep = dedupe_timestamps(ts, pose_values[order], names, str(pose_path), lambda i: f"row {int(order[i])}")
    order, ts = order[keep], ts[keep]
    city_code = av2_city_of(log_dir, city)
    crs = av2_city_crs(city_code)
    frame_index, frame_t, pick = select_frames(ts, rate_hz)
    rows = order[pick]
    x = cols["tx_m"][rows].astype(np.float64)
    y = cols["ty_m"][rows].astype(np.float64)
    yaw = yaw_from_quaternion_wxyz(cols["qw"][rows], cols["qx"][rows], cols["qy"][rows], cols["qz"][rows])
    lon, lat = crs.to_lonlat(x, y)
    split = split_from_path(log_dir)
    return LogFrames(
        log_id=log_dir.name,
        source_path=log_dir,
        crs=crs,
        frame_index=frame_index,
        timestamp_ns=frame_t,
        x_m=x,
        y_m=y,
        yaw_rad=yaw,
        lon_deg=np.asarray(lon, dtype=np.float64),
        lat_deg=np.asarray(lat, dtype=np.float64),
        split=np.array([split] * frame_index.size, dtype=object),
        frame_source="log",
        map_path=av2_map_path(log_dir),
        track=PoseTrack(
            ts, cols["tx_m"][order].astype(np.float64), cols["ty_m"][order].astype(np.float64),
            yaw_from_quaternion_wxyz(cols["qw"][order], cols["qx"][order], cols["qy"][order], cols["qz"][order]),
        ),
    )
