"""A dataset's HD map in a log's metric CRS, indexed once: :class:`HdMap` and :class:`IndexedPolylines`.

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
:meth:`HdMap.from_layers`; :func:`priorkit.sources.hd_loader.load_hd_map` picks the reader from a log's
frames. This module imports neither reader, so the readers import it freely.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from priorkit.geometry.polylines import ClippedPieces, clip_segments_to_box, segments_of
from priorkit.geometry.projection import LogCRS
from priorkit.schemas import ELEMENT_CLASS_NAMES, ElementClass


__all__ = [
    "HdMap",
    "IndexedPolylines",
    "FramePieces",
    "StaticLines",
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


@dataclass(frozen=True)
class FramePieces:
    """Clipped pieces of many frames: ``coords`` [V, 2] float64 ego-frame metres, ``offsets`` [K + 1]
    int64, ``polyline`` [K] int64 (the index-set polyline of each piece), ``frame_offsets`` [F + 1]
    int64 (frame f's pieces are ``frame_offsets[f]:frame_offsets[f+1]``)."""

    coords: np.ndarray
    offsets: np.ndarray
    polyline: np.ndarray
    frame_offsets: np.ndarray

    @staticmethod
    def empty(n_frames: int) -> "FramePieces":
        """No piece in any of ``n_frames`` frames."""
        return FramePieces(np.zeros((0, 2)), np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(n_frames + 1, np.int64))

    @property
    def count(self) -> int:
        """Number of pieces K."""
        return int(self.polyline.shape[0])

    def select(self, mask: np.ndarray) -> "FramePieces":
        """The pieces where ``mask`` [K] is true (frames kept)."""
        counts = np.diff(self.offsets)
        vertex_mask = np.repeat(mask, counts)
        offsets = np.concatenate([[0], np.cumsum(counts[mask])]).astype(np.int64)
        kept_before = np.concatenate([[0], np.cumsum(mask)])
        return FramePieces(self.coords[vertex_mask], offsets, self.polyline[mask], kept_before[self.frame_offsets])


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

        One frame at a time: the priors crop a shard's frames at once with :meth:`crop_frames`, which
        equals this frame by frame (a test pins it).
        """
        pieces = self._crop(x_m, y_m, yaw_rad, half_x_m, half_y_m, offset)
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

    def crop_frames(
        self,
        x_m: np.ndarray,
        y_m: np.ndarray,
        yaw_rad: np.ndarray,
        half_x_m: float,
        half_y_m: float,
        classes: tuple[int, ...] | None = None,
        offsets: np.ndarray | None = None,
    ) -> "FramePieces":
        """:meth:`crop` for F poses at once, in one set of array operations (one bulk index query).

        Args:
            x_m, y_m, yaw_rad: [F] poses in the log CRS (metres, radians).
            half_x_m, half_y_m: the window's half extents, metres.
            classes: keep only these classes (None: all).
            offsets: [F, 3] per-frame rigid offsets (dx_m, dy_m, dtheta_rad) applied in the ego frame
                before clipping (``p' = R(dtheta) p + (dx, dy)``), or None.

        Returns:
            Every frame's pieces, frame f's being ``frame_offsets[f]:frame_offsets[f+1]``; equal to
            :meth:`crop` frame by frame.
        """
        x = np.asarray(x_m, dtype=np.float64).reshape(-1)
        y = np.asarray(y_m, dtype=np.float64).reshape(-1)
        yaw = np.asarray(yaw_rad, dtype=np.float64).reshape(-1)
        n_frames = x.shape[0]
        c, s = np.cos(yaw), np.sin(yaw)
        # The rotation ego <- world of every frame (the offset's rotation folded in) and its translation.
        if offsets is None:
            r00, r01, r10, r11 = c, s, -s, c
            ox = oy = np.zeros(n_frames)
            ex = np.abs(c) * half_x_m + np.abs(s) * half_y_m
            ey = np.abs(s) * half_x_m + np.abs(c) * half_y_m
            boxes = shapely.box(x - ex, y - ey, x + ex, y + ey)
        else:
            off = np.asarray(offsets, dtype=np.float64).reshape(n_frames, 3)
            ox, oy = off[:, 0], off[:, 1]
            co, so = np.cos(off[:, 2]), np.sin(off[:, 2])
            r00, r01 = co * c + so * s, co * s - so * c
            r10, r11 = so * c - co * s, so * s + co * c
            # The window's corners in the world: the offset undone, then the pose.
            corners = np.array([[half_x_m, half_y_m], [half_x_m, -half_y_m], [-half_x_m, -half_y_m], [-half_x_m, half_y_m]])
            qx = corners[None, :, 0] - ox[:, None]
            qy = corners[None, :, 1] - oy[:, None]
            kx = co[:, None] * qx + so[:, None] * qy
            ky = -so[:, None] * qx + co[:, None] * qy
            wx = x[:, None] + c[:, None] * kx - s[:, None] * ky
            wy = y[:, None] + s[:, None] * kx + c[:, None] * ky
            boxes = shapely.box(wx.min(axis=1), wy.min(axis=1), wx.max(axis=1), wy.max(axis=1))
        if n_frames == 0 or self.chunk_start.size == 0:
            return FramePieces.empty(n_frames)
        pairs = self.tree.query(boxes)
        order = np.lexsort((pairs[1], pairs[0]))
        chunk_frame, chunks = pairs[0][order], pairs[1][order]
        start = self.chunk_start[chunks]
        lengths = self.chunk_stop[chunks] - start
        total = int(lengths.sum())
        seg = np.repeat(start - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths) + np.arange(total, dtype=np.int64)
        frame = np.repeat(chunk_frame, lengths)
        if classes is not None:
            table = np.zeros(256, dtype=bool)
            table[np.asarray(classes, dtype=np.int64)] = True
            keep = table[self.seg_class[seg].astype(np.int64)]
            seg, frame = seg[keep], frame[keep]
        if seg.size == 0:
            return FramePieces.empty(n_frames)
        v0 = self.seg_start[seg]
        poly = self.seg_parent[seg]

        def to_ego(p: np.ndarray) -> np.ndarray:
            dx, dy = p[:, 0] - x[frame], p[:, 1] - y[frame]
            return np.column_stack([r00[frame] * dx + r01[frame] * dy + ox[frame], r10[frame] * dx + r11[frame] * dy + oy[frame]])

        a, b = to_ego(self.coords[v0]), to_ego(self.coords[v0 + 1])
        stride = self.count + 1
        # A piece never continues across frames: clip with (frame, polyline) as the parent.
        pieces = clip_segments_to_box(a, b, v0, frame * stride + poly, half_x_m, half_y_m)
        ring_start = self.seg_ring_start[seg]
        if pieces.count > 1 and ring_start.any():
            first = a[ring_start]
            inside = (np.abs(first[:, 0]) < half_x_m) & (np.abs(first[:, 1]) < half_y_m)
            if inside.any():
                rings = np.unique(frame[ring_start][inside] * stride + poly[ring_start][inside])
                pieces = self._join_ring_ends_frames(pieces, rings, stride, to_ego_at=(x, y, r00, r01, r10, r11, ox, oy))
        piece_frame = pieces.parent // stride
        frame_offsets = np.searchsorted(piece_frame, np.arange(n_frames + 1)).astype(np.int64)
        return FramePieces(pieces.coords, pieces.offsets, pieces.parent % stride, frame_offsets)

    def _join_ring_ends_frames(self, pieces: ClippedPieces, rings: np.ndarray, stride: int, to_ego_at: tuple) -> ClippedPieces:
        """:meth:`_join_ring_ends` over many frames: ``rings`` are the (frame · stride + ring) keys whose
        start vertex lies strictly inside the window; pieces' parents are such keys too."""
        x, y, r00, r01, r10, r11, ox, oy = to_ego_at
        par = pieces.parent
        k = par.shape[0]
        parents, first_idx = np.unique(par, return_index=True)
        _, last_rev = np.unique(par[::-1], return_index=True)
        last_idx = k - 1 - last_rev
        poly = parents % stride
        cand = (first_idx != last_idx) & self.closed[poly] & np.isin(parents, rings)
        if not cand.any():
            return pieces
        kf, kl = first_idx[cand], last_idx[cand]
        f, p = parents[cand] // stride, poly[cand]
        v = self.coords[self.offsets[p]]
        dx, dy = v[:, 0] - x[f], v[:, 1] - y[f]
        start = np.column_stack([r00[f] * dx + r01[f] * dy + ox[f], r10[f] * dx + r11[f] * dy + oy[f]])
        head = pieces.coords[pieces.offsets[kf]]
        tail = pieces.coords[pieces.offsets[kl + 1] - 1]
        join = (np.abs(head - start).max(axis=1) < _RING_JOIN_TOL_M) & (np.abs(tail - start).max(axis=1) < _RING_JOIN_TOL_M)
        if not join.any():
            return pieces
        kf, kl = kf[join], kl[join]
        # The first piece of a joined ring is appended (without its first vertex, the shared start) to
        # its last piece, which keeps its place.
        keep = np.ones(k, dtype=bool)
        keep[kf] = False
        out_id = np.cumsum(keep) - 1
        out_id[kf] = out_id[kl]
        counts = np.diff(pieces.offsets)
        vpiece = np.repeat(np.arange(k), counts)
        vlocal = np.arange(vpiece.shape[0]) - pieces.offsets[vpiece]
        sel = np.flatnonzero(keep[vpiece] | (vlocal > 0))
        order = sel[np.lexsort((sel, ~keep[vpiece[sel]], out_id[vpiece[sel]]))]
        new_counts = np.bincount(out_id[vpiece[order]], minlength=int(keep.sum()))
        new_offsets = np.concatenate([[0], np.cumsum(new_counts)]).astype(np.int64)
        return ClippedPieces(pieces.coords[order], new_offsets, par[keep])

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
        # Candidates first (cut points within the window's circumcircle, one bulk query), then the exact
        # test in each pose's ego frame on those pairs only.
        tree = shapely.STRtree(shapely.points(self.cut_points))
        radius = math.hypot(half_length_m, half_width_m)
        pose_i, cut_j = tree.query(shapely.points(x, y), predicate="dwithin", distance=radius)
        d = self.cut_points[cut_j] - np.column_stack([x[pose_i], y[pose_i]])
        c, s = np.cos(yaw[pose_i]), np.sin(yaw[pose_i])
        ex, ey = c * d[:, 0] + s * d[:, 1], c * d[:, 1] - s * d[:, 0]
        hit = (np.abs(ex) <= half_length_m) & (np.abs(ey) <= half_width_m)
        clear = np.ones(x.shape[0], dtype=bool)
        clear[pose_i[hit]] = False
        return clear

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
