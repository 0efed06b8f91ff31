"""The SD vector prior: OpenStreetMap roads near the ego, in the ego frame, clipped and resampled.

Pure given its source (a :class:`~priorkit.sources.osm.RoadNetwork`). Per log, :func:`window_corners_world`
and one bulk index query give every frame's candidate chunks; per frame, :func:`frame_segments` moves
those segments rigidly into the ego frame, and :func:`sd_vector_prior` clips them to the window and
resamples every piece to P points. :func:`batch_segments` and :func:`sd_vector_priors` do the same for
a whole shard's frames in one set of array operations (the pipeline's path): the per-frame cost is then
a slice, not dozens of small NumPy calls. Every clipped piece is cut into parts no longer than the
window's ``max_polyline_length_m`` before it is resampled, so an 11-point polyline keeps its shape.

:class:`SdSource` is the log's roads as both SD priors use them (built once per log and shared through
the :class:`~priorkit.priors.base.LogContext`); :class:`SdVectorPrior` is the prior.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from priorkit.config import EgoWindow, RunConfig
from priorkit.geometry.polylines import clip_segments_to_box, resample_split
from priorkit.geometry.projection import LogCRS
from priorkit.priors.base import Absent, LastAnswer, LogContext, Pose, Prior, VectorPrior
from priorkit.sources.logs import LogFrames
from priorkit.sources.osm import RoadNetwork
from priorkit.sources.osm_log import osm_roads_for_log, projected_roads, windows_surely_inside

__all__ = [
    "EgoSegments",
    "BatchSegments",
    "window_corners_world",
    "sd_coverage",
    "frame_segments",
    "batch_segments",
    "sd_vector_prior",
    "sd_vector_priors",
    "OUTSIDE_COVERAGE",
    "SdSource",
    "SdVectorPrior",
]

OUTSIDE_COVERAGE = "outside OSM coverage"

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EgoSegments:
    """Road segments near one frame, unclipped, in its ego frame.

    ``p0``, ``p1``: [S, 2] float64 metres; ``segment_id``: [S] int64 (consecutive along a way);
    ``parent``: [S] int64 way piece; ``sd_class``: [S] int8.
    """

    p0: np.ndarray
    p1: np.ndarray
    segment_id: np.ndarray
    parent: np.ndarray
    sd_class: np.ndarray


def window_corners_world(
    window: EgoWindow, x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray, margin_m: float = 0.0
) -> np.ndarray:
    """The window's four corners for every pose, [F, 4, 2] metres in the log CRS.

    ``margin_m`` grows the window on every side (for queries that must see what is just outside it).
    """
    corners = window.corners_ego()  # [4, 2]
    corners = corners + margin_m * np.sign(corners)
    c, s = np.cos(yaw_rad)[:, None], np.sin(yaw_rad)[:, None]
    wx = np.asarray(x_m)[:, None] + c * corners[None, :, 0] - s * corners[None, :, 1]
    wy = np.asarray(y_m)[:, None] + s * corners[None, :, 0] + c * corners[None, :, 1]
    return np.stack([wx, wy], axis=-1)


def sd_coverage(
    bounds_lonlat: tuple[float, float, float, float],
    window: EgoWindow,
    crs: LogCRS,
    x_m: np.ndarray,
    y_m: np.ndarray,
    yaw_rad: np.ndarray,
) -> np.ndarray:
    """Whether each pose's whole window lies inside the extract's coverage box, [F] bool.

    A window that reaches past the extract's bounds would show missing roads as no roads, so its SD
    prior is absent ("outside OSM coverage") rather than partial.
    """
    corners = window_corners_world(window, x_m, y_m, yaw_rad)
    lon, lat = crs.to_lonlat(corners[..., 0], corners[..., 1])
    min_lon, min_lat, max_lon, max_lat = bounds_lonlat
    inside = (lon >= min_lon) & (lon <= max_lon) & (lat >= min_lat) & (lat <= max_lat)
    return inside.all(axis=1)


def frame_segments(network: RoadNetwork, chunks: np.ndarray, pose: Pose) -> EgoSegments:
    """The segments of the given index chunks, moved rigidly into the pose's ego frame."""
    seg = network.segments_of_chunks(chunks)
    start = network.seg_start[seg]
    c, s = np.cos(pose.yaw_rad), np.sin(pose.yaw_rad)
    rot = np.array([[c, -s], [s, c]])  # ego = R^T (world - t)  <=>  row-vector form (world - t) @ R
    t = np.array([pose.x_m, pose.y_m])
    p0 = (network.coords[start] - t) @ rot
    p1 = (network.coords[start + 1] - t) @ rot
    return EgoSegments(p0=p0, p1=p1, segment_id=start, parent=network.seg_parent[seg], sd_class=network.seg_class[seg])


def sd_vector_prior(segments: EgoSegments, window: EgoWindow, way_sd_class: np.ndarray) -> VectorPrior:
    """Clip a frame's segments to the window and resample every piece to ``points_per_polyline`` points.

    ``way_sd_class``: [N] int8 SD class of every way piece of the network (``RoadNetwork.sd_class``).

    Returns a present prior, possibly with zero polylines (the window holds no road). Pieces keep their
    way's SD class; a way that leaves and re-enters the window gives several polylines.
    """
    pieces = clip_segments_to_box(
        segments.p0, segments.p1, segments.segment_id, segments.parent, window.half_length_m, window.half_width_m
    )
    p = window.points_per_polyline
    if pieces.count == 0:
        return VectorPrior(points=np.zeros((0, p, 2), np.float32), classes=np.zeros(0, np.int8))
    points, source = resample_split(pieces.coords, pieces.offsets, p, window.max_polyline_length_m)
    classes = np.asarray(way_sd_class, dtype=np.int8)[pieces.parent[source]]
    return VectorPrior(points=points.astype(np.float32), classes=classes)


@dataclass(frozen=True)
class BatchSegments:
    """The candidate road segments of many frames at once, each moved into its own frame's ego frame.

    ``segments``: every frame's segments concatenated (frame f's are rows
    ``frame_offsets[f]:frame_offsets[f+1]``), ``frame_offsets``: [F + 1].
    """

    segments: EgoSegments
    frame_offsets: np.ndarray

    def of_frame(self, f: int) -> EgoSegments:
        """Frame f's segments."""
        a, b = int(self.frame_offsets[f]), int(self.frame_offsets[f + 1])
        s = self.segments
        return EgoSegments(s.p0[a:b], s.p1[a:b], s.segment_id[a:b], s.parent[a:b], s.sd_class[a:b])


def batch_segments(
    network: RoadNetwork, chunk_offsets: np.ndarray, chunks: np.ndarray, positions: np.ndarray,
    x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray,
) -> BatchSegments:
    """:func:`frame_segments` for the frames at ``positions``, in one set of array operations.

    ``chunk_offsets`` / ``chunks``: every frame's candidate chunks (:meth:`RoadNetwork.query_windows`);
    ``x_m``, ``y_m``, ``yaw_rad``: [F_log] poses, indexed by ``positions`` [F].
    """
    positions = np.asarray(positions, dtype=np.int64)
    starts, stops = chunk_offsets[positions], chunk_offsets[positions + 1]
    counts = stops - starts
    idx = np.repeat(starts - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) + np.arange(int(counts.sum()))
    frame_chunks = chunks[idx]
    seg_start = network.chunk_start[frame_chunks]
    seg_len = network.chunk_stop[frame_chunks] - seg_start
    seg_frame_of_chunk = np.repeat(np.arange(positions.size), counts)
    total = int(seg_len.sum())
    seg = np.repeat(seg_start - np.concatenate([[0], np.cumsum(seg_len)[:-1]]), seg_len) + np.arange(total)
    frame = np.repeat(seg_frame_of_chunk, seg_len)
    start = network.seg_start[seg]
    pos = positions[frame]
    c, s = np.cos(yaw_rad[pos]), np.sin(yaw_rad[pos])
    tx, ty = x_m[pos], y_m[pos]

    def to_ego(points: np.ndarray) -> np.ndarray:
        dx, dy = points[:, 0] - tx, points[:, 1] - ty
        return np.column_stack([c * dx + s * dy, c * dy - s * dx])

    segments = EgoSegments(
        p0=to_ego(network.coords[start]),
        p1=to_ego(network.coords[start + 1]),
        segment_id=start,
        parent=network.seg_parent[seg],
        sd_class=network.seg_class[seg],
    )
    frame_offsets = np.searchsorted(frame, np.arange(positions.size + 1)).astype(np.int64)
    return BatchSegments(segments, frame_offsets)


def sd_vector_priors(batch: BatchSegments, window: EgoWindow, way_sd_class: np.ndarray) -> list[VectorPrior]:
    """:func:`sd_vector_prior` of every frame of a batch, clipped and resampled all at once."""
    s = batch.segments
    n_frames = batch.frame_offsets.shape[0] - 1
    frame = np.repeat(np.arange(n_frames), np.diff(batch.frame_offsets))
    stride = int(way_sd_class.shape[0]) + 1
    # A piece never continues across frames: its parent is (frame, way).
    parent = frame * stride + s.parent
    pieces = clip_segments_to_box(s.p0, s.p1, s.segment_id, parent, window.half_length_m, window.half_width_m)
    p = window.points_per_polyline
    if pieces.count:
        points, source = resample_split(pieces.coords, pieces.offsets, p, window.max_polyline_length_m)
        points = points.astype(np.float32)
        parent = pieces.parent[source]
        classes = np.asarray(way_sd_class, dtype=np.int8)[parent % stride]
        piece_frame = parent // stride
    else:
        points = np.zeros((0, p, 2), np.float32)
        classes = np.zeros(0, np.int8)
        piece_frame = np.zeros(0, np.int64)
    bounds = np.searchsorted(piece_frame, np.arange(n_frames + 1))
    return [
        VectorPrior(points=points[a:b], classes=classes[a:b]) for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist())
    ]


@dataclass
class SdSource:
    """A log's OSM roads as the SD priors read them, built once per log (:meth:`for_log`).

    ``network``: the roads in the log's CRS (None where SD is absent for the whole log, with ``reason``);
    ``covered`` [F_log]: whether each frame's window lies inside the extract's coverage;
    ``chunk_offsets`` [F_log + 1] / ``chunks``: each frame's candidate index chunks (one bulk query, the
    window grown by half a line width and a pixel so a road just outside still paints its edge);
    ``description``: the shard metadata about the source.
    """

    frames: LogFrames
    window: EgoWindow
    network: RoadNetwork | None
    reason: str | None
    covered: np.ndarray
    chunk_offsets: np.ndarray
    chunks: np.ndarray
    description: dict[str, Any]
    _last: LastAnswer = field(default_factory=LastAnswer, repr=False)

    @classmethod
    def for_log(cls, context: LogContext) -> "SdSource":
        """The log's SD source, shared by every SD prior of the log."""
        return context.shared("sd", lambda: cls._build(context.config, context.frames))

    @classmethod
    def _build(cls, config: RunConfig, frames: LogFrames) -> "SdSource":
        window, sd = config.window, config.sd
        n = len(frames)
        roads, reason = osm_roads_for_log(config, frames)
        if roads is None:
            empty = np.zeros(0, dtype=np.int64)
            return cls(frames, window, None, reason, np.zeros(n, bool), np.zeros(n + 1, np.int64), empty,
                       {"kind": "absent", "reason": reason})
        network = projected_roads(roads, frames.crs)
        if windows_surely_inside(roads.bounds_lonlat, frames, window):  # no inverse projection needed
            covered = np.ones(n, dtype=bool)
        else:
            covered = sd_coverage(roads.bounds_lonlat, window, frames.crs, frames.x_m, frames.y_m, frames.yaw_rad)
        if not covered.any():
            log.warning(
                "log %s: none of its %d frames lies inside the OSM extract %s (bounds %s); its SD priors are "
                "absent. Check the extract, and that the log's lat/lon are not swapped",
                frames.log_id, n, roads.path.name, [round(b, 5) for b in roads.bounds_lonlat],
            )
        margin_m = sd.line_width_m / 2.0 + window.resolution_m
        corners = window_corners_world(window, frames.x_m, frames.y_m, frames.yaw_rad, margin_m=margin_m)
        offsets, chunks = network.query_windows(corners)
        description: dict[str, Any] = {**roads.describe(), "line_width_m": sd.line_width_m, "antialias": sd.antialias}
        if sd.overpass is not None:
            description["endpoint"] = sd.overpass.split("?", 1)[0]  # never a key in a query
        return cls(frames, window, network, None, covered, offsets, chunks, description)

    def segments(self, positions: np.ndarray) -> tuple[np.ndarray, BatchSegments | None]:
        """(``inside`` [F'] indices into ``positions`` of the frames inside the coverage, their segments).

        The last answer is kept, so the SD vector and SD raster priors of one shard share one gather.
        """
        positions = np.asarray(positions, dtype=np.int64)

        def gather() -> tuple[np.ndarray, BatchSegments | None]:
            inside = np.flatnonzero(self.covered[positions]) if self.network is not None else np.zeros(0, np.int64)
            if not inside.size:
                return inside, None
            f = self.frames
            return inside, batch_segments(self.network, self.chunk_offsets, self.chunks, positions[inside], f.x_m, f.y_m, f.yaw_rad)

        return self._last.get(positions, gather)

    def absent(self, n: int) -> list[Any]:
        """The value of ``n`` frames before any is filled: the log's reason, or outside the coverage."""
        reason = OUTSIDE_COVERAGE if self.network is not None else (self.reason or OUTSIDE_COVERAGE)
        return [Absent(reason)] * n


class SdVectorPrior(Prior):
    """The SD vector prior of one log: OSM roads in the window, clipped, split and resampled."""

    name = "sd"

    def __init__(self, source: SdSource):
        self.source = source

    @staticmethod
    def configured(config: RunConfig) -> bool:
        return config.sd is not None

    @classmethod
    def for_log(cls, context: LogContext) -> "SdVectorPrior":
        return cls(SdSource.for_log(context))

    def describe(self) -> dict[str, Any]:
        return self.source.description

    def extract(self, positions: np.ndarray) -> list[VectorPrior | Absent]:
        """Each frame's :class:`VectorPrior` (points [N, P, 2] float32 ego metres, classes [N] int8)."""
        src = self.source
        out = src.absent(len(positions))
        inside, batch = src.segments(positions)
        if batch is not None:
            for k, v in zip(inside.tolist(), sd_vector_priors(batch, src.window, src.network.sd_class)):
                out[k] = v
        return out
