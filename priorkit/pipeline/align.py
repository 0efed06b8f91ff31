"""``align`` for a run: the rigid OSM <-> HD-map offset of every log (:mod:`priorkit.align` does the math)."""

from __future__ import annotations

from typing import Any

from priorkit.config import RunConfig
from priorkit.errors import ConfigError, PriorkitError
from priorkit.pipeline.frames import iter_log_frames
from priorkit.sources.hd_loader import load_hd_map
from priorkit.align import GATE_START_M
from priorkit.sources.osm_log import ROADS_PAD_M, osm_roads_for_log, points_bbox_lonlat, projected_roads

__all__ = ["align"]


def align(config: RunConfig) -> list[dict[str, Any]]:
    """The rigid OSM ↔ HD-map offset of every log's map area (JSON-able dicts, one per log).

    OSM road centrelines are matched against the HD map's road centrelines (not lane centrelines), over
    the whole map of the log; see :func:`priorkit.align.estimate_offset`.
    """
    from priorkit.align import estimate_offset

    if config.sd is None:
        raise ConfigError(f"{config.path or 'config'}: align needs an [sd] section (the OSM roads)")
    results: list[dict[str, Any]] = []
    for item in iter_log_frames(config):
        if isinstance(item, PriorkitError):
            results.append({"error": str(item)})
            continue
        frames = item
        try:
            hd_map = load_hd_map(frames, config.hd)
            if hd_map is None:
                results.append({
                    "log_id": frames.log_id,
                    "error": "no HD map for this log; align compares OSM with a dataset's own map "
                    "(Argoverse 2 or nuScenes logs)",
                })
                continue
            # The roads the estimate can match: near the map's roads, not only the log's windows.
            near = points_bbox_lonlat(frames.crs, hd_map.road_coords, 2 * GATE_START_M + ROADS_PAD_M) if hd_map.road_coords.shape[0] else None
            roads, reason = osm_roads_for_log(config, frames, near)
            if roads is None:
                results.append({"log_id": frames.log_id, "error": f"no OSM roads: {reason}"})
                continue
            result = estimate_offset(projected_roads(roads, frames.crs), hd_map)
            entry = {"log_id": frames.log_id, **result.to_json()}
            if frames.crs.name.startswith("nuscenes:"):
                location = frames.crs.name.split(":", 1)[1]
                previous = tuple(config.hd.corrections.get(location, (0.0, 0.0, 0.0))) if config.hd else (0.0, 0.0, 0.0)
                entry["corrections_entry"] = {location: list(result.as_correction(previous))}
            results.append(entry)
        except PriorkitError as exc:
            results.append({"log_id": frames.log_id, "error": str(exc)})
    return results
