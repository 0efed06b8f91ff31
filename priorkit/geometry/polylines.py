"""Polyline sets as coordinates + offsets: clip to the ego window and resample by arc length.

Pure NumPy and vectorised over whole sets: a frame's work is a handful of array operations over the
segments near the ego, never a Python loop over polylines.

A set of N polylines is ``coords`` [V, 2] with ``offsets`` [N + 1] (polyline i is
``coords[offsets[i]:offsets[i+1]]``), the GeoArrow / shapely 2 layout. Clipping works on *segments*:
a segment is identified by the index of its first vertex, and two segments continue one another when
their ids are consecutive within one polyline. That lets a caller clip any subset of a map's segments
(those a spatial index returned) and still get polylines that are joined wherever the map's are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "ClippedPieces",
    "segments_of",
    "clip_segments_to_box",
    "clip_polylines_to_box",
    "resample_pieces",
    "piece_lengths",
    "split_by_length",
    "resample_split",
]

#: Pieces shorter than this (metres) are dropped: a line that only touches the window has no extent in it.
MIN_PIECE_LENGTH_M = 1e-6


@dataclass(frozen=True)
class ClippedPieces:
    """The parts of polylines inside a box.

    ``coords``: [V, 2] float64; ``offsets``: [K + 1] int64 (piece k is ``coords[offsets[k]:offsets[k+1]]``,
    at least 2 vertices); ``parent``: [K] int64, the polyline each piece came from.
    """

    coords: np.ndarray
    offsets: np.ndarray
    parent: np.ndarray

    @property
    def count(self) -> int:
        """Number of pieces K."""
        return int(self.parent.shape[0])

    @staticmethod
    def empty() -> "ClippedPieces":
        """No pieces."""
        return ClippedPieces(np.zeros((0, 2)), np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64))


def segments_of(offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Segment table of a polyline set.

    Args:
        offsets: [N + 1] polyline offsets into a coordinate array.

    Returns:
        ``start`` [S] int64, the coordinate index of each segment's first vertex (its second is
        ``start + 1``), and ``parent`` [S] int64, the polyline of each segment. Polylines with fewer than
        two vertices have no segment.
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    counts = np.maximum(np.diff(offsets) - 1, 0)
    parent = np.repeat(np.arange(counts.shape[0], dtype=np.int64), counts)
    first = np.repeat(offsets[:-1] - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    start = first + np.arange(parent.shape[0], dtype=np.int64)
    return start, parent


def clip_segments_to_box(
    p0: np.ndarray,
    p1: np.ndarray,
    segment_id: np.ndarray,
    parent: np.ndarray,
    half_x_m: float,
    half_y_m: float,
) -> ClippedPieces:
    """Clip segments to the box ``|x| <= half_x_m, |y| <= half_y_m`` and join them into pieces.

    Liang–Barsky on every segment at once. Consecutive kept segments are one piece when their ids are
    consecutive, they share a parent and neither was cut at the joint; a line that leaves and re-enters
    the box becomes several pieces. Pieces shorter than :data:`MIN_PIECE_LENGTH_M` (a line touching a
    corner or running into the box's edge at one point) are dropped.

    Args:
        p0, p1: [S, 2] float64 segment endpoints (box frame, metres), in ascending ``segment_id`` order.
        segment_id: [S] int64 ids, consecutive along a polyline (e.g. ``segments_of`` starts).
        parent: [S] int64 polyline of each segment.
        half_x_m, half_y_m: the box's half extents, metres.

    Returns:
        The pieces, each with its parent.
    """
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    if p0.shape[0] == 0:
        return ClippedPieces.empty()
    d = p1 - p0
    # The four boundaries at once: p·t <= q for x >= -hx, x <= hx, y >= -hy, y <= hy.
    pk = np.stack([-d[:, 0], d[:, 0], -d[:, 1], d[:, 1]], axis=1)
    qk = np.stack([p0[:, 0] + half_x_m, half_x_m - p0[:, 0], p0[:, 1] + half_y_m, half_y_m - p0[:, 1]], axis=1)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        r = qk / pk
    keep = ~((pk == 0) & (qk < 0)).any(axis=1)
    t0 = np.where(pk < 0, r, 0.0).max(axis=1, initial=0.0)
    t1 = np.where(pk > 0, r, 1.0).min(axis=1, initial=1.0)
    keep &= t0 <= t1
    if not keep.any():
        return ClippedPieces.empty()
    idx = np.flatnonzero(keep)
    t0k, t1k = t0[idx], t1[idx]
    a = p0[idx] + t0k[:, None] * d[idx]
    b = p0[idx] + t1k[:, None] * d[idx]
    sid = np.asarray(segment_id)[idx]
    par = np.asarray(parent)[idx]
    # A kept segment starts a new piece unless it continues the previous kept one.
    new_piece = np.ones(idx.shape[0], dtype=bool)
    if idx.shape[0] > 1:
        continues = (sid[1:] == sid[:-1] + 1) & (par[1:] == par[:-1]) & (t1k[:-1] >= 1.0) & (t0k[1:] <= 0.0)
        new_piece[1:] = ~continues
    piece_of_seg = np.cumsum(new_piece) - 1
    n_pieces = int(piece_of_seg[-1]) + 1
    seg_per_piece = np.bincount(piece_of_seg, minlength=n_pieces)
    # Vertices: each piece's first segment contributes a and b, every other segment b.
    verts_per_piece = seg_per_piece + 1
    offsets = np.concatenate([[0], np.cumsum(verts_per_piece)]).astype(np.int64)
    coords = np.empty((int(offsets[-1]), 2))
    # Position of each segment's b vertex: piece start + 1 + rank of the segment within its piece.
    seg_start_of_piece = np.concatenate([[0], np.cumsum(seg_per_piece)[:-1]])
    rank = np.arange(idx.shape[0]) - seg_start_of_piece[piece_of_seg]
    coords[offsets[piece_of_seg] + 1 + rank] = b
    first_seg = np.flatnonzero(new_piece)
    coords[offsets[:-1]] = a[first_seg]
    pieces_parent = par[first_seg]
    lengths = piece_lengths(coords, offsets)
    good = lengths >= MIN_PIECE_LENGTH_M
    if not good.all():
        return _select_pieces(coords, offsets, pieces_parent, good)
    return ClippedPieces(coords, offsets, pieces_parent)


def _select_pieces(coords: np.ndarray, offsets: np.ndarray, parent: np.ndarray, mask: np.ndarray) -> ClippedPieces:
    counts = np.diff(offsets)[mask]
    if counts.shape[0] == 0:
        return ClippedPieces.empty()
    vertex_mask = np.repeat(mask, np.diff(offsets))
    new_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return ClippedPieces(coords[vertex_mask], new_offsets, parent[mask])


def clip_polylines_to_box(coords: np.ndarray, offsets: np.ndarray, half_x_m: float, half_y_m: float) -> ClippedPieces:
    """Clip a whole polyline set (coords [V, 2], offsets [N + 1]) to ``|x| <= half_x_m, |y| <= half_y_m``."""
    coords = np.asarray(coords, dtype=np.float64)
    start, parent = segments_of(offsets)
    return clip_segments_to_box(coords[start], coords[start + 1], start, parent, half_x_m, half_y_m)


def piece_lengths(coords: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Arc length of each polyline of a set, [K] float64 metres."""
    coords = np.asarray(coords, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.int64)
    if coords.shape[0] == 0:
        return np.zeros(offsets.shape[0] - 1)
    seg = np.linalg.norm(np.diff(coords, axis=0), axis=1)
    # Zero the "segments" that join the last vertex of one polyline to the first of the next.
    ends = offsets[1:-1] - 1
    seg[ends[(ends >= 0) & (ends < seg.shape[0])]] = 0.0
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    return cum[offsets[1:] - 1] - cum[offsets[:-1]]


def resample_pieces(coords: np.ndarray, offsets: np.ndarray, n_points: int) -> np.ndarray:
    """Resample every polyline of a set uniformly by arc length to exactly ``n_points`` points.

    The first and last points are kept; interior points are placed at equal arc-length spacing along the
    polyline (so corners may be cut). A zero-length polyline gives ``n_points`` copies of its first vertex.

    Args:
        coords: [V, 2] float coordinates; offsets: [K + 1] int offsets, every polyline with >= 1 vertex.
        n_points: points per output polyline (>= 2).

    Returns:
        [K, n_points, 2] float64.
    """
    coords = np.asarray(coords, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.int64)
    k = offsets.shape[0] - 1
    if k == 0:
        return np.zeros((0, n_points, 2))
    seg = np.linalg.norm(np.diff(coords, axis=0), axis=1) if coords.shape[0] > 1 else np.zeros(0)
    ends = offsets[1:-1] - 1
    seg[ends[(ends >= 0) & (ends < seg.shape[0])]] = 0.0
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    start_c = cum[offsets[:-1]]
    end_c = cum[offsets[1:] - 1]
    frac = np.linspace(0.0, 1.0, n_points)
    target = start_c[:, None] + (end_c - start_c)[:, None] * frac[None, :]
    i = np.searchsorted(cum, target, side="right") - 1
    lo = offsets[:-1, None]
    hi = np.maximum(offsets[1:, None] - 2, lo)  # last segment's first vertex
    i = np.clip(i, lo, hi)
    j = np.minimum(i + 1, offsets[1:, None] - 1)
    seg_len = cum[j] - cum[i]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(seg_len > 0, (target - cum[i]) / seg_len, 0.0)
    t = np.clip(t, 0.0, 1.0)
    out = coords[i] + t[..., None] * (coords[j] - coords[i])
    out[:, 0] = coords[offsets[:-1]]
    out[:, -1] = coords[offsets[1:] - 1]
    return out


def split_by_length(coords: np.ndarray, offsets: np.ndarray, max_length_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cut every polyline into the fewest parts of equal arc length that are at most ``max_length_m`` long.

    A polyline of length L becomes ``n = max(1, ceil(L / max_length_m))`` consecutive sub-polylines; each
    keeps every source vertex that falls inside it, and consecutive parts share their cut point, so the
    parts together trace exactly the source. ``max_length_m = inf`` returns the input unchanged.

    Args:
        coords: [V, 2] float coordinates; offsets: [K + 1] int64 offsets, every polyline >= 2 vertices.
        max_length_m: the longest part, metres (> 0).

    Returns:
        (coords [V', 2] float64, offsets [K' + 1] int64, source [K'] int64: the polyline each part came
        from, ascending).
    """
    coords = np.asarray(coords, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.int64)
    k = offsets.shape[0] - 1
    identity = np.arange(k, dtype=np.int64)
    if k == 0 or not np.isfinite(max_length_m):
        return coords, offsets, identity
    lengths = piece_lengths(coords, offsets)
    n = np.maximum(1, np.ceil(lengths / max_length_m - 1e-9)).astype(np.int64)
    if (n == 1).all():
        return coords, offsets, identity
    counts = np.diff(offsets)
    piece_of_vertex = np.repeat(identity, counts)
    # Arc length of each vertex from its polyline's start (joins between polylines zeroed).
    seg = np.linalg.norm(np.diff(coords, axis=0), axis=1)
    ends = offsets[1:-1] - 1
    seg[ends[(ends >= 0) & (ends < seg.shape[0])]] = 0.0
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s_vertex = cum - cum[offsets[:-1]][piece_of_vertex]
    # Cuts: polyline k is cut at j·L_k/n_k, j = 1 .. n_k - 1.
    cuts_per_piece = n - 1
    cut_piece = np.repeat(identity, cuts_per_piece)
    cut_rank = np.arange(cut_piece.shape[0]) - np.repeat(np.cumsum(cuts_per_piece) - cuts_per_piece, cuts_per_piece) + 1
    s_cut = cut_rank * (lengths[cut_piece] / n[cut_piece])
    target = cum[offsets[:-1]][cut_piece] + s_cut
    i = np.searchsorted(cum, target, side="right") - 1
    i = np.clip(i, offsets[:-1][cut_piece], offsets[1:][cut_piece] - 2)
    seg_len = cum[i + 1] - cum[i]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip(np.where(seg_len > 0, (target - cum[i]) / seg_len, 0.0), 0.0, 1.0)
    cut_xy = coords[i] + t[:, None] * (coords[i + 1] - coords[i])
    # Part of each vertex: its polyline's first part + the cuts of its polyline at or before it.
    first_part = np.concatenate([[0], np.cumsum(n)[:-1]])
    cut_start = np.concatenate([[0], np.cumsum(cuts_per_piece)[:-1]])
    # Cuts of one polyline are ascending in s, so count them per vertex with one searchsorted on a key
    # that orders polylines first (a polyline's span is below `stride`).
    stride = float(lengths.max()) + 1.0
    cut_key = cut_piece * stride + s_cut
    vertex_key = piece_of_vertex * stride + s_vertex
    before = np.searchsorted(cut_key, vertex_key, side="right") - cut_start[piece_of_vertex]
    vertex_part = first_part[piece_of_vertex] + before
    cut_part_end = first_part[cut_piece] + cut_rank - 1
    # Each cut point closes one part (kind 2) and opens the next (kind 0); vertices are kind 1.
    part = np.concatenate([vertex_part, cut_part_end, cut_part_end + 1])
    s_all = np.concatenate([s_vertex, s_cut, s_cut])
    kind = np.concatenate([np.ones_like(vertex_part), np.full_like(cut_part_end, 2), np.zeros_like(cut_part_end)])
    xy = np.concatenate([coords, cut_xy, cut_xy])
    order = np.lexsort((kind, s_all, part))
    n_parts = int(n.sum())
    out_offsets = np.concatenate([[0], np.cumsum(np.bincount(part, minlength=n_parts))]).astype(np.int64)
    return xy[order], out_offsets, np.repeat(identity, n)


def resample_split(
    coords: np.ndarray, offsets: np.ndarray, n_points: int, max_length_m: float = float("inf")
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`split_by_length` then :func:`resample_pieces`: every part as exactly ``n_points`` points.

    Computed in one pass over the source polylines: point q of part m of a polyline of length L cut into
    n parts lies at arc length ``(m + q / (n_points - 1)) · L / n``, which is where resampling the cut
    part puts it, so the parts are never built. Consecutive parts share their end points exactly.

    Returns:
        (points [K', n_points, 2] float64, source [K'] int64: the input polyline of each part, ascending).
    """
    coords = np.asarray(coords, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.int64)
    k = offsets.shape[0] - 1
    if k == 0 or not np.isfinite(max_length_m):
        return resample_pieces(coords, offsets, n_points), np.arange(k, dtype=np.int64)
    d = np.diff(coords, axis=0)
    seg = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    ends = offsets[1:-1] - 1
    seg[ends[(ends >= 0) & (ends < seg.shape[0])]] = 0.0
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    start_c, end_c = cum[offsets[:-1]], cum[offsets[1:] - 1]
    lengths = end_c - start_c
    n = np.maximum(1, np.ceil(lengths / max_length_m - 1e-9)).astype(np.int64)
    if (n == 1).all():
        return resample_pieces(coords, offsets, n_points), np.arange(k, dtype=np.int64)
    source = np.repeat(np.arange(k, dtype=np.int64), n)
    rank = np.arange(source.shape[0]) - np.repeat(np.cumsum(n) - n, n)
    frac = np.linspace(0.0, 1.0, n_points)
    part = lengths[source] / n[source]
    target = start_c[source][:, None] + (rank[:, None] + frac[None, :]) * part[:, None]
    i = np.searchsorted(cum, target, side="right") - 1
    lo = offsets[:-1][source][:, None]
    last = offsets[1:][source][:, None] - 1
    np.minimum(np.maximum(i, lo, out=i), np.maximum(last - 1, lo), out=i)
    j = np.minimum(i + 1, last)
    ci, cj = cum[i], cum[j]
    seg_len = cj - ci
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(seg_len > 0, (target - ci) / seg_len, 0.0)
    np.minimum(np.maximum(t, 0.0, out=t), 1.0, out=t)
    x, y = coords[:, 0], coords[:, 1]
    out = np.empty(target.shape + (2,))
    xi, yi = x[i], y[i]
    out[..., 0] = xi + t * (x[j] - xi)
    out[..., 1] = yi + t * (y[j] - yi)
    first_part = np.concatenate([[0], np.cumsum(n)[:-1]])
    out[first_part, 0] = coords[offsets[:-1]]
    out[first_part + n - 1, -1] = coords[offsets[1:] - 1]
    return out, source
