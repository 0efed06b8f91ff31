"""Frames sampled along an HD map's lane centrelines (``[frames] source = "lanes"``).

One real log gives about 160 frames at 10 Hz; its map gives thousands. Every lane centreline is sampled
every ``spacing_m`` metres of arc length from its start (s = 0, spacing, 2·spacing, … < length, so a lane's
end, which is its successor's start, is sampled once), in its direction of travel and, where the lane
may be driven both ways (``HdMap.lane_two_way``), also in the other. The heading is the centreline's
tangent; latitude and longitude come from the map's georeference (the log CRS). Poses that repeat one
another (1 cm, 0.01 rad; several successors start at one point) are kept once.

Frames carry ``frame_source = "lanes"``; ``frame_index`` numbers them in sampling order; ``timestamp_ns``
is synthetic (``frame_index`` × 100 ms, no time was recorded). ``split`` is an area split
(:func:`priorkit.splits.area_split`) with a buffer of the window's half diagonal: frames in the buffer
are dropped; :func:`sample_lane_frames` also returns how many each split keeps.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from typing import Any

from priorkit.config import EgoWindow, FramesConfig, HdConfig
from priorkit.errors import ConfigError, LogError
from priorkit.sources.hd_loader import load_hd_map
from priorkit.sources.hd_map import HdMap
from priorkit.sources.logs import LogFrames
from priorkit.splits import AreaSplit, area_split

__all__ = [
    "lane_frames",
    "sample_lane_frames",
    "sample_lane_poses",
    "lane_frames_for_log",
    "lane_maps_for_log",
    "lane_frames_jointly",
    "LANE_FRAME_PERIOD_NS",
]

#: Synthetic time step between lane frames (they have no recorded time).
LANE_FRAME_PERIOD_NS = 100_000_000


def sample_lane_poses(hd_map: HdMap, spacing_m: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Poses along every lane centreline: (x_m [F], y_m [F], yaw_rad [F], lane [F] int64 lane index).

    Raises:
        ConfigError: ``spacing_m`` is not positive.
    """
    if not (spacing_m > 0 and np.isfinite(spacing_m)):
        raise ConfigError(f"[frames] lane_spacing_m must be a positive number of metres, got {spacing_m!r}")
    coords = hd_map.lane_coords
    offsets = hd_map.lane_offsets
    n_lanes = offsets.shape[0] - 1
    if n_lanes == 0 or coords.shape[0] < 2:
        empty = np.zeros(0)
        return empty, empty, empty, np.zeros(0, dtype=np.int64)
    seg = np.linalg.norm(np.diff(coords, axis=0), axis=1)
    ends = offsets[1:-1] - 1
    seg[ends[(ends >= 0) & (ends < seg.shape[0])]] = 0.0  # no "segment" joins two lanes
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    start_c = cum[offsets[:-1]]
    length = cum[offsets[1:] - 1] - start_c
    counts = np.where(length > 0, np.ceil(length / spacing_m - 1e-9), 0).astype(np.int64)
    lane = np.repeat(np.arange(n_lanes, dtype=np.int64), counts)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    k = np.arange(lane.shape[0]) - np.repeat(first, counts)
    target = start_c[lane] + k * spacing_m
    i = np.searchsorted(cum, target, side="right") - 1
    lo = offsets[:-1][lane]
    hi = offsets[1:][lane] - 2
    i = np.clip(i, lo, hi)
    # Skip zero-length segments so the tangent is defined.
    d = coords[i + 1] - coords[i]
    seg_len = np.hypot(d[:, 0], d[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(seg_len > 0, (target - cum[i]) / seg_len, 0.0)
    p = coords[i] + np.clip(t, 0.0, 1.0)[:, None] * d
    yaw = np.arctan2(d[:, 1], d[:, 0])
    good = seg_len > 0
    x, y, yaw, lane = p[good, 0], p[good, 1], yaw[good], lane[good]
    two = hd_map.lane_two_way[lane]
    if two.any():
        x = np.concatenate([x, x[two]])
        y = np.concatenate([y, y[two]])
        yaw = np.concatenate([yaw, yaw[two] + np.pi])
        lane = np.concatenate([lane, lane[two]])
    yaw = (yaw + np.pi) % (2.0 * np.pi) - np.pi
    key = np.column_stack([np.round(x * 100), np.round(y * 100), np.round(yaw * 100)]).astype(np.int64)
    _, first_idx = np.unique(key, axis=0, return_index=True)
    order = np.sort(first_idx)
    return x[order], y[order], yaw[order], lane[order]


def sample_lane_frames(
    hd_map: HdMap,
    spacing_m: float = 2.0,
    *,
    window: EgoWindow = EgoWindow(),
    split_tile_m: float = 100.0,
    split_val_fraction: float = 0.2,
    split_seed: int = 0,
    log_id: str | None = None,
    drop_buffer: bool = True,
    official_split: str | None = None,
) -> tuple[LogFrames, AreaSplit]:
    """Lane frames and their area split (before dropping: ``split.report()`` says what each split keeps).

    ``log_id`` defaults to ``"<map's log id or name>-lanes"``. With ``drop_buffer`` the frames in the
    buffer between train and val areas are left out of the returned frames. ``official_split``: when the
    map's log has an official split (an Argoverse 2 ``val`` log, say), every frame takes it and no area
    split is made.
    """
    x, y, yaw, _lane = sample_lane_poses(hd_map, spacing_m)
    clear = hd_map.windows_clear_of_cuts(x, y, yaw, window.half_length_m, window.half_width_m)
    x, y, yaw = x[clear], y[clear], yaw[clear]
    split = _split_for(x, y, official_split, split_tile_m, split_val_fraction, split_seed, window)
    return _lane_log_frames(hd_map, x, y, yaw, split, log_id, drop_buffer), split


def _split_for(
    x: np.ndarray, y: np.ndarray, official_split: str | None, tile_m: float, val_fraction: float, seed: int,
    window: EgoWindow,
) -> AreaSplit:
    if official_split is not None:
        labels = np.full(x.shape[0], official_split, dtype=object)
        return AreaSplit(labels=labels, keep=np.ones(x.shape[0], bool), tile_m=float(tile_m),
                         val_fraction=float("nan"), seed=int(seed), buffer_m=0.0)
    return area_split(x, y, tile_m=tile_m, val_fraction=val_fraction, seed=seed, buffer_m=window.half_diagonal_m)


def _lane_log_frames(
    hd_map: HdMap, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, split: AreaSplit, log_id: str | None, drop_buffer: bool
) -> LogFrames:
    keep = split.keep if drop_buffer else np.ones(x.shape[0], dtype=bool)
    x, y, yaw = x[keep], y[keep], yaw[keep]
    n = int(x.shape[0])
    frame_index = np.arange(n, dtype=np.int64)
    lon, lat = hd_map.crs.to_lonlat(x, y) if n else (np.zeros(0), np.zeros(0))
    return LogFrames(
        log_id=log_id or f"{hd_map.log_id or hd_map.name}-lanes",
        source_path=hd_map.source_path,
        crs=hd_map.crs,
        frame_index=frame_index,
        timestamp_ns=frame_index * LANE_FRAME_PERIOD_NS,
        x_m=x.astype(np.float64),
        y_m=y.astype(np.float64),
        yaw_rad=yaw.astype(np.float64),
        lon_deg=np.asarray(lon, dtype=np.float64),
        lat_deg=np.asarray(lat, dtype=np.float64),
        split=np.asarray(split.labels[keep], dtype=object),
        frame_source="lanes",
        map_path=hd_map.source_path,
    )


def lane_frames(
    hd_map: HdMap,
    spacing_m: float = 2.0,
    *,
    window: EgoWindow = EgoWindow(),
    split_tile_m: float = 100.0,
    split_val_fraction: float = 0.2,
    split_seed: int = 0,
    log_id: str | None = None,
    official_split: str | None = None,
) -> LogFrames:
    """Frames along the map's lanes, area-split, buffer frames dropped (see the module docstring)."""
    frames, _ = sample_lane_frames(
        hd_map,
        spacing_m,
        window=window,
        split_tile_m=split_tile_m,
        split_val_fraction=split_val_fraction,
        split_seed=split_seed,
        log_id=log_id,
        official_split=official_split,
    )
    return frames


def lane_frames_for_log(
    path: str | Path, frames_cfg: FramesConfig, window: EgoWindow = EgoWindow(), hd_cfg: HdConfig | None = None
) -> list[tuple[LogFrames, dict[str, Any]]]:
    """``[frames] source = "lanes"`` for one entry of ``[frames] logs``: lane frames and their split report.

    An Argoverse 2 log folder gives one set (its map archive). A nuScenes dataroot (with
    ``<nuscenes_version>/scene.json``) gives one set per location its scenes visit (that location's map
    expansion; ``log_id`` = ``<location>-lanes``). Spacing and split come from ``frames_cfg``
    (``lane_spacing_m``, ``split_tile_m``, ``split_val_fraction``, ``split_seed``); the buffer is the
    window's half diagonal.

    Raises:
        LogError: the path is neither an Argoverse 2 log nor a nuScenes dataroot, or it has no HD map.
    """
    return lane_frames_jointly(lane_maps_for_log(path, frames_cfg, hd_cfg), frames_cfg, window)


def lane_maps_for_log(path: str | Path, frames_cfg: FramesConfig, hd_cfg: HdConfig | None = None) -> list[HdMap]:
    """The HD maps that ``[frames] source = "lanes"`` samples for one entry of ``[frames] logs``.

    Raises:
        LogError: the path is neither an Argoverse 2 log nor a nuScenes dataroot, or it has no HD map.
    """
    path = Path(path)
    maps: list[HdMap] = []
    if (path / frames_cfg.nuscenes_version / "scene.json").is_file():
        from priorkit.sources.nuscenes import read_nuscenes_scenes

        corrections = hd_cfg.corrections if hd_cfg is not None else {}
        seen: set[str] = set()
        for scene in read_nuscenes_scenes(path, frames_cfg.nuscenes_version, None, corrections):
            if scene.crs.name in seen:
                continue
            seen.add(scene.crs.name)
            hd = load_hd_map(scene, hd_cfg if hd_cfg is not None and hd_cfg.dataroot is not None else None)
            if hd is not None:
                maps.append(hd.for_log(f"{scene.crs.name.split(':', 1)[1]}"))
    elif (map_file := av2_map_only(path)) is not None:
        maps.append(read_av2_map_only(map_file, frames_cfg.city))
    else:
        from priorkit.sources.av2 import read_av2_log

        log = read_av2_log(path, frames_cfg.rate_hz or 10.0, frames_cfg.city)
        hd = load_hd_map(log, hd_cfg)
        if hd is not None:
            maps.append(hd)
    if not maps:
        raise LogError(
            f"{path}: [frames] source = \"lanes\" needs an HD map: an Argoverse 2 log with map/log_map_archive_*.json, "
            f"an Argoverse 2 map folder or log_map_archive_*.json, or a nuScenes dataroot with "
            f"{frames_cfg.nuscenes_version}/ and maps/expansion/"
        )
    return maps


_AV2_MAP_CITY_RE = re.compile(r"____([A-Za-z]{3})_city_\d+\.json$")


def av2_map_only(path: Path) -> Path | None:
    """The map archive of an Argoverse 2 map with no poses, or None when ``path`` is not one.

    ``path`` is a ``log_map_archive_*.json`` (or any ``*.json`` named ``..._<CITY>_city_<id>.json``), or a
    folder without ``city_SE3_egovehicle.feather`` that holds exactly one such file directly or under
    ``map/``.

    Raises:
        LogError: the folder holds several map archives (the message lists two: name the files instead).
    """
    from priorkit.sources.av2 import POSE_FILE

    if path.is_file():
        if path.suffix == ".json" and (path.name.startswith("log_map_archive_") or _AV2_MAP_CITY_RE.search(path.name)):
            return path
        return None
    if not path.is_dir() or (path / POSE_FILE).is_file():
        return None
    found = sorted(path.glob("log_map_archive_*.json")) or sorted((path / "map").glob("log_map_archive_*.json"))
    if len(found) > 1:
        raise LogError(f"{path} holds {len(found)} map archives ({found[0].name}, {found[1].name}, ...); "
                       "list the files themselves in [frames] logs")
    return found[0] if found else None


def read_av2_map_only(map_file: Path, city: str | None = None) -> HdMap:
    """An Argoverse 2 map archive read on its own, in its city's frame (from its name or ``city``).

    The map's log id is the part of ``log_map_archive_<id>____<CITY>_city_<n>.json`` between the prefix and
    ``____`` (else the file's stem), so its lane frames are ``<id>-lanes``.

    Raises:
        LogError: the city is neither in the file's name nor given.
        MapError: the archive is malformed.
    """
    from priorkit.geometry.projection import AV2_CITY_ORIGINS, av2_city_code, av2_city_crs
    from priorkit.sources.hd_loader import load_av2_map_file

    m = _AV2_MAP_CITY_RE.search(map_file.name)
    code = av2_city_code(city) if city else (m.group(1).upper() if m and m.group(1).upper() in AV2_CITY_ORIGINS else None)
    if code is None:
        raise LogError(
            f"cannot tell the city of Argoverse 2 map {map_file}: its name does not end in ____<CITY>_city_<n>.json; "
            f"set [frames] city to one of {', '.join(sorted(AV2_CITY_ORIGINS))}"
        )
    stem = map_file.name[: -len(".json")]
    log_id = stem[len("log_map_archive_"):] if stem.startswith("log_map_archive_") else stem
    log_id = log_id.split("____", 1)[0] or stem.strip("_")
    return load_av2_map_file(map_file, av2_city_crs(code)).for_log(log_id)


def lane_frames_jointly(
    maps: list[HdMap], frames_cfg: FramesConfig, window: EgoWindow = EgoWindow()
) -> list[tuple[LogFrames, dict[str, Any]]]:
    """Lane frames of several maps with ONE area split per CRS over all of them.

    Poses whose window would hold a point where the map's crop cuts a lane are not sampled. Maps of one
    city (several Argoverse 2 logs of PIT, say) overlap: split separately, one place could be
    val in one map and train in another. Split together, a place has one label, and the buffer holds
    between every train and every val frame of the run in that CRS. Returns (frames, split report) per map.
    """
    samples = []
    cut: list[int] = []
    for hd in maps:
        x, y, yaw = sample_lane_poses(hd, frames_cfg.lane_spacing_m)[:3]
        # Not where the window would hold the crop's cut: the road would seem to end there.
        clear = hd.windows_clear_of_cuts(x, y, yaw, window.half_length_m, window.half_width_m)
        samples.append((x[clear], y[clear], yaw[clear]))
        cut.append(int((~clear).sum()))
    out: list[tuple[LogFrames, dict[str, Any]] | None] = [None] * len(maps)
    by_crs: dict[Any, list[int]] = {}
    for k, hd in enumerate(maps):
        by_crs.setdefault(hd.crs, []).append(k)
    for members in by_crs.values():
        x = np.concatenate([samples[k][0] for k in members])
        y = np.concatenate([samples[k][1] for k in members])
        split = _split_for(x, y, None, frames_cfg.split_tile_m, frames_cfg.split_val_fraction, frames_cfg.split_seed, window)
        start = 0
        for k in members:
            n = samples[k][0].shape[0]
            part = AreaSplit(
                labels=split.labels[start : start + n], keep=split.keep[start : start + n], tile_m=split.tile_m,
                val_fraction=split.val_fraction, seed=split.seed, buffer_m=split.buffer_m,
            )
            frames = _lane_log_frames(maps[k], *samples[k], part, None, True)
            report = part.report()
            report["split_over_maps"] = len(members)
            report["at_crop_cut"] = cut[k]
            out[k] = (frames, report)
            start += n
    return [o for o in out if o is not None]
