"""Argoverse 2 motion-forecasting scenarios (``[frames] source = "av2-scenario"``).

A scenario folder (``.../train/<scenario_id>/``) holds ``scenario_<scenario_id>.parquet`` and
``log_map_archive_<scenario_id>.json``. The Parquet file, as ``av2.datasets.motion_forecasting.
scenario_serialization`` writes it, has one row per track and timestep: ``observed``, ``track_id``,
``object_type``, ``object_category``, ``timestep`` (0..num_timestamps-1, 10 Hz), ``position_x``,
``position_y`` (metres in the city frame), ``heading`` (radians, CCW from the city frame's +x),
``velocity_x``, ``velocity_y``, and the scenario's ``scenario_id``, ``city`` (``"pittsburgh"``,
``"palo-alto"``, ...), ``start_timestamp`` and ``end_timestamp`` (ns, stored as doubles),
``num_timestamps`` and ``focal_track_id`` in every row.

One scenario is one log: one frame per timestep of the ego track, the AV's own (``track_id == "AV"``,
``ego_track = "av"``) or the focal track (``ego_track = "focal"``); ``timestamp_ns = start_timestamp +
timestep * 100 ms`` and ``frame_index = timestep`` (at another ``rate_hz`` the frames are picked by
:func:`~priorkit.sources.logs.select_frames`). City and CRS come from the ``city`` column (or
``[frames] city``); the map archive, in the same city frame, gives the HD prior and ground truth wherever
it covers the window (a scenario's map is a local crop around it).

Only the columns named above are read (pyarrow, no pandas), so a scenario costs milliseconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from priorkit.errors import ConfigError, LogError
from priorkit.geometry.ego_state import PoseTrack
from priorkit.geometry.projection import av2_city_code, av2_city_crs
from priorkit.sources.logs import LogFrames, check_finite, select_frames, split_from_path

__all__ = ["read_av2_scenario", "scenario_files", "SCENARIO_PERIOD_NS", "AV_TRACK_ID"]

#: Time between a scenario's timesteps (10 Hz).
SCENARIO_PERIOD_NS = 100_000_000
#: The track id of the autonomous vehicle's own track.
AV_TRACK_ID = "AV"
_TRACK_COLUMNS = ("track_id", "timestep", "position_x", "position_y", "heading")
_SCENARIO_COLUMNS = ("scenario_id", "city", "start_timestamp", "focal_track_id")


def scenario_files(path: str | Path) -> tuple[Path, Path | None]:
    """(the scenario's Parquet file, its map archive or None) for a scenario folder or its Parquet file.

    Raises:
        LogError: the path does not exist, or the folder holds no (or several) ``scenario_*.parquet``.
    """
    path = Path(path)
    if path.is_file():
        folder, parquet = path.parent, path
    elif path.is_dir():
        folder = path
        found = sorted(path.glob("scenario_*.parquet"))
        if not found:
            raise LogError(
                f"{path} has no scenario_*.parquet; is this an Argoverse 2 motion-forecasting scenario folder? "
                "(for a sensor log set [frames] source = \"av2\")"
            )
        if len(found) > 1:
            raise LogError(f"{path} holds {len(found)} scenario_*.parquet files; a scenario folder holds one "
                           f"({found[0].name}, {found[1].name}, ...): list the files in [frames] logs instead")
        parquet = found[0]
    else:
        raise LogError(f"Argoverse 2 scenario {path} does not exist; check [frames] logs in the config")
    sid = parquet.name[len("scenario_"):-len(".parquet")] if parquet.name.startswith("scenario_") else parquet.stem
    map_path = folder / f"log_map_archive_{sid}.json"
    if not map_path.is_file():
        maps = sorted(folder.glob("log_map_archive_*.json"))
        map_path = maps[0] if len(maps) == 1 else None
    return parquet, map_path


def _scalar(table: pa.Table, name: str, path: Path) -> object:
    """The one value of a per-scenario column (every row holds it)."""
    col = table.column(name)
    first = col[0].as_py()
    if col.null_count or pc.any(pc.not_equal(col, col[0])).as_py():
        raise LogError(f"{path}: column {name} must hold one value for the whole scenario (first: {first!r})")
    return first


def read_av2_scenario(
    path: str | Path, ego_track: str = "av", rate_hz: float | None = None, city: str | None = None
) -> LogFrames:
    """One Argoverse 2 forecasting scenario's frames along its ego track (see the module docstring).

    Args:
        path: the scenario folder (or its ``scenario_<id>.parquet``).
        ego_track: ``"av"`` (``track_id == "AV"``) or ``"focal"`` (the scenario's ``focal_track_id``).
        rate_hz: None: every timestep (10 Hz); otherwise frames picked at that rate.
        city: overrides the ``city`` column (a code ``PIT`` or a name ``pittsburgh``).

    Returns:
        LogFrames with ``log_id`` = the scenario id, ``source_path`` = the Parquet file, ``map_path`` = the
        map archive (None where the folder has none: no HD prior), ``frame_source = "log"``.

    Raises:
        LogError: a file is missing or unreadable, a column is missing, the ego track is not in the file,
            a timestep repeats with different values, a value is not finite, or the city is unknown.
        ConfigError: ``ego_track`` is neither ``"av"`` nor ``"focal"``.
    """
    if ego_track not in ("av", "focal"):
        raise ConfigError(f"[frames] ego_track = {ego_track!r} is not one of av, focal")
    parquet, map_path = scenario_files(path)
    try:
        schema = pq.read_schema(parquet)
        missing = [c for c in _TRACK_COLUMNS + _SCENARIO_COLUMNS if c not in schema.names]
        if missing:
            raise LogError(
                f"{parquet} lacks column(s) {', '.join(missing)}; an Argoverse 2 scenario has "
                f"{', '.join(_TRACK_COLUMNS + _SCENARIO_COLUMNS)} (see av2.datasets.motion_forecasting)"
            )
        table = pq.read_table(parquet, columns=list(_TRACK_COLUMNS + _SCENARIO_COLUMNS))
    except (pa.ArrowInvalid, OSError) as exc:
        raise LogError(f"{parquet} cannot be read ({exc}); it may be truncated: re-download the scenario") from None
    if table.num_rows == 0:
        raise LogError(f"{parquet} has no rows")
    scenario_id = str(_scalar(table, "scenario_id", parquet))
    focal = _scalar(table, "focal_track_id", parquet)
    start = _scalar(table, "start_timestamp", parquet)
    track = AV_TRACK_ID if ego_track == "av" else str(focal)
    rows = table.filter(pc.equal(table.column("track_id"), track))
    if rows.num_rows == 0:
        what = "the AV's track (track_id \"AV\")" if ego_track == "av" else f"the focal track {track!r}"
        raise LogError(f"{parquet} has no rows of {what}; set [frames] ego_track = "
                       f"\"{'focal' if ego_track == 'av' else 'av'}\" or check the file")
    cols = {c: rows.column(c).to_numpy(zero_copy_only=False) for c in ("timestep", "position_x", "position_y", "heading")}
    check_finite({c: cols[c] for c in ("position_x", "position_y", "heading")}, parquet)
    try:
        # int64 as written by the av2 package from integer timestamps; a double (the released dataset)
        # holds the nanoseconds to its 64 ns resolution at today's epoch times.
        start_ns = int(start) if isinstance(start, int) else int(round(float(start)))
    except (TypeError, ValueError, OverflowError):
        raise LogError(f"{parquet}: start_timestamp {start!r} is not a number of nanoseconds") from None
    step = cols["timestep"].astype(np.int64)
    order = np.argsort(step, kind="stable")
    step = step[order]
    values = np.column_stack([cols[c][order] for c in ("position_x", "position_y", "heading")]).astype(np.float64)
    if step.size > 1:
        dup = np.flatnonzero(np.diff(step) == 0)
        if dup.size:
            same = np.all(values[dup] == values[dup + 1], axis=1)
            if not same.all():
                t = int(step[dup[~same][0]])
                raise LogError(f"{parquet}: track {track!r} has two different states at timestep {t}; the file is corrupt")
            keep = np.ones(step.size, bool)
            keep[dup + 1] = False
            step, values = step[keep], values[keep]
    if step.size and step[0] < 0:
        raise LogError(f"{parquet}: track {track!r} has a negative timestep ({int(step[0])})")
    code = av2_city_code(city) if city else _city_of(table, parquet)
    crs = av2_city_crs(code)
    ts = start_ns + step * SCENARIO_PERIOD_NS
    if rate_hz is None:
        frame_index, frame_t, pick = step, ts, np.arange(step.size, dtype=np.int64)
    else:
        frame_index, frame_t, pick = select_frames(ts, rate_hz)
    x, y = values[pick, 0], values[pick, 1]
    yaw = (values[pick, 2] + np.pi) % (2.0 * np.pi) - np.pi
    lon, lat = crs.to_lonlat(x, y)
    split = split_from_path(parquet.parent)
    return LogFrames(
        log_id=scenario_id,
        source_path=parquet,
        crs=crs,
        frame_index=np.asarray(frame_index, dtype=np.int64),
        timestamp_ns=np.asarray(frame_t, dtype=np.int64),
        x_m=np.ascontiguousarray(x),
        y_m=np.ascontiguousarray(y),
        yaw_rad=np.ascontiguousarray(yaw),
        lon_deg=np.asarray(lon, dtype=np.float64),
        lat_deg=np.asarray(lat, dtype=np.float64),
        split=np.array([split] * int(pick.size), dtype=object),
        frame_source="log",
        map_path=map_path,
        # The ego state (schema 1.1) from the track's every timestep, as for a sensor log's poses.
        track=PoseTrack(ts, values[:, 0].copy(), values[:, 1].copy(), values[:, 2].copy()),
    )


def _city_of(table: pa.Table, parquet: Path) -> str:
    name = _scalar(table, "city", parquet)
    try:
        return av2_city_code(str(name))
    except ConfigError as exc:
        raise LogError(f"{parquet}: {exc}; set [frames] city if the file's city is right but spelt otherwise") from None
