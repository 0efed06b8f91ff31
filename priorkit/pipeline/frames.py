"""The frames of a run: every configured log read with its source, ids checked, never raising.

``lanes`` runs sample poses along every log's HD map and split them by area jointly per CRS (once per
process and config).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from priorkit.config import RunConfig
from priorkit.errors import ConfigError, InputError, LogError, PriorkitError
from priorkit.shards.manifest import shard_index_of
from priorkit.sources.av2 import read_av2_log
from priorkit.sources.av2_scenario import read_av2_scenario
from priorkit.sources.lanes import lane_frames_jointly, lane_maps_for_log
from priorkit.sources.logs import LogFrames, read_gps_log
from priorkit.sources.nuscenes import read_nuscenes_scenes
from priorkit.sources.osm_log import log_bbox_lonlat

__all__ = ["log_paths", "read_log_frames", "iter_log_frames", "iter_entries", "log_bbox_lonlat", "shard_tasks", "lane_sets"]

log = logging.getLogger(__name__)


def log_paths(config: RunConfig) -> list[Path]:
    """The configured logs (globs already expanded by the config loader).

    Raises:
        ConfigError: no log is configured.
    """
    if not config.frames.logs:
        raise ConfigError(f"{config.path or 'config'}: [frames] logs is empty; list the logs to extract")
    return list(config.frames.logs)


def read_log_frames(config: RunConfig, path: Path) -> list[LogFrames]:
    """Read the frames of one configured entry with the configured source and rate.

    Most sources give one log per entry; a nuScenes dataroot gives one per scene. ``lanes`` samples ego
    poses along the HD map of an Argoverse 2 log (frame_source "lanes", split by area).
    """
    frames = config.frames
    rate = frames.effective_rate_hz
    if frames.source == "av2":
        return [read_av2_log(path, rate_hz=rate, city=frames.city)]
    if frames.source == "av2-scenario":
        return [read_av2_scenario(path, ego_track=frames.ego_track, rate_hz=rate, city=frames.city)]
    if frames.source == "gps":
        return [read_gps_log(path, rate_hz=rate)]
    if frames.source == "nuscenes":
        corrections = config.hd.corrections if config.hd is not None else {}
        return read_nuscenes_scenes(path, version=frames.nuscenes_version, rate_hz=rate, corrections=corrections)
    if frames.source == "lanes":
        result = lane_sets(config).get(str(path))
        if result is None:
            raise ConfigError(f"{path} is not in [frames] logs")
        if isinstance(result, PriorkitError):
            raise result
        return [f for f, _ in result]
    raise ConfigError(f"[frames] source = {frames.source!r} is not available")


_LANE_SETS: dict[tuple[str, str], dict[str, Any]] = {}


def lane_sets(config: RunConfig) -> dict[str, Any]:
    """Lane frames of every entry of a ``lanes`` run, area-split jointly per CRS (cached per process).

    Returns ``{entry: [(LogFrames, split report), ...] or the PriorkitError reading it}``.
    """
    key = (str(config.path), config.config_hash())
    if key not in _LANE_SETS:
        maps_of: dict[str, Any] = {}
        for path in log_paths(config):
            try:
                maps_of[str(path)] = lane_maps_for_log(path, config.frames, config.hd)
            except PriorkitError as exc:
                maps_of[str(path)] = exc
        good = [(p, m) for p, ms in maps_of.items() if not isinstance(ms, PriorkitError) for m in ms]
        sets = lane_frames_jointly([m for _, m in good], config.frames, config.window)
        result: dict[str, Any] = {p: v for p, v in maps_of.items() if isinstance(v, PriorkitError)}
        empty: dict[str, PriorkitError] = {}
        for (p, hd), item in zip(good, sets):
            log.info("lane frames of %s: %s", item[0].log_id, item[1])
            if len(item[0]) == 0:
                empty.setdefault(p, LogError(_no_lane_frames(hd, item[1], config)))  # reported by the caller
                continue
            result.setdefault(p, []).append(item)
        for p, exc in empty.items():
            result.setdefault(p, exc)  # only when none of the entry's maps gave a frame
        _LANE_SETS.clear()
        _LANE_SETS[key] = result
    return _LANE_SETS[key]


def _no_lane_frames(hd: Any, report: dict[str, Any], config: RunConfig) -> str:
    """Why a map gave no lane frames: its poses all at a crop cut, or all in the split's buffer."""
    where = f"{hd.source_path}: no lane frames"
    at_cut, total = int(report.get("at_crop_cut", 0)), int(report.get("total", 0))
    w = config.window
    if total == 0 and at_cut > 0:
        return (f"{where}: every one of the {at_cut:,} poses sampled along its lanes lies where the "
                f"{w.length_m:g} m x {w.width_m:g} m window would hold a point where the map's crop cuts a lane "
                "(the road would seem to end there); the map is too small for the window: use a larger map or a "
                "smaller [window]")
    if total == 0:
        return f"{where}: the map has no lane centrelines to sample"
    return (f"{where}: all {total:,} poses clear of the map's crop cuts fall in the buffer between the train and val "
            f"areas ({int(report.get('dropped', 0)):,} dropped; {at_cut:,} more at a crop cut); use a larger "
            "[frames] split_tile_m or a larger map")


def iter_log_frames(config: RunConfig) -> Iterator[LogFrames | PriorkitError]:
    """Every configured log's frames; an entry that cannot be read yields its error instead (never raises)."""
    for _, item in iter_entries(config):
        yield item


def iter_entries(config: RunConfig) -> Iterator[tuple[Path, LogFrames | PriorkitError]]:
    """(config entry, its frames or the error reading them) for every log; a log id seen twice is an error."""
    seen: dict[str, Path] = {}
    for path in log_paths(config):
        try:
            logs = read_log_frames(config, path)
        except PriorkitError as exc:
            yield path, exc
            continue
        except Exception as exc:  # a reader bug or an input it did not foresee: report it, go on
            log.debug("reading %s failed", path, exc_info=True)
            yield path, InputError(f"{path} cannot be read ({type(exc).__name__}: {exc}); check the file")
            continue
        for frames in logs:
            if frames.log_id in seen:
                yield path, ConfigError(
                    f"log id {frames.log_id!r} of {frames.source_path} is also the id of {seen[frames.log_id]}; "
                    "shards are named by log id, so give the logs distinct names (folder or file stem)"
                )
                continue
            seen[frames.log_id] = frames.source_path
            yield path, frames


def shard_tasks(frames: LogFrames, frames_per_shard: int) -> list[tuple[int, np.ndarray]]:
    """(shard_index, frame positions) for every shard of a log: a pure function of the frame indices."""
    shard = shard_index_of(frames.frame_index, frames_per_shard)
    return [(int(s), np.flatnonzero(shard == s)) for s in np.unique(shard)]
