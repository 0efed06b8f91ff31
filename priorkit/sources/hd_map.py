"""A dataset's HD map in a log's metric CRS, indexed once: :class:`HdMap` and :func:`load_hd_map`.

An :class:`HdMap` holds the map elements that the HD prior and the ground truth are cut from, as
polyline sets (coordinates + offsets, the GeoArrow layout) in the log's CRS:

- ``dividers`` (class 0), ``ped_crossings`` (class 1, closed rings), ``boundaries`` (class 2, the outline
  rings of the merged road polygons): together in one :class:`IndexedPolylines` (``elements``) with a
  segment table and an STRtree over chunks of consecutive segments, built once;
- ``lane_centrelines`` with ``lane_two_way`` (can the lane be driven both ways?) for the ``lanes`` frame
  source;
- ``road_coords`` / ``road_offsets``: road centrelines (the line between opposing directions of traffic,
  or the middle of a one-way road) for ``priorkit align``, built on first use;
- ``coverage``: where the map is valid (its drivable area, grown by :data:`COVERAGE_MARGIN_M`); a frame
  whose ego lies outside has no HD prior and no ground truth.

The dataset readers (:mod:`priorkit.sources.av2_map`, :mod:`priorkit.sources.nuscenes`) build it with
:meth:`HdMap.from_layers`; :func:`load_hd_map` picks the reader from a log's frames.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import shapely

from priorkit.geometry.polylines import ClippedPieces, clip_segments_to_box, segments_of
from priorkit.geometry.projection import LogCRS
from priorkit.schemas import ELEMENT_CLASS_NAMES, ElementClass

if TYPE_CHECKING:
    from priorkit.config import HdConfig
    from priorkit.sources.logs import LogFrames

__all__ = [
    "HdMap",
    "IndexedPolylines",
    "StaticLines",
    "load_hd_map",
    "polylines_from_list",
    "rings_of",
    "COVERAGE_MARGIN_M",
    "CHUNK_SEGMENTS",
]

#: The map is valid this far (metres) beyond its drivable area: farther, a frame is "outside HD map".
COVERAGE_MARGIN_M = 5.0

#: Segments per indexed chunk (as in the OSM road network): a window query returns little beyond it.
CHUNK_SEGMENTS = 8

_RING_JOIN_TOL_M = 1e-6


def polylines_from_list(lines: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Pack a list of [n_i, 2] arrays into (coords [V, 2] float64, offsets [N + 1] int64)."""
    if not lines:
        return np.zeros((0, 2)), np.zeros(1, dtype=np.int64)
    counts = np.array([len(a) for a in lines], dtype=np.int64)
    coords = np.concatenate([np.asarray(a, dtype=np.float64).reshape(-1, 2) for a in lines])
    return coords, np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


def rings_of(geom: Any) -> list[np.ndarray]:
    """The boundary rings (exterior then holes) of every polygon of a (multi)polygon, as [n, 2] closed arrays."""
    rings: list[np.ndarray] = []
    for poly in shapely.get_parts(geom):
        if poly.geom_type != "Polygon" or poly.is_empty:
            continue
        rings.append(shapely.get_coordinates(poly.exterior))
        rings.extend(shapely.get_coordinates(r) for r in poly.interiors)
    return rings


@dataclass(frozen=True, eq=False)
class IndexedPolylines:
    """A classed polyline set with a segment table and an STRtree over chunks of consecutive segments.

    ``coords`` [V, 2] float64 log-CRS metres, ``offsets`` [N + 1] int64, ``classes`` [N] int8,
    ``closed`` [N] bool (a closed ring: its last vertex repeats the first). ``seg_start`` / ``seg_parent``
    [S]: each segment's first vertex and polyline; ``chunk_start`` / ``chunk_stop`` [C]: segment ranges of
    the chunks that ``tree`` indexes.
    """

    coords: np.ndarray
    offsets: np.ndarray
    classes: np.ndarray
    closed: np.ndarray
    seg_start: np.ndarray
    seg_parent: np.ndarray
    chunk_start: np.ndarray
    chunk_stop: np.ndarray
    tree: shapely.STRtree
    seg_class: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int8))
    seg_ring_start: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, bool))
    _last: list = dataclasses.field(default_factory=lambda: [None], repr=False, compare=False)

    @classmethod
    def build(cls, coords: np.ndarray, offsets: np.ndarray, classes: np.ndarray, closed: np.ndarray) -> "IndexedPolylines":
        """Index a polyline set (done once per map)."""
        coords = np.asarray(coords, dtype=np.float64).reshape(-1, 2)
        offsets = np.asarray(offsets, dtype=np.int64)
        seg_start, seg_parent = segments_of(offsets)
        if seg_start.size:
            first = np.concatenate([[True], seg_parent[1:] != seg_parent[:-1]])
            first_idx = np.flatnonzero(first)
            rank = np.arange(seg_start.size) - np.repeat(first_idx, np.diff(np.append(first_idx, seg_start.size)))
            chunk_start = np.flatnonzero(first | (rank % CHUNK_SEGMENTS == 0)).astype(np.int64)
            chunk_stop = np.append(chunk_start[1:], seg_start.size).astype(np.int64)
            p0, p1 = coords[seg_start], coords[seg_start + 1]
            lo = np.minimum.reduceat(np.minimum(p0, p1), chunk_start, axis=0)
            hi = np.maximum.reduceat(np.maximum(p0, p1), chunk_start, axis=0)
            boxes = shapely.box(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1])
        else:
            chunk_start = chunk_stop = np.zeros(0, dtype=np.int64)
            boxes = np.array([], dtype=object)
        classes = np.asarray(classes, dtype=np.int8)
        closed = np.asarray(closed, dtype=bool)
        return cls(
            coords=coords,
            offsets=offsets,
            classes=classes,
            closed=closed,
            seg_start=seg_start,
            seg_parent=seg_parent,
            chunk_start=chunk_start,
            chunk_stop=chunk_stop,
            tree=shapely.STRtree(boxes),
            seg_class=classes[seg_parent] if seg_parent.size else np.zeros(0, np.int8),
            seg_ring_start=(closed[seg_parent] & (seg_start == offsets[seg_parent])) if seg_parent.size else np.zeros(0, bool),
        )

    @property
    def count(self) -> int:
        """Number of polylines N."""
        return int(self.classes.shape[0])

    def segments_in_box(self, min_x: float, min_y: float, max_x: float, max_y: float) -> np.ndarray:
        """Indices [S'] (ascending) of the segments in chunks whose bounding box meets the box."""
        chunks = self.tree.query(shapely.box(min_x, min_y, max_x, max_y))
        if chunks.size == 0:
            return np.zeros(0, dtype=np.int64)
        chunks = np.sort(chunks)
        start = self.chunk_start[chunks]
        lengths = self.chunk_stop[chunks] - start
        shift = np.repeat(start - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
        return shift + np.arange(int(lengths.sum()), dtype=np.int64)

    def crop(
        self,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        half_x_m: float,
        half_y_m: float,
        classes: tuple[int, ...] | None = None,
        offset: tuple[float, float, float] | None = None,
    ) -> ClippedPieces:
        """The polylines seen from a pose, in its ego frame, clipped to ``|x| <= half_x, |y| <= half_y``.

        ``classes``: keep only these classes. ``offset`` = (dx, dy, dtheta): move the ego-frame lines by
        this rigid motion (``p' = R(dtheta) p + (dx, dy)``) before clipping. A closed ring whose start
        lies inside the box comes out as one piece, not two. Pieces' ``parent`` index this set.

        The last full crop is remembered, so the HD prior and the ground truth of one frame (same pose,
        unperturbed) share one clip.
        """
        key = (float(x_m), float(y_m), float(yaw_rad), float(half_x_m), float(half_y_m), offset)
        last = self._last[0]  # one (key, pieces) tuple, swapped atomically: safe with threads too
        if last is not None and last[0] == key:
            pieces = last[1]
        else:
            pieces = self._crop(x_m, y_m, yaw_rad, half_x_m, half_y_m, offset)
            self._last[0] = (key, pieces)
        if classes is None or pieces.count == 0:
            return pieces
        table = np.zeros(256, dtype=bool)
        table[np.asarray(classes, dtype=np.int64)] = True
        mask = table[self.classes[pieces.parent].astype(np.int64)]
        if mask.all():
            return pieces
        counts = np.diff(pieces.offsets)[mask]
        if counts.shape[0] == 0:
            return ClippedPieces.empty()
        vertex_mask = np.repeat(mask, np.diff(pieces.offsets))
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        return ClippedPieces(pieces.coords[vertex_mask], offsets, pieces.parent[mask])

    def _crop(
        self, x_m: float, y_m: float, yaw_rad: float, half_x_m: float, half_y_m: float, offset: tuple[float, float, float] | None
    ) -> ClippedPieces:
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        if offset is None:
            ex = abs(c) * half_x_m + abs(s) * half_y_m
            ey = abs(s) * half_x_m + abs(c) * half_y_m
            seg = self.segments_in_box(x_m - ex, y_m - ey, x_m + ex, y_m + ey)
        else:
            corners = np.array([[half_x_m, half_y_m], [half_x_m, -half_y_m], [-half_x_m, -half_y_m], [-half_x_m, half_y_m]])
            dx, dy, dth = offset
            co, so = math.cos(dth), math.sin(dth)
            q = corners - np.array([dx, dy])
            corners = np.column_stack([co * q[:, 0] + so * q[:, 1], -so * q[:, 0] + co * q[:, 1]])
            wx = x_m + c * corners[:, 0] - s * corners[:, 1]
            wy = y_m + s * corners[:, 0] + c * corners[:, 1]
            seg = self.segments_in_box(wx.min(), wy.min(), wx.max(), wy.max())
        if seg.size == 0:
            return ClippedPieces.empty()
        start = self.seg_start[seg]
        parent = self.seg_parent[seg]
        a = self._to_ego(self.coords[start], x_m, y_m, c, s, offset)
        b = self._to_ego(self.coords[start + 1], x_m, y_m, c, s, offset)
        pieces = clip_segments_to_box(a, b, start, parent, half_x_m, half_y_m)
        if pieces.count > 1:
            ring_start = self.seg_ring_start[seg]
            if ring_start.any():
                first = a[ring_start]
                if ((np.abs(first[:, 0]) < half_x_m) & (np.abs(first[:, 1]) < half_y_m)).any():
                    pieces = self._join_ring_ends(pieces, x_m, y_m, c, s, offset)
        return pieces

    @staticmethod
    def _to_ego(p: np.ndarray, x: float, y: float, c: float, s: float, offset: tuple[float, float, float] | None) -> np.ndarray:
        """World points [n, 2] to the ego frame (``R(yaw)^T (p - t)``), then the optional offset."""
        if offset is None:
            return (p - (x, y)) @ np.array([[c, -s], [s, c]])
        ox, oy, oth = offset
        co, so = math.cos(oth), math.sin(oth)
        # p' = R(oth) R(yaw)^T (p - t) + o
        rot = np.array([[co, -so], [so, co]]) @ np.array([[c, s], [-s, c]])
        return (p - (x, y)) @ rot.T + (ox, oy)

    def _join_ring_ends(self, pieces: ClippedPieces, x: float, y: float, c: float, s: float, offset: Any) -> ClippedPieces:
        """Join the last and first piece of a closed ring when they meet at the ring's start vertex."""
        par = pieces.parent
        k = par.shape[0]
        parents, first_idx = np.unique(par, return_index=True)
        _, last_rev = np.unique(par[::-1], return_index=True)
        last_idx = k - 1 - last_rev
        cand = (first_idx != last_idx) & self.closed[parents]
        if not cand.any():
            return pieces
        joins: dict[int, int] = {}
        for p, kf, kl in zip(parents[cand].tolist(), first_idx[cand].tolist(), last_idx[cand].tolist()):
            start = self._to_ego(self.coords[self.offsets[p]][None, :], x, y, c, s, offset)[0]
            head = pieces.coords[pieces.offsets[kf]]
            tail = pieces.coords[pieces.offsets[kl + 1] - 1]
            if np.abs(head - start).max() < _RING_JOIN_TOL_M and np.abs(tail - start).max() < _RING_JOIN_TOL_M:
                joins[kl] = kf
        if not joins:
            return pieces
        skip = set(joins.values())
        out_coords: list[np.ndarray] = []
        out_parent: list[int] = []
        for k in range(pieces.count):
            if k in skip:
                continue
            piece = pieces.coords[pieces.offsets[k] : pieces.offsets[k + 1]]
            if k in joins:
                kf = joins[k]
                piece = np.concatenate([piece, pieces.coords[pieces.offsets[kf] + 1 : pieces.offsets[kf + 1]]])
            out_coords.append(piece)
            out_parent.append(int(par[k]))
        coords, offsets = polylines_from_list(out_coords)
        return ClippedPieces(coords, offsets, np.asarray(out_parent, dtype=np.int64))


@dataclass(frozen=True)
class StaticLines:
    """A road-centreline source whose lines are already known."""

    lines: tuple

    def build(self) -> list[np.ndarray]:
        return list(self.lines)


@dataclass(frozen=True, eq=False)
class HdMap:
    """One dataset map in a log's metric CRS (Argoverse 2 log map archive or nuScenes map expansion).

    Polyline sets are (coords [V, 2] float64 log-CRS metres, offsets [N + 1] int64):

    - ``elements``: every ground-truth element, classes 0 divider, 1 ped_crossing, 2 boundary (the HD
      prior is its class-2 subset), indexed;
    - ``lane_coords`` / ``lane_offsets``: lane centrelines in the direction of travel; ``lane_two_way``
      [L] bool: the lane may also be driven the other way; ``lane_ids`` [L] object: the dataset's ids;
    - ``road_coords`` / ``road_offsets``: road centrelines (between opposing traffic, or the middle of a
      one-way road), for ``align``; computed on first use from ``road_source`` (an object with a
      ``build() -> list[[n, 2] arrays]`` method, picklable), since only ``align`` needs them.

    ``coverage``: a (prepared) shapely geometry in the log CRS where the map is valid. ``dataset``: "av2" or
    "nuscenes"; ``name``: the map's name (the archive's log id or the nuScenes location); ``log_id``: the
    log this map was loaded for (seeds the HD perturbation); ``attribution``: lines to carry into shards.
    """

    dataset: str
    name: str
    source_path: Path
    crs: LogCRS
    elements: IndexedPolylines
    lane_coords: np.ndarray
    lane_offsets: np.ndarray
    lane_two_way: np.ndarray
    lane_ids: np.ndarray
    road_source: Any
    coverage: Any
    attribution: tuple[str, ...]
    log_id: str = ""
    stats: dict[str, Any] = dataclasses.field(default_factory=dict)
    cut_points: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))

    @classmethod
    def from_layers(
        cls,
        *,
        dataset: str,
        name: str,
        source_path: Path,
        crs: LogCRS,
        dividers: list[np.ndarray],
        ped_crossings: list[np.ndarray],
        boundaries: list[np.ndarray],
        lanes: list[np.ndarray],
        lane_two_way: list[bool],
        lane_ids: list[Any],
        roads: Any,
        drivable: Any,
        attribution: tuple[str, ...],
        log_id: str = "",
        stats: dict[str, Any] | None = None,
        cut_points: np.ndarray | None = None,
    ) -> "HdMap":
        """Build and index a map from its layers (lists of [n, 2] log-CRS arrays; rings closed).

        ``drivable``: the map's drivable area (a shapely geometry); the coverage is it grown by
        :data:`COVERAGE_MARGIN_M`. ``cut_points``: [K, 2] where the map's lanes are cut by its crop (a lane
        whose successor or predecessor is not in the map ends or starts there).
        """
        layers = [
            (ElementClass.DIVIDER, dividers, False),
            (ElementClass.PED_CROSSING, ped_crossings, True),
            (ElementClass.BOUNDARY, boundaries, True),
        ]
        lines: list[np.ndarray] = []
        classes: list[int] = []
        closed: list[bool] = []
        for cls_id, items, is_ring in layers:
            for a in items:
                if len(a) < 2:
                    continue
                lines.append(a)
                classes.append(int(cls_id))
                closed.append(bool(is_ring and len(a) > 2 and np.array_equal(a[0], a[-1])))
        coords, offsets = polylines_from_list(lines)
        elements = IndexedPolylines.build(coords, offsets, np.asarray(classes, np.int8), np.asarray(closed, bool))
        lanes_keep = [i for i, a in enumerate(lanes) if len(a) >= 2]
        lane_coords, lane_offsets = polylines_from_list([lanes[i] for i in lanes_keep])
        road_source = roads if hasattr(roads, "build") else StaticLines(tuple(roads))
        coverage = shapely.buffer(drivable, COVERAGE_MARGIN_M) if drivable is not None else shapely.Polygon()
        shapely.prepare(coverage)
        counts = np.bincount(np.asarray(classes, np.int64), minlength=len(ELEMENT_CLASS_NAMES))
        all_stats = {
            "elements": {n: int(k) for n, k in zip(ELEMENT_CLASS_NAMES, counts)},
            "lanes": len(lanes_keep),
        }
        all_stats.update(stats or {})
        return cls(
            dataset=dataset,
            name=name,
            source_path=Path(source_path),
            crs=crs,
            elements=elements,
            lane_coords=lane_coords,
            lane_offsets=lane_offsets,
            lane_two_way=np.asarray([bool(lane_two_way[i]) for i in lanes_keep], dtype=bool),
            lane_ids=np.asarray([lane_ids[i] for i in lanes_keep], dtype=object),
            road_source=road_source,
            coverage=coverage,
            attribution=tuple(attribution),
            log_id=log_id,
            stats=all_stats,
            cut_points=np.zeros((0, 2)) if cut_points is None else np.asarray(cut_points, np.float64).reshape(-1, 2),
        )

    @functools.cached_property
    def _roads(self) -> tuple[np.ndarray, np.ndarray]:
        return polylines_from_list([np.asarray(a, dtype=np.float64) for a in self.road_source.build() if len(a) >= 2])

    @property
    def road_coords(self) -> np.ndarray:
        """Road-centreline vertices [R, 2] float64, log-CRS metres (built on first use)."""
        return self._roads[0]

    @property
    def road_offsets(self) -> np.ndarray:
        """Road-centreline offsets [n + 1] int64 into :attr:`road_coords`."""
        return self._roads[1]

    def for_log(self, log_id: str) -> "HdMap":
        """The same map, recorded as loaded for another log (a nuScenes location serves many scenes)."""
        return dataclasses.replace(self, log_id=log_id)

    def polylines(self, element_class: int) -> tuple[np.ndarray, np.ndarray]:
        """(coords, offsets) of one element class's polylines, log-CRS metres."""
        keep = self.elements.classes == element_class
        offs = self.elements.offsets
        lines = [self.elements.coords[offs[i] : offs[i + 1]] for i in np.flatnonzero(keep)]
        return polylines_from_list(lines)

    def contains(self, x_m: np.ndarray | float, y_m: np.ndarray | float) -> np.ndarray:
        """Whether ego positions (log-CRS metres) lie in the map's coverage, [F] bool (or a bool)."""
        return shapely.contains_xy(self.coverage, x_m, y_m)

    def windows_clear_of_cuts(
        self, x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray, half_length_m: float, half_width_m: float
    ) -> np.ndarray:
        """Whether each pose's window holds none of the map's :attr:`cut_points`, [F] bool.

        A window that holds one shows the crop's cut as the end of a road (a boundary across it, nothing
        beyond), which the map does not say about the world.
        """
        x, y, yaw = (np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in (x_m, y_m, yaw_rad))
        if self.cut_points.shape[0] == 0 or x.size == 0:
            return np.ones(x.shape[0], dtype=bool)
        dx = self.cut_points[None, :, 0] - x[:, None]
        dy = self.cut_points[None, :, 1] - y[:, None]
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        ex, ey = c * dx + s * dy, c * dy - s * dx
        return ~((np.abs(ex) <= half_length_m) & (np.abs(ey) <= half_width_m)).any(axis=1)

    def bounds_m(self) -> tuple[float, float, float, float]:
        """(min_x, min_y, max_x, max_y) of the map's coverage, log-CRS metres."""
        b = shapely.bounds(self.coverage)
        return (float(b[0]), float(b[1]), float(b[2]), float(b[3]))

    def describe(self) -> dict[str, Any]:
        """JSON-able description for shard metadata."""
        return {
            "dataset": self.dataset,
            "map": self.name,
            "file": self.source_path.name,
            "crs": self.crs.name,
            **self.stats,
            "attribution": list(self.attribution),
        }


@functools.lru_cache(maxsize=8)
def _nuscenes_map_cached(path_str: str, mtime_ns: int, location: str, crs: LogCRS) -> HdMap:
    from priorkit.sources.nuscenes import read_nuscenes_map

    return read_nuscenes_map(Path(path_str), location, crs)


@functools.lru_cache(maxsize=8)
def _av2_map_cached(path_str: str, mtime_ns: int, crs: LogCRS) -> HdMap:
    from priorkit.sources.av2_map import read_av2_map

    return read_av2_map(Path(path_str), crs)


def load_hd_map(frames: "LogFrames", hd_cfg: "HdConfig | None" = None) -> HdMap | None:
    """The HD map of a log's frames, or None when its dataset has none.

    Argoverse 2: the log's ``map/log_map_archive_*.json`` (``frames.map_path``). nuScenes: frames whose
    CRS is ``nuscenes:<location>`` read ``<dataroot>/maps/expansion/<location>.json``, the dataroot being
    ``hd_cfg.dataroot`` or else two folders above the frames' table folder (``frames.map_path`` when the
    reader set it). Parsed maps are cached per file, so the scenes of one location share one parse.

    Raises:
        MapError: the map file is malformed (the message names the file and the element).
    """
    crs: LogCRS = frames.crs
    if crs.name.startswith("nuscenes:"):
        location = crs.name.split(":", 1)[1]
        path = None
        if hd_cfg is not None and getattr(hd_cfg, "dataroot", None) is not None:
            path = Path(hd_cfg.dataroot) / "maps" / "expansion" / f"{location}.json"
        elif frames.map_path is not None:
            path = Path(frames.map_path)
        if path is None or not path.is_file():
            from priorkit.errors import MapError

            raise MapError(
                f"nuScenes map expansion {path or f'maps/expansion/{location}.json'} not found for log "
                f"{frames.log_id}; install the map expansion under the dataroot or set [hd] dataroot"
            )
        hd = _nuscenes_map_cached(str(path.resolve()), path.stat().st_mtime_ns, location, crs)
        return hd.for_log(frames.log_id)
    if frames.map_path is not None and Path(frames.map_path).name.startswith("log_map_archive_"):
        path = Path(frames.map_path)
        hd = _av2_map_cached(str(path.resolve()), path.stat().st_mtime_ns, crs)
        return hd.for_log(frames.log_id)
    return None
