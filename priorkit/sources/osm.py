"""OpenStreetMap roads: read an extract once (pyosmium), project and index the part a log needs.

:func:`read_osm_roads` parses the highway ways of a ``.osm.pbf`` / ``.osm`` / ``.osm.bz2`` file into WGS84
arrays (coordinates + offsets, the GeoArrow layout) with their SD class; :class:`RoadScan` is the one
definition of how a streamed way becomes pieces, classes and missing-node counts, shared with the tiled
cache (:mod:`priorkit.sources.osm_cache`). :func:`roads_in_bbox` keeps the pieces near a log, whole and in
order. :func:`project_roads` moves them into a log's metric CRS and builds a :class:`RoadNetwork`: a
segment table and a shapely STRtree over short chunks of consecutive segments, so a frame's work is one
index query and a clip.

Road ways whose nodes the file lacks are counted (:attr:`OsmRoads.missing_node_refs`) and reported with a
WARNING. A missing run at a way's end is what an extract cut without complete ways leaves at its edge
(the road ends short there); a missing run between located nodes, or a way with no located node, is a
hole no cut makes. :func:`read_osm_roads` refuses an extract whose holes exceed
``[sd] max_missing_node_fraction`` of its road way-node references: its roads would be broken into
pieces everywhere, not just at the edge.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import osmium
import osmium.version
import shapely

from priorkit.config import DEFAULT_MAX_MISSING_NODE_FRACTION
from priorkit.errors import OsmError
from priorkit.geometry.polylines import segments_of
from priorkit.geometry.projection import LogCRS
from priorkit.schemas import SD_CLASS_NAMES, osm_highway_class

__all__ = [
    "OsmRoads", "RoadNetwork", "RoadScan", "read_osm_roads", "check_missing_nodes", "project_roads", "roads_in_bbox",
    "select_pieces", "piece_bounds", "road_ways", "header_box", "check_path", "OSM_ATTRIBUTION",
]

log = logging.getLogger(__name__)

OSM_ATTRIBUTION = "Map data © OpenStreetMap contributors, ODbL 1.0"

#: Segments per indexed chunk: short enough that a query returns little beyond the window.
CHUNK_SEGMENTS = 16

_SUFFIXES = (".osm.pbf", ".pbf", ".osm", ".osm.bz2", ".osm.gz", ".osm.xml")


@dataclass(frozen=True)
class OsmRoads:
    """The road ways of one OSM extract, in WGS84.

    ``lonlat``: [V, 2] float64 degrees (lon, lat); ``offsets``: [N + 1] int64 (way piece i is
    ``lonlat[offsets[i]:offsets[i+1]]``, >= 2 vertices); ``sd_class``: [N] int8; ``way_id``: [N] int64 (a
    way split at nodes without a location gives several pieces with one id). ``bounds_lonlat``: the
    extract's coverage (min_lon, min_lat, max_lon, max_lat), from the file header, else from its nodes
    (``bounds_source`` says which). ``skipped_short``: way pieces with under two located nodes, skipped;
    ``dropped``: ways dropped as not roads on the ground; ``split_missing``: road ways with at least one
    node reference the file has no location for (they are split there or end short).

    Node references of the road ways: ``way_node_refs`` in all, ``missing_node_refs`` without a location
    (``missing_nodes`` distinct node ids), of which ``hole_node_refs`` are holes (between located nodes of
    a way, or in a way with no located node); the rest are at a way's end, as a cut without complete ways
    leaves them.

    ``extract_ways``: the way pieces of the whole extract where these arrays hold only part of it (the
    roads near a log, :func:`roads_in_bbox`, or the tiles a log loads from the cache); None: all of them.
    """

    path: Path
    lonlat: np.ndarray
    offsets: np.ndarray
    sd_class: np.ndarray
    way_id: np.ndarray
    bounds_lonlat: tuple[float, float, float, float]
    bounds_source: str
    skipped_short: int
    dropped: int
    split_missing: int
    way_node_refs: int = 0
    missing_node_refs: int = 0
    missing_nodes: int = 0
    hole_node_refs: int = 0
    extract_ways: int | None = None

    @property
    def hole_fraction(self) -> float:
        """Holes per road way-node reference (0 for an extract without road ways)."""
        return self.hole_node_refs / self.way_node_refs if self.way_node_refs else 0.0

    @property
    def count(self) -> int:
        """Number of way pieces N."""
        return int(self.sd_class.shape[0])

    def class_counts(self) -> dict[str, int]:
        """Way pieces per SD class name."""
        counts = np.bincount(self.sd_class.astype(np.int64), minlength=len(SD_CLASS_NAMES))
        return {name: int(c) for name, c in zip(SD_CLASS_NAMES, counts)}

    def describe(self) -> dict[str, object]:
        """JSON-able description for shard metadata."""
        return {
            "kind": "osm-file",
            "file": self.path.name,
            "ways": self.count if self.extract_ways is None else self.extract_ways,
            "bounds_lonlat": list(self.bounds_lonlat),
            "bounds_source": self.bounds_source,
            "skipped_short": self.skipped_short,
            "dropped_not_roads": self.dropped,
            "ways_missing_nodes": self.split_missing,
            "way_node_refs": self.way_node_refs,
            "missing_node_refs": self.missing_node_refs,
            "missing_nodes": self.missing_nodes,
            "hole_node_refs": self.hole_node_refs,
            "reader": f"pyosmium {osmium.version.pyosmium_release}",
            "attribution": [OSM_ATTRIBUTION],
        }


def piece_bounds(roads: OsmRoads) -> np.ndarray:
    """[N, 4] (min_lon, min_lat, max_lon, max_lat) of every way piece (computed once per extract object)."""
    cached = _PIECE_BOUNDS.get(id(roads))
    if cached is not None and cached[0] is roads:
        return cached[1]
    if roads.count:
        starts = roads.offsets[:-1]
        lo = np.minimum.reduceat(roads.lonlat, starts, axis=0)
        hi = np.maximum.reduceat(roads.lonlat, starts, axis=0)
        bounds = np.column_stack([lo, hi])
    else:
        bounds = np.zeros((0, 4))
    if len(_PIECE_BOUNDS) >= 4:
        _PIECE_BOUNDS.pop(next(iter(_PIECE_BOUNDS)))
    _PIECE_BOUNDS[id(roads)] = (roads, bounds)
    return bounds


_PIECE_BOUNDS: dict[int, tuple[OsmRoads, np.ndarray]] = {}


def roads_in_bbox(roads: OsmRoads, bbox_lonlat: tuple[float, float, float, float]) -> OsmRoads:
    """The way pieces whose bounding box meets ``bbox_lonlat`` (min_lon, min_lat, max_lon, max_lat), whole
    and in their order; the extract's coverage and counts are kept (``extract_ways`` says how many pieces
    the extract holds).

    A segment that meets a window lies in a piece whose box meets any box holding the window, so a log's
    SD priors from the roads in its (padded) box are those from all of the extract's roads.
    """
    b = piece_bounds(roads)
    min_lon, min_lat, max_lon, max_lat = bbox_lonlat
    keep = (b[:, 0] <= max_lon) & (b[:, 2] >= min_lon) & (b[:, 1] <= max_lat) & (b[:, 3] >= min_lat)
    return select_pieces(roads, np.flatnonzero(keep))


def select_pieces(roads: OsmRoads, pieces: np.ndarray) -> OsmRoads:
    """The way pieces ``pieces`` [K] (ascending indices) of ``roads``, as an extract of their own."""
    pieces = np.asarray(pieces, dtype=np.int64)
    starts, stops = roads.offsets[pieces], roads.offsets[pieces + 1]
    counts = stops - starts
    total = int(counts.sum())
    idx = np.repeat(starts - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) + np.arange(total, dtype=np.int64)
    return dataclasses.replace(
        roads,
        lonlat=roads.lonlat[idx] if total else np.zeros((0, 2)),
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        sd_class=roads.sd_class[pieces],
        way_id=roads.way_id[pieces],
        extract_ways=roads.count if roads.extract_ways is None else roads.extract_ways,
    )


def check_path(path: Path) -> None:
    if not path.exists():
        raise OsmError(
            f"OSM extract {path} does not exist; check [sd] osm in the config, or use overpass = \"URL\" "
            "and run `priorkit fetch`"
        )
    if not path.is_file():
        raise OsmError(f"OSM extract {path} is not a file")
    if not any(path.name.endswith(s) for s in _SUFFIXES):
        raise OsmError(f"OSM extract {path} must end in one of {', '.join(_SUFFIXES)}")
    if path.stat().st_size == 0:
        raise OsmError(f"OSM extract {path} is empty; re-download or re-export it")


def header_box(path: Path) -> tuple[float, float, float, float] | None:
    reader = osmium.io.Reader(str(path), osmium.osm.osm_entity_bits.NOTHING)
    try:
        box = reader.header().box()
    finally:
        reader.close()
    if not box.valid():
        return None
    return (box.bottom_left.lon, box.bottom_left.lat, box.top_right.lon, box.top_right.lat)


@functools.lru_cache(maxsize=4)
def _read_cached(path_str: str, size: int, mtime_ns: int) -> OsmRoads:
    return _read(Path(path_str))


def read_osm_roads(path: str | Path, max_missing_node_fraction: float = DEFAULT_MAX_MISSING_NODE_FRACTION) -> OsmRoads:
    """Parse the road ways of an OSM extract (cached per file identity within a process).

    Only ways with a ``highway`` tag are read; those that are not roads on the ground are dropped (see
    ``schemas/classes.json``). A way whose nodes lack locations is split at them; pieces with under two
    points are skipped and counted. Missing nodes are reported once per file with a WARNING.

    Args:
        max_missing_node_fraction: the most holes (missing node references between located nodes of a
            way, or in a way with none) per road way-node reference accepted (``[sd]
            max_missing_node_fraction``); checked on every call, the parse is cached.

    Raises:
        OsmError: the file is missing, empty, truncated or not an OSM file, or it has more holes than
            ``max_missing_node_fraction`` allows.
    """
    path = Path(path)
    check_path(path)
    st = path.stat()
    roads = _read_cached(str(path.resolve()), st.st_size, st.st_mtime_ns)
    check_missing_nodes(roads, max_missing_node_fraction)
    return roads


def check_missing_nodes(roads: OsmRoads, max_missing_node_fraction: float = DEFAULT_MAX_MISSING_NODE_FRACTION) -> None:
    """Refuse an extract whose road ways have more holes than ``max_missing_node_fraction`` of their node
    references allows (see :class:`OsmRoads`).

    Raises:
        OsmError: naming the file and the counts, saying the extract looks broken and how to re-export it.
    """
    if roads.hole_fraction <= max_missing_node_fraction:
        return
    raise OsmError(
        f"OSM extract {roads.path} looks broken: {roads.hole_node_refs:,} of the {roads.way_node_refs:,} node "
        f"references of its road ways ({roads.hole_fraction:.1%}) are holes, nodes inside a way that the file "
        f"does not hold ({roads.split_missing:,} road ways lack nodes), above [sd] max_missing_node_fraction = "
        f"{max_missing_node_fraction:g}: its roads would be cut into pieces throughout. This is usually an "
        "extract cut without complete ways, or a filter that kept ways but dropped their nodes: re-export it "
        "with complete ways (osmium extract --strategy complete_ways, osmconvert --complete-ways, Overpass "
        "`(._;>;); out;`), or raise max_missing_node_fraction to accept it"
    )


class RoadScan:
    """The road ways of an extract as pyosmium streams them: split into pieces, classified, counted.

    One definition for the direct read (:func:`read_osm_roads`) and the tiled cache
    (:mod:`priorkit.sources.osm_cache`), so both keep the same pieces, classes and missing-node counts.
    :meth:`add_way` takes one pyosmium way (with node locations) and calls ``emit(cls, way_id, lon, lat)``
    for each of its pieces (lists of >= 2 located points, in the way's order).
    """

    def __init__(self) -> None:
        self.skipped = self.dropped = self.split = 0
        self.refs = self.missing_refs = self.holes = self.road_ways = 0
        self.missing_ids: set[int] = set()

    def add_way(self, way: "osmium.osm.Way", emit: "Callable[[int, int, list[float], list[float]], None]") -> None:
        """Split one ``highway`` way at its nodes without a location and emit its pieces."""
        tags = way.tags
        cls = osm_highway_class(tags.get("highway", ""), {"area": tags.get("area", "")})
        if cls is None:
            self.dropped += 1
            return
        self.road_ways += 1
        lon: list[float] = []
        lat: list[float] = []
        emitted, skipped_before = 0, self.skipped
        missing = False
        located = False  # a located node seen in this way
        gap = 0  # missing references since the last located one
        for node in way.nodes:
            self.refs += 1
            loc = node.location
            if loc.valid():
                lon.append(loc.lon)
                lat.append(loc.lat)
                self.holes += gap if located else 0  # a gap between located nodes is a hole; a leading one is a cut end
                located, gap = True, 0
                continue
            missing = True
            self.missing_refs += 1
            gap += 1
            self.missing_ids.add(node.ref)
            emitted += self._close_run(lon, lat, cls, way.id, emit)
            lon, lat = [], []
        emitted += self._close_run(lon, lat, cls, way.id, emit)
        self.holes += 0 if located else gap  # a way with no located node at all is lost, not cut
        self.split += missing
        if not emitted and self.skipped == skipped_before:
            self.skipped += 1  # a way with no located node at all

    def _close_run(self, lon: list[float], lat: list[float], cls: int, way_id: int, emit: "Callable[..., None]") -> int:
        """End a run of located nodes: emit it as a piece if it has >= 2 points, else count it skipped."""
        if len(lon) >= 2:
            emit(cls, way_id, lon, lat)
            return 1
        if len(lon) == 1:
            self.skipped += 1
        return 0

    def log_summary(self, path: Path, pieces: int) -> None:
        """The INFO line and, where nodes are missing, the WARNING of a finished scan."""
        log.info(
            "read %d road ways from %s (%d dropped as not roads, %d pieces skipped as too short, %d split at "
            "nodes without location)", pieces, path.name, self.dropped, self.skipped, self.split,
        )
        if self.missing_refs:
            log.warning(
                "OSM extract %s: %d of %d road ways reference %d node(s) the file does not hold (%d of %d node "
                "references, %.2f%%: %d at a way's end, %d holes inside ways); those roads end short or are split there%s",
                path.name, self.split, self.road_ways, len(self.missing_ids),
                self.missing_refs, self.refs, 100.0 * self.missing_refs / self.refs, self.missing_refs - self.holes,
                self.holes,
                "; the extract looks cut without complete ways (osmium extract --strategy complete_ways)"
                if not self.holes else "",
            )


def road_ways(path: Path, locations: str = "flex_mem") -> "osmium.FileProcessor":
    """pyosmium's stream of the ``highway`` ways of an extract, with node locations (``locations``: the
    node-location index, e.g. ``"sparse_file_array,/tmp/idx"`` for an extract larger than memory)."""
    return (
        osmium.FileProcessor(str(path))
        .with_locations(locations)
        .with_filter(osmium.filter.EntityFilter(osmium.osm.WAY))
        .with_filter(osmium.filter.KeyFilter("highway"))
    )


def unreadable(path: Path, exc: BaseException) -> OsmError:
    """The error for an extract libosmium cannot read."""
    return OsmError(f"OSM extract {path} cannot be read ({exc}); it may be truncated or not an OSM file: re-download it")


def _read(path: Path) -> OsmRoads:
    lon: list[float] = []
    lat: list[float] = []
    counts: list[int] = []
    classes: list[int] = []
    way_ids: list[int] = []

    def emit(cls: int, way_id: int, plon: list[float], plat: list[float]) -> None:
        lon.extend(plon)
        lat.extend(plat)
        counts.append(len(plon))
        classes.append(cls)
        way_ids.append(way_id)

    scan = RoadScan()
    try:
        box = header_box(path)
        for way in road_ways(path):
            scan.add_way(way, emit)
    except Exception as exc:  # libosmium's errors (RuntimeError, InvalidLocationError, ...): a bad file
        raise unreadable(path, exc) from None
    lonlat = np.column_stack([np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)]) if lon else np.zeros((0, 2))
    offsets = np.concatenate([[0], np.cumsum(np.asarray(counts, dtype=np.int64))]).astype(np.int64)
    if box is not None:
        bounds, source = box, "header"
    elif lonlat.shape[0]:
        bounds = (float(lonlat[:, 0].min()), float(lonlat[:, 1].min()), float(lonlat[:, 0].max()), float(lonlat[:, 1].max()))
        source = "nodes"
    else:
        raise OsmError(f"OSM extract {path} holds no road ways and no bounding box; check that it is the right file")
    roads = OsmRoads(
        path=path,
        lonlat=lonlat,
        offsets=offsets,
        sd_class=np.asarray(classes, dtype=np.int8),
        way_id=np.asarray(way_ids, dtype=np.int64),
        bounds_lonlat=bounds,
        bounds_source=source,
        skipped_short=scan.skipped,
        dropped=scan.dropped,
        split_missing=scan.split,
        way_node_refs=scan.refs,
        missing_node_refs=scan.missing_refs,
        missing_nodes=len(scan.missing_ids),
        hole_node_refs=scan.holes,
    )
    scan.log_summary(path, roads.count)
    return roads


@dataclass(frozen=True)
class RoadNetwork:
    """Road ways in one log's metric CRS, indexed for window queries.

    ``coords``: [V, 2] float64 metres; ``offsets``: [N + 1]; ``sd_class``: [N] int8. The segment table
    (``seg_start`` [S] coordinate index of each segment's first vertex, ``seg_parent`` [S] its way piece,
    ``seg_class`` [S] int8) is cut
    into chunks of up to :data:`CHUNK_SEGMENTS` consecutive segments of one way; ``chunk_start`` /
    ``chunk_stop`` [C] are their segment ranges and ``tree`` indexes their bounding boxes.
    ``bounds_lonlat`` is the extract's coverage.
    """

    coords: np.ndarray
    offsets: np.ndarray
    sd_class: np.ndarray
    seg_start: np.ndarray
    seg_parent: np.ndarray
    seg_class: np.ndarray
    chunk_start: np.ndarray
    chunk_stop: np.ndarray
    tree: shapely.STRtree
    bounds_lonlat: tuple[float, float, float, float]

    def query_windows(self, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Chunks whose bounding box meets each window (a quadrilateral), in one bulk query.

        Args:
            corners: [F, 4, 2] window corners, metres in the log CRS (any winding).

        Returns:
            ``frame_offsets`` [F + 1] and ``chunks`` [K]: the chunks of window f are
            ``chunks[frame_offsets[f]:frame_offsets[f+1]]``, ascending.
        """
        pairs = self.tree.query(shapely.polygons(np.asarray(corners, dtype=np.float64)), predicate="intersects")
        order = np.lexsort((pairs[1], pairs[0]))
        frame, chunk = pairs[0][order], pairs[1][order]
        frame_offsets = np.searchsorted(frame, np.arange(corners.shape[0] + 1)).astype(np.int64)
        return frame_offsets, chunk.astype(np.int64)

    def segments_of_chunks(self, chunks: np.ndarray) -> np.ndarray:
        """Segment indices [S'] of the given chunks (ascending chunks give ascending segments)."""
        start = self.chunk_start[chunks]
        lengths = self.chunk_stop[chunks] - start
        total = int(lengths.sum())
        if total == 0:
            return np.zeros(0, dtype=np.int64)
        shift = np.repeat(start - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
        return shift + np.arange(total, dtype=np.int64)


def project_roads(roads: OsmRoads, crs: LogCRS) -> RoadNetwork:
    """Project an extract's roads into a log's CRS once and index them (chunked segments in an STRtree)."""
    if roads.count:
        x, y = crs.to_metric(roads.lonlat[:, 0], roads.lonlat[:, 1])
        coords = np.column_stack([x, y])
    else:
        coords = np.zeros((0, 2))
    seg_start, seg_parent = segments_of(roads.offsets)
    seg_class = roads.sd_class[seg_parent] if seg_parent.size else np.zeros(0, np.int8)
    # Chunks: runs of CHUNK_SEGMENTS consecutive segments within one way.
    if seg_start.size:
        first_of_way = np.concatenate([[True], seg_parent[1:] != seg_parent[:-1]])
        way_rank_start = np.flatnonzero(first_of_way)
        rank = np.arange(seg_start.size) - np.repeat(way_rank_start, np.diff(np.append(way_rank_start, seg_start.size)))
        chunk_begin = first_of_way | (rank % CHUNK_SEGMENTS == 0)
        chunk_start = np.flatnonzero(chunk_begin).astype(np.int64)
        chunk_stop = np.append(chunk_start[1:], seg_start.size).astype(np.int64)
        p0, p1 = coords[seg_start], coords[seg_start + 1]
        lo = np.minimum(p0, p1)
        hi = np.maximum(p0, p1)
        cmin = np.minimum.reduceat(lo, chunk_start, axis=0)
        cmax = np.maximum.reduceat(hi, chunk_start, axis=0)
        boxes = shapely.box(cmin[:, 0], cmin[:, 1], cmax[:, 0], cmax[:, 1])
    else:
        chunk_start = chunk_stop = np.zeros(0, dtype=np.int64)
        boxes = np.array([], dtype=object)
    return RoadNetwork(
        coords=coords,
        offsets=roads.offsets,
        sd_class=roads.sd_class,
        seg_start=seg_start,
        seg_parent=seg_parent,
        seg_class=np.asarray(seg_class, dtype=np.int8),
        chunk_start=chunk_start,
        chunk_stop=chunk_stop,
        tree=shapely.STRtree(boxes),
        bounds_lonlat=roads.bounds_lonlat,
    )
