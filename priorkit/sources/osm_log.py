"""A log's OpenStreetMap roads: the configured extract that covers it (or the fetched Overpass file).

``[sd] osm`` lists one or more extracts. :func:`open_extract` opens one once per process: read directly
(:func:`~priorkit.sources.osm.read_osm_roads`) or through its tiled road cache in ``[cache] dir``
(:mod:`priorkit.sources.osm_cache`, per ``[sd] osm_cache``). :func:`choose_extract` picks a log's
extract by coverage: the extract's header bounding box where the file has one, else the bounding box of
its road nodes. With one extract it is always that one (frames outside it have the SD priors absent, as
before); with several, the log must lie wholly inside one of them, and where several hold it their roads
near the log must be the same; otherwise the log fails with :class:`OsmCoverageError`, naming it and the
extracts.

:func:`osm_roads_for_log` returns only the road pieces near a log (its windows' box, padded), so a log
projects and indexes only those, not the whole city: a log's SD cost is bounded by its own area, and its
SD priors are those from all of the extract's roads (a piece is kept whole or not at all, in order).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from priorkit.config import OSM_CACHE_AUTO_BYTES, EgoWindow, RunConfig, SdConfig
from priorkit.errors import OsmError
from priorkit.geometry.projection import LogCRS
from priorkit.sources.osm import (
    OsmRoads,
    RoadNetwork,
    check_missing_nodes,
    check_path,
    project_roads,
    read_osm_roads,
    roads_in_bbox,
)
from priorkit.sources.overpass import merged_path

if TYPE_CHECKING:
    from priorkit.sources.logs import LogFrames
    from priorkit.sources.osm_cache import RoadCache

__all__ = [
    "log_bbox_lonlat",
    "roads_bbox_lonlat",
    "osm_roads_for_log",
    "projected_roads",
    "open_extract",
    "open_extracts",
    "choose_extract",
    "points_bbox_lonlat",
    "degree_box",
    "windows_surely_inside",
    "Extract",
    "OsmCoverageError",
    "OSM_NOT_FETCHED",
]

#: The reason recorded for the SD priors when the config names an Overpass endpoint that was not fetched.
OSM_NOT_FETCHED = "OSM not fetched (run priorkit fetch)"

#: Slack added around a log's windows (and the SD query's margin) when picking the roads near it, metres.
ROADS_PAD_M = 20.0

log = logging.getLogger(__name__)


class OsmCoverageError(OsmError):
    """No configured extract holds a log's windows, or several hold them with different roads."""


def _bbox(frames: "LogFrames", radius_m: float) -> tuple[float, float, float, float]:
    """(min_lon, min_lat, max_lon, max_lat) of the ego positions ± ``radius_m``, rounded outwards to 1e-5°."""
    r = radius_m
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


def log_bbox_lonlat(frames: "LogFrames", window: EgoWindow) -> tuple[float, float, float, float]:
    """(min_lon, min_lat, max_lon, max_lat) of every window of a log (ego positions ± half diagonal)."""
    return _bbox(frames, window.half_diagonal_m)


#: Metres per degree of latitude, at least (110,574 m at the equator, 111,694 m at the poles).
_M_PER_DEG_LAT = 110_574.0
#: How much larger than the grid distance a true distance may be, with room to spare: a projected CRS's
#: scale factor is within a few per cent of 1 wherever a log's CRS is used (UTM: 0.9996 to ~1.001).
_SCALE_SLACK = 1.5


def degree_boxes(frames: "LogFrames", radius_m: float) -> np.ndarray:
    """:func:`degree_box` of every frame on its own: [F, 4] (min_lon, min_lat, max_lon, max_lat)."""
    r = radius_m * _SCALE_SLACK
    lat, lon = np.asarray(frames.lat_deg, float), np.asarray(frames.lon_deg, float)
    dlat = r / _M_PER_DEG_LAT
    cos_min = np.maximum(np.cos(np.radians(np.minimum(89.0, np.abs(lat) + dlat))), 1e-3)
    dlon = r / (_M_PER_DEG_LAT * cos_min)
    return np.column_stack([lon - dlon, lat - dlat, lon + dlon, lat + dlat])


def degree_box(frames: "LogFrames", radius_m: float) -> tuple[float, float, float, float]:
    """A (min_lon, min_lat, max_lon, max_lat) box that surely holds every point within ``radius_m`` (grid
    metres) of an ego position, from the frames' own WGS84 positions: no inverse projection, so no pyproj
    transformer to build for a new CRS. It is larger than the exact box (by :data:`_SCALE_SLACK` and the
    degree's smallest length), which only ever adds road pieces or turns a quick check into the exact one.
    """
    r = radius_m * _SCALE_SLACK
    lat, lon = np.asarray(frames.lat_deg, float), np.asarray(frames.lon_deg, float)
    dlat = r / _M_PER_DEG_LAT
    lat_lo, lat_hi = float(lat.min()) - dlat, float(lat.max()) + dlat
    cos_min = max(math.cos(math.radians(min(89.0, max(abs(lat_lo), abs(lat_hi))))), 1e-3)
    dlon = r / (_M_PER_DEG_LAT * cos_min)
    return (float(lon.min()) - dlon, lat_lo, float(lon.max()) + dlon, lat_hi)


def roads_bbox_lonlat(frames: "LogFrames", window: EgoWindow, line_width_m: float) -> tuple[float, float, float, float]:
    """A box that holds the roads a log's SD priors can see: every window grown by the SD query's margin
    (half a line width and a pixel) and :data:`ROADS_PAD_M` (:func:`degree_box`)."""
    return degree_box(frames, _roads_radius_m(window, line_width_m))


def _roads_radius_m(window: EgoWindow, line_width_m: float) -> float:
    margin = line_width_m / 2.0 + window.resolution_m
    return math.hypot(window.half_length_m + margin, window.half_width_m + margin) + ROADS_PAD_M


def windows_surely_inside(bounds_lonlat: tuple[float, ...], frames: "LogFrames", window: EgoWindow) -> bool:
    """True where every window of the log certainly lies inside ``bounds_lonlat`` (a sufficient test from
    :func:`degree_box`; False means "check exactly", not "outside")."""
    return _contains(bounds_lonlat, degree_box(frames, window.half_diagonal_m))


def _contains(outer: tuple[float, ...], inner: tuple[float, ...]) -> bool:
    return outer[0] <= inner[0] and outer[1] <= inner[1] and inner[2] <= outer[2] and inner[3] <= outer[3]


def _meets(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


@dataclass(frozen=True)
class Extract:
    """One configured extract as a run reads it: its coverage, and either its roads or its road cache."""

    path: Path
    bounds_lonlat: tuple[float, float, float, float]
    bounds_source: str
    roads: OsmRoads | None = None  # read directly
    cache: "RoadCache | None" = None  # read through the tiled cache

    def roads_near(
        self, bbox_lonlat: tuple[float, float, float, float], boxes_lonlat: np.ndarray | None = None
    ) -> OsmRoads:
        """The way pieces whose box meets ``bbox_lonlat``, in the extract's order, with its counts. From
        the cache, only the tiles that ``boxes_lonlat`` [F, 4] (each window's box, inside ``bbox_lonlat``)
        touch are loaded where given: a long drive loads its corridor, not its bounding rectangle."""
        if self.cache is not None:
            from priorkit.sources.osm_cache import tiles_of_boxes

            tiles = tiles_of_boxes(boxes_lonlat) if boxes_lonlat is not None else None
            return roads_in_bbox(self.cache.roads(bbox_lonlat, tiles), bbox_lonlat)
        assert self.roads is not None
        return roads_in_bbox(self.roads, bbox_lonlat)

    def summary(self) -> OsmRoads:
        """The extract's coverage and counts, without its roads (for checks and descriptions)."""
        if self.cache is not None:
            return self.cache.roads(None)
        assert self.roads is not None
        return self.roads


def _use_cache(path: Path, sd: SdConfig) -> bool:
    if sd.osm_cache == "never":
        return False
    return sd.osm_cache == "always" or path.stat().st_size >= OSM_CACHE_AUTO_BYTES


def open_extract(path: Path, sd: SdConfig, cache_dir: Path) -> Extract:
    """Open one extract (parsed or its cache built once per process; see the module docstring).

    Raises:
        OsmError: the extract is missing, empty or unreadable, or has more holes than ``[sd]
            max_missing_node_fraction`` allows.
    """
    path = Path(path)
    check_path(path)
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns, _use_cache(path, sd), str(Path(cache_dir).resolve()))
    extract = _OPENED.get(key)
    if extract is None:
        extract = _open(path, sd, cache_dir)
        if len(_OPENED) >= 16:
            _OPENED.pop(next(iter(_OPENED)))
        _OPENED[key] = extract
    check_missing_nodes(extract.summary(), sd.max_missing_node_fraction)
    return extract


_OPENED: dict[tuple[object, ...], Extract] = {}


def _open(path: Path, sd: SdConfig, cache_dir: Path) -> Extract:
    if _use_cache(path, sd):
        from priorkit.sources.osm_cache import ensure_road_cache

        cache = ensure_road_cache(path, cache_dir)
        extract = Extract(path, cache.bounds_lonlat, cache.meta["bounds_source"], cache=cache)
    else:
        roads = read_osm_roads(path, 1.0)  # the caller checks the holes against the configured limit
        extract = Extract(path, roads.bounds_lonlat, roads.bounds_source, roads=roads)
    return extract


def open_extracts(config: RunConfig) -> list[Extract]:
    """Every configured extract, opened (the run's up-front check; builds missing road caches)."""
    sd = config.sd
    if sd is None or sd.osm is None:
        return []
    return [open_extract(p, sd, config.cache.dir) for p in sd.osm]


def _describe_bounds(extract: Extract) -> str:
    return f"{extract.path.name} (bounds {[round(b, 5) for b in extract.bounds_lonlat]}, from its {extract.bounds_source})"


def _same_roads(a: OsmRoads, b: OsmRoads) -> bool:
    return (
        np.array_equal(a.way_id, b.way_id)
        and np.array_equal(a.sd_class, b.sd_class)
        and np.array_equal(a.offsets, b.offsets)
        and np.array_equal(a.lonlat, b.lonlat)
    )


def points_bbox_lonlat(crs: LogCRS, xy_m: np.ndarray, pad_m: float) -> tuple[float, float, float, float]:
    """The (min_lon, min_lat, max_lon, max_lat) box of points [K, 2] (metres in ``crs``) grown by ``pad_m``."""
    lo, hi = xy_m.min(axis=0) - pad_m, xy_m.max(axis=0) + pad_m
    lon, lat = crs.to_lonlat(np.array([lo[0], hi[0], lo[0], hi[0]]), np.array([lo[1], lo[1], hi[1], hi[1]]))
    return (float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max()))


def choose_extract(
    config: RunConfig, frames: "LogFrames", near: tuple[float, float, float, float] | None = None
) -> tuple[Extract, OsmRoads]:
    """The extract a log uses and its roads near the log, or in ``near`` where given (a lon/lat box; see
    the module docstring).

    Raises:
        OsmCoverageError: with several extracts, none holds all the log's windows, or several do with
            different roads near the log; the message names the log, its box and the extracts.
        OsmError: an extract cannot be read.
    """
    sd = config.sd
    assert sd is not None and sd.osm is not None
    boxes = None
    if near is None:
        near = roads_bbox_lonlat(frames, config.window, sd.line_width_m)
        boxes = degree_boxes(frames, _roads_radius_m(config.window, sd.line_width_m))
    extracts = [open_extract(p, sd, config.cache.dir) for p in sd.osm]
    if len(extracts) == 1:
        return extracts[0], extracts[0].roads_near(near, boxes)
    box = None

    def holds(e: Extract) -> bool:
        nonlocal box
        if windows_surely_inside(e.bounds_lonlat, frames, config.window):
            return True
        box = box or log_bbox_lonlat(frames, config.window)
        return _contains(e.bounds_lonlat, box)

    covering = [e for e in extracts if holds(e)]
    box = box or log_bbox_lonlat(frames, config.window)
    listed = "; ".join(_describe_bounds(e) for e in extracts)
    if not covering:
        partial = [e.path.name for e in extracts if _meets(e.bounds_lonlat, box)]
        where = (
            f"it reaches past the edge of {', '.join(partial)}" if partial else "it lies outside all of them"
        )
        raise OsmCoverageError(
            f"log {frames.log_id}: no [sd] osm extract holds all its windows (box {list(box)}): {where}. "
            f"Extracts: {listed}. Add an extract that covers the log (osmium extract -b), or merge the ones "
            "it spans (osmium merge)"
        )
    chosen = covering[0]
    roads = chosen.roads_near(near, boxes)
    for other in covering[1:]:
        if not _same_roads(roads, other.roads_near(near, boxes)):
            raise OsmCoverageError(
                f"log {frames.log_id}: [sd] osm extracts {chosen.path.name} and {other.path.name} both hold all "
                f"its windows (box {list(box)}) but their roads there differ (another date or filter?); list only "
                "one of them, or make the extracts not overlap"
            )
    return chosen, roads


def osm_roads_for_log(
    config: RunConfig, frames: "LogFrames", near: tuple[float, float, float, float] | None = None
) -> tuple[OsmRoads | None, str | None]:
    """A log's OSM roads near its windows (the extract parsed or cached once per process), or None with
    the reason SD is absent. ``config.sd`` must be set (the SD priors are configured).

    The roads hold only the pieces near the log (:func:`roads_bbox_lonlat`), or those in ``near`` (a
    lon/lat box) where given; their ``bounds_lonlat`` and counts are the whole extract's.

    Raises:
        InputError: the configured extract is missing or malformed, or has more holes than ``[sd]
            max_missing_node_fraction`` allows; OsmCoverageError (see :func:`choose_extract`).
    """
    sd = config.sd
    if sd is None:
        raise ValueError("osm_roads_for_log needs a config with an [sd] section")
    if sd.osm is not None:
        return choose_extract(config, frames, near)[1], None
    path = merged_path(sd.overpass, log_bbox_lonlat(frames, config.window), config.cache.dir, sd.overpass_tile_deg)
    if not path.exists():
        log.warning("log %s: %s has not been fetched from %s; run `priorkit fetch`", frames.log_id, path.name, sd.overpass)
        return None, OSM_NOT_FETCHED
    roads = read_osm_roads(path, sd.max_missing_node_fraction)
    return roads_in_bbox(roads, near if near is not None else roads_bbox_lonlat(frames, config.window, sd.line_width_m)), None


_PROJECTED: dict[tuple[int, LogCRS], tuple[OsmRoads, RoadNetwork]] = {}


def projected_roads(roads: OsmRoads, crs: LogCRS) -> RoadNetwork:
    """``project_roads`` cached per (roads object, CRS), so callers asking twice for one log share it.

    The entry holds the roads themselves, so their id cannot be reused by another while cached.
    """
    key = (id(roads), crs)
    hit = _PROJECTED.get(key)
    if hit is None or hit[0] is not roads:
        if len(_PROJECTED) >= 2:
            _PROJECTED.pop(next(iter(_PROJECTED)))
        hit = _PROJECTED[key] = (roads, project_roads(roads, crs))
    return hit[1]
