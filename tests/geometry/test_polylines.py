"""Clip and resample against shapely on random cases (hypothesis) and hand-worked ones."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from priorkit.geometry.polylines import (
    clip_polylines_to_box,
    clip_segments_to_box,
    piece_lengths,
    resample_pieces,
    segments_of,
)

HX, HY = 30.0, 15.0
BOX = shapely.box(-HX, -HY, HX, HY)

coord = st.one_of(
    # millimetre grid: GEOS's noding of near-touching segments (1e-166 apart) is not what is under test
    st.floats(-60, 60, allow_nan=False, allow_infinity=False).map(lambda v: round(v, 3)),
    st.sampled_from([-HX, HX, -HY, HY, 0.0, -45.0, 45.0]),  # on edges and corners
)
point = st.tuples(coord, coord)
polyline = st.lists(point, min_size=2, max_size=8)


def _pieces(points: list[tuple[float, float]]):
    pts = np.asarray(points, dtype=np.float64)
    return pts, clip_polylines_to_box(pts, np.array([0, len(pts)]), HX, HY)


@settings(max_examples=300, deadline=None)
@given(polyline)
def test_clip_length_matches_shapely_segmentwise(points):
    pts, pieces = _pieces(points)
    expected = sum(
        shapely.intersection(shapely.linestrings(pts[i : i + 2]), BOX).length
        for i in range(len(pts) - 1)
        if not np.allclose(pts[i], pts[i + 1])
    )
    got = float(piece_lengths(pieces.coords, pieces.offsets).sum()) if pieces.count else 0.0
    assert abs(got - expected) < 1e-6


@settings(max_examples=300, deadline=None)
@given(polyline)
def test_clip_pieces_lie_inside_window_and_on_the_line(points):
    pts, pieces = _pieces(points)
    if pieces.count == 0:
        return
    assert np.all(np.abs(pieces.coords[:, 0]) <= HX + 1e-9)
    assert np.all(np.abs(pieces.coords[:, 1]) <= HY + 1e-9)
    line = shapely.linestrings(pts)
    assert shapely.distance(shapely.points(pieces.coords), line).max() < 1e-7
    assert np.all(np.diff(pieces.offsets) >= 2)
    assert np.all(piece_lengths(pieces.coords, pieces.offsets) > 0)


@settings(max_examples=300, deadline=None)
@given(polyline)
def test_clip_piece_count_matches_shapely_for_simple_lines(points):
    pts, pieces = _pieces(points)
    line = shapely.linestrings(pts)
    if not shapely.is_simple(line) or line.length == 0 or shapely.is_closed(line):
        # shapely merges a ring's two ends into one line; a path clip keeps them apart
        return
    ref = shapely.line_merge(shapely.intersection(line, BOX))
    lines = [g for g in shapely.get_parts(ref) if g.geom_type == "LineString" and g.length > 1e-6]
    assert pieces.count == len(lines)


def test_line_leaving_and_reentering_becomes_two_pieces():
    pts = np.array([[-40.0, 0.0], [0.0, 0.0], [0.0, 40.0], [10.0, 40.0], [10.0, 0.0], [40.0, 0.0]])
    pieces = clip_polylines_to_box(pts, np.array([0, 6]), HX, HY)
    assert pieces.count == 2
    first = pieces.coords[pieces.offsets[0] : pieces.offsets[1]]
    np.testing.assert_allclose(first, [[-30, 0], [0, 0], [0, 15]])
    second = pieces.coords[pieces.offsets[1] : pieces.offsets[2]]
    np.testing.assert_allclose(second, [[10, 15], [10, 0], [30, 0]])


def test_line_touching_a_corner_gives_nothing():
    pts = np.array([[20.0, 25.0], [40.0, 5.0]])  # touches (30, 15) only
    assert clip_polylines_to_box(pts, np.array([0, 2]), HX, HY).count == 0


def test_degenerate_lines_give_nothing():
    pts = np.array([[1.0, 1.0], [1.0, 1.0], [5.0, 5.0]])
    # polyline 0: two identical points; polyline 1: a single point
    pieces = clip_polylines_to_box(pts, np.array([0, 2, 3]), HX, HY)
    assert pieces.count == 0


def test_line_along_the_edge_is_kept():
    pts = np.array([[-40.0, 15.0], [40.0, 15.0]])
    pieces = clip_polylines_to_box(pts, np.array([0, 2]), HX, HY)
    assert pieces.count == 1
    np.testing.assert_allclose(pieces.coords, [[-30, 15], [30, 15]])


def test_subset_of_segments_still_joins_consecutive_ones():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [50.0, 0.0]])
    start, parent = segments_of(np.array([0, 5]))
    # Drop segment 1: the remaining ones make two pieces, not one.
    keep = np.array([0, 2, 3])
    pieces = clip_segments_to_box(pts[start[keep]], pts[start[keep] + 1], start[keep], parent[keep], HX, HY)
    assert pieces.count == 2
    np.testing.assert_allclose(pieces.coords[pieces.offsets[1] : pieces.offsets[2]], [[2, 0], [3, 0], [30, 0]])


@settings(max_examples=200, deadline=None)
@given(st.lists(point, min_size=2, max_size=8), st.integers(2, 20))
def test_resample_is_uniform_by_arc_length(points, n):
    pts = np.asarray(points, dtype=np.float64)
    line = shapely.linestrings(pts)
    out = resample_pieces(pts, np.array([0, len(pts)]), n)[0]
    assert out.shape == (n, 2)
    np.testing.assert_allclose(out[0], pts[0])
    np.testing.assert_allclose(out[-1], pts[-1])
    # Every resampled point is the shapely point at its arc-length fraction.
    expected = shapely.get_coordinates(shapely.line_interpolate_point(line, np.linspace(0, 1, n), normalized=True))
    if line.length > 1e-9:
        np.testing.assert_allclose(out, expected, atol=1e-6)


def test_resample_many_pieces_at_once_matches_one_by_one():
    rng = np.random.default_rng(3)
    parts = [rng.uniform(-20, 20, (k, 2)) for k in (2, 5, 3, 7)]
    coords = np.concatenate(parts)
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in parts])])
    together = resample_pieces(coords, offsets, 11)
    for k, p in enumerate(parts):
        np.testing.assert_allclose(together[k], resample_pieces(p, np.array([0, len(p)]), 11)[0])


def test_split_by_length_against_shapely():
    """Parts of equal length, none longer than the limit, tracing exactly the source (shapely)."""
    import shapely

    from priorkit.geometry.polylines import split_by_length

    rng = np.random.default_rng(0)
    lines = [np.cumsum(rng.normal(size=(m, 2)) * 3, axis=0) for m in (2, 5, 17, 40)]
    coords = np.concatenate(lines)
    offsets = np.concatenate([[0], np.cumsum([len(a) for a in lines])])
    out, out_offsets, source = split_by_length(coords, offsets, 4.0)
    assert (np.diff(source) >= 0).all()
    for k, line in enumerate(lines):
        g = shapely.LineString(line)
        parts = [out[out_offsets[j] : out_offsets[j + 1]] for j in np.flatnonzero(source == k)]
        lengths = [shapely.LineString(p).length for p in parts]
        assert len(parts) == max(1, math.ceil(g.length / 4.0))
        assert sum(lengths) == pytest.approx(g.length, abs=1e-9)
        assert max(lengths) <= 4.0 + 1e-9 and np.ptp(lengths) < 1e-6
        for a, b in zip(parts[:-1], parts[1:]):
            np.testing.assert_array_equal(a[-1], b[0])
        merged = shapely.LineString(np.concatenate([parts[0]] + [p[1:] for p in parts[1:]]))
        assert shapely.hausdorff_distance(merged, g) < 1e-9
        # Every source vertex is kept.
        for v in line:
            assert np.abs(np.concatenate(parts) - v).max(axis=1).min() < 1e-12


def test_split_by_length_inf_and_short_lines_are_unchanged():
    from priorkit.geometry.polylines import resample_pieces, resample_split, split_by_length

    coords = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0], [10.0, 10.0], [11.0, 10.0]])
    offsets = np.array([0, 3, 5])
    for limit in (math.inf, 100.0):
        out, out_offsets, source = split_by_length(coords, offsets, limit)
        np.testing.assert_array_equal(out, coords)
        np.testing.assert_array_equal(out_offsets, offsets)
        np.testing.assert_array_equal(source, [0, 1])
    points, source = resample_split(coords, offsets, 11, math.inf)
    np.testing.assert_array_equal(points, resample_pieces(coords, offsets, 11))
    # A hand-worked case: the 7 m L-shape cut at 3.5 m has its cut point 0.5 m up the second leg.
    out, out_offsets, source = split_by_length(coords[:3], offsets[:2], 3.5)
    np.testing.assert_allclose(out, [[0, 0], [3, 0], [3, 0.5], [3, 0.5], [3, 4]])
    np.testing.assert_array_equal(out_offsets, [0, 3, 5])


def test_resample_split_equals_resampling_the_cut_parts():
    """The one-pass resample of cut parts equals cutting (split_by_length) and resampling each part."""
    from priorkit.geometry.polylines import resample_pieces, resample_split, split_by_length

    rng = np.random.default_rng(5)
    lines = [np.cumsum(rng.normal(size=(m, 2)) * 2, axis=0) for m in (2, 3, 9, 30, 61)]
    coords = np.concatenate(lines)
    offsets = np.concatenate([[0], np.cumsum([len(a) for a in lines])])
    for limit in (0.7, 3.0, 10.0):
        points, source = resample_split(coords, offsets, 11, limit)
        parts, part_offsets, part_source = split_by_length(coords, offsets, limit)
        np.testing.assert_array_equal(source, part_source)
        np.testing.assert_allclose(points, resample_pieces(parts, part_offsets, 11), rtol=0, atol=1e-9)
        # Consecutive parts of one polyline share their end points exactly.
        same = source[1:] == source[:-1]
        np.testing.assert_array_equal(points[:-1][same, -1], points[1:][same, 0])
