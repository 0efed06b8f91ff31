"""``plan``: what fetch and extract would do, per log, reading only local files and the cache."""

from __future__ import annotations

from typing import Any

import numpy as np

from priorkit.config import RunConfig
from priorkit.errors import PriorkitError
from priorkit.pipeline.frames import iter_log_frames, lane_sets, log_bbox_lonlat, shard_tasks
from priorkit.priors.base import NOT_CONFIGURED
from priorkit.priors.sd_vector import sd_coverage
from priorkit.sources.hd_loader import load_hd_map
from priorkit.sources.osm_log import OsmCoverageError, osm_roads_for_log

__all__ = ["plan"]


def plan(config: RunConfig) -> list[dict[str, Any]]:
    """What fetch and extract would do, per log (JSON-able dicts; reads only local files and the cache).

    Per log: frames, CRS, bbox; SD: the extract, or the Overpass request and whether it is cached, and
    how many frames lie inside the coverage; HD: the map and how many frames it covers; satellite: zooms,
    tiles needed, cached, missing and the requests a fetch would send (token redacted).
    """
    from priorkit.fetch import overpass_osm_path, plan_tiles

    out: list[dict[str, Any]] = []
    split_reports: dict[str, dict[str, Any]] = {}
    if config.frames.source == "lanes":
        for result in lane_sets(config).values():
            if not isinstance(result, PriorkitError):
                split_reports.update({f.log_id: r for f, r in result})
    for item in iter_log_frames(config):
        if isinstance(item, PriorkitError):
            out.append({"error": str(item)})
            continue
        frames = item
        entry: dict[str, Any] = {
            "log_id": frames.log_id,
            "source": config.frames.source,
            "frame_source": frames.frame_source,
            "frames": len(frames),
            "rate_hz": config.frames.effective_rate_hz,
            "crs": frames.crs.to_json(),
            "bbox_lonlat": list(log_bbox_lonlat(frames, config.window)) if len(frames) else None,
            "shards": len(shard_tasks(frames, config.output.frames_per_shard)),
        }
        splits = [s for s in frames.split.tolist() if s is not None]
        if splits:
            entry["splits"] = {k: splits.count(k) for k in sorted(set(splits))}
        if frames.log_id in split_reports:
            entry["area_split"] = split_reports[frames.log_id]
        if not len(frames):
            out.append(entry)
            continue
        try:
            if config.sd is None:
                entry["sd"] = {"reason": NOT_CONFIGURED}
            else:
                sd: dict[str, Any] = {}
                if config.sd.overpass is not None:
                    bbox = log_bbox_lonlat(frames, config.window)
                    path = overpass_osm_path(config.sd.overpass, bbox, config.cache.dir, config.sd.overpass_tile_deg)
                    sd.update({"overpass": config.sd.overpass, "cached": path.exists(), "cache_file": path.name})
                try:
                    roads, reason = osm_roads_for_log(config, frames)
                except OsmCoverageError as exc:  # no extract holds the log, or two differ: the rest still plans
                    roads, reason = None, None
                    sd["error"] = str(exc)
                if roads is not None:
                    covered = sd_coverage(roads.bounds_lonlat, config.window, frames.crs, frames.x_m, frames.y_m, frames.yaw_rad)
                    sd.update({
                        "osm": roads.path.name, "ways": roads.describe()["ways"], "ways_near_log": roads.count,
                        "frames_in_coverage": int(covered.sum()),
                    })
                elif reason is not None:
                    sd["reason"] = reason
                entry["sd"] = sd
            if config.hd is None:
                entry["hd"] = {"reason": NOT_CONFIGURED}
            else:
                hd_map = load_hd_map(frames, config.hd)
                entry["hd"] = (
                    {"reason": "no HD map for this log"}
                    if hd_map is None
                    else {**hd_map.describe(), "frames_in_map": int(np.sum(hd_map.contains(frames.x_m, frames.y_m)))}
                )
            if config.satellite is None:
                entry["satellite"] = {"reason": NOT_CONFIGURED}
            else:
                tiles = plan_tiles(
                    config.satellite, config.window, frames.crs, frames.x_m, frames.y_m, frames.yaw_rad, config.cache.dir
                )
                entry["satellite"] = tiles.to_json()
        except PriorkitError as exc:
            entry["error"] = str(exc)
        out.append(entry)
    return out

