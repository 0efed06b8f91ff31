"""A log's OpenStreetMap roads: the configured extract or the fetched Overpass file, projected once.

The SD priors of a log read their roads through :func:`osm_roads_for_log` (the parse is cached per file
and process by :func:`~priorkit.sources.osm.read_osm_roads`) and :func:`projected_roads` (the projection
and index cached per (extract, CRS), so the logs of one city share them).
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

import numpy as np

from priorkit.config import EgoWindow, RunConfig
from priorkit.geometry.projection import LogCRS
from priorkit.sources.osm import OsmRoads, RoadNetwork, project_roads, read_osm_roads
from priorkit.sources.overpass import merged_path

if TYPE_CHECKING:
    from priorkit.sources.logs import LogFrames

__all__ = ["log_bbox_lonlat", "osm_roads_for_log", "projected_roads", "OSM_NOT_FETCHED"]

#: The reason recorded for the SD priors when the config names an Overpass endpoint that was not fetched.
OSM_NOT_FETCHED = "OSM not fetched (run priorkit fetch)"

log = logging.getLogger(__name__)


def log_bbox_lonlat(frames: "LogFrames", window: EgoWindow) -> tuple[float, float, float, float]:
    """(min_lon, min_lat, max_lon, max_lat) of every window of a log (ego positions ± half diagonal)."""
    r = window.half_diagonal_m
    xs = np.concatenate([frames.x_m - r, frames.x_m + r, frames.x_m - r, frames.x_m + r])
    ys = np.concatenate([frames.y_m - r, frames.y_m - r, frames.y_m + r, frames.y_m + r])
    lon, lat = frames.crs.to_lonlat(xs, ys)
    # Rounded outwards to 1e-5 degrees (about a metre): plan, fetch and extract agree on the cache key.
    q = 1e5
    return (
        math.floor(float(lon.min()) * q) / q,
        math.floor(float(lat.min()) * q) / q,
        math.ceil(float(lon.max()) * q) / q,
        math.ceil(float(lat.max()) * q) / q,
    )


def osm_roads_for_log(config: RunConfig, frames: "LogFrames") -> tuple[OsmRoads | None, str | None]:
    """A log's OSM roads (parsed once per file and process), or None with the reason SD is absent.

    ``config.sd`` must be set (the SD priors are configured).

    Raises:
        InputError: the configured extract is missing or malformed, or has more holes than ``[sd]
            max_missing_node_fraction`` allows.
    """
    sd = config.sd
    if sd is None:
        raise ValueError("osm_roads_for_log needs a config with an [sd] section")
    if sd.osm is not None:
        return read_osm_roads(sd.osm, sd.max_missing_node_fraction), None
    path = merged_path(sd.overpass, log_bbox_lonlat(frames, config.window), config.cache.dir, sd.overpass_tile_deg)
    if not path.exists():
        log.warning("log %s: %s has not been fetched from %s; run `priorkit fetch`", frames.log_id, path.name, sd.overpass)
        return None, OSM_NOT_FETCHED
    return read_osm_roads(path, sd.max_missing_node_fraction), None


_PROJECTED: dict[tuple[int, LogCRS], tuple[OsmRoads, RoadNetwork]] = {}


def projected_roads(roads: OsmRoads, crs: LogCRS) -> RoadNetwork:
    """``project_roads`` cached per (extract, CRS): the logs of one city share their projected index.

    The entry holds the extract itself, so its id cannot be reused by another while cached.
    """
    key = (id(roads), crs)
    hit = _PROJECTED.get(key)
    if hit is None or hit[0] is not roads:
        if len(_PROJECTED) >= 2:
            _PROJECTED.pop(next(iter(_PROJECTED)))
        hit = _PROJECTED[key] = (roads, project_roads(roads, crs))
    return hit[1]
