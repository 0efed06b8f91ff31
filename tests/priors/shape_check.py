"""How far a vector prior strays from its source geometry, measured with shapely (independent of the
priors' own clip, split and resample): the tests' and ``benchmarks/bench_polyline_shape.py``'s check.

For one frame: every point of the source geometry (the unclipped map or OSM lines, segmentized every
0.25 m) more than 0.6 m inside the window's edge must lie near the prior's polylines, and every prior
point near the source: the two one-sided Hausdorff distances, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from priorkit.config import EgoWindow

#: Source points are taken this often along the source lines, metres.
SAMPLE_STEP_M = 0.25
#: Source points this close to the window's edge are not checked (a cut there is the window's, not a fault).
EDGE_MARGIN_M = 0.6


@dataclass(frozen=True)
class ShapeError:
    """One frame's two one-sided distances, metres: source -> prior and prior -> source (0 when empty)."""

    source_to_prior_m: float
    prior_to_source_m: float


def source_lines(coords: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, shapely.STRtree]:
    """The source polylines (log-CRS metres) as shapely LineStrings and an index over them."""
    lines = np.array(
        [shapely.LineString(coords[a:b]) for a, b in zip(offsets[:-1].tolist(), offsets[1:].tolist()) if b - a >= 2],
        dtype=object,
    )
    return lines, shapely.STRtree(lines)


def frame_shape_error(
    lines: np.ndarray, tree: shapely.STRtree, window: EgoWindow, x_m: float, y_m: float, yaw_rad: float, points_ego: np.ndarray
) -> ShapeError:
    """The shape error of one frame's prior ``points_ego`` [N, P, 2] (ego metres) against ``lines``."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)

    def to_world(p: np.ndarray) -> np.ndarray:
        return np.column_stack([x_m + c * p[:, 0] - s * p[:, 1], y_m + s * p[:, 0] + c * p[:, 1]])

    hx, hy = window.half_length_m - EDGE_MARGIN_M, window.half_width_m - EDGE_MARGIN_M
    inner = shapely.Polygon(to_world(np.array([[hx, hy], [hx, -hy], [-hx, -hy], [-hx, hy]])))
    near = lines[tree.query(inner.buffer(2.0))]
    inside = shapely.intersection(near, inner)
    samples = shapely.get_coordinates(shapely.segmentize(inside, SAMPLE_STEP_M))
    prior = shapely.MultiLineString([to_world(p) for p in points_ego]) if len(points_ego) else shapely.MultiLineString()
    src_to_prior = float(shapely.distance(shapely.points(samples), prior).max()) if len(samples) else 0.0
    if len(points_ego) and not len(samples):
        src_to_prior = 0.0
    prior_to_src = 0.0
    if len(points_ego):
        verts = shapely.points(to_world(points_ego.reshape(-1, 2).astype(np.float64)))
        around = shapely.union_all(lines[tree.query(inner.buffer(window.half_diagonal_m))])
        prior_to_src = float(shapely.distance(verts, around).max())
    if len(samples) and not len(points_ego):
        src_to_prior = float("inf")
    return ShapeError(src_to_prior, prior_to_src)
