"""The HD vector prior: the dataset map's road boundaries in the ego window, optionally perturbed.

Pure given its source (an :class:`~priorkit.sources.hd_map.HdMap` parsed and indexed once per log): a
shard's work is one bulk index query, one transform, one clip, one split and one resample over all its
frames (:meth:`~priorkit.sources.hd_map.IndexedPolylines.crop_frames`). Following "Mind the map" (as the
UMPE paper does on nuScenes), the prior holds the map's road boundaries only (class 2); dividers and
crossings are what the model must predict.

Perturbation (off by default; :class:`~priorkit.config.HdPerturbation`): per frame a rigid offset
``(dx, dy, dtheta)`` drawn from N(0, sigma) per axis moves the prior in the ego frame
(``p' = R(dtheta) p + (dx, dy)``) before it is clipped, and each polyline is then dropped with
probability ``dropout``. The draw is seeded by (seed, log id, frame index), so it does not depend on the
shard size, the order or number of workers, or the executor. The applied offset is the prior's
``offset`` (the shard's ``hd_offset``), which supervises the model's SE(2) alignment.

:class:`HdSource` is the log's map as the HD prior and the ground truth read it (shared through the
:class:`~priorkit.priors.base.LogContext`, so one unperturbed crop serves both).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from priorkit.config import EgoWindow, HdPerturbation, RunConfig
from priorkit.geometry.polylines import resample_split
from priorkit.priors.base import Absent, LastAnswer, LogContext, Prior, VectorPrior
from priorkit.schemas import ElementClass
from priorkit.sources.hd_loader import load_hd_map
from priorkit.sources.hd_map import FramePieces, HdMap
from priorkit.sources.logs import LogFrames

__all__ = [
    "HdSource",
    "HdVectorPrior",
    "NO_HD_MAP",
    "OUTSIDE_HD_MAP",
    "AT_MAP_CROP",
    "perturbation_rng",
    "perturbation_offset",
]

NO_HD_MAP = "no HD map for this log"
OUTSIDE_HD_MAP = "outside HD map"
#: The reason recorded for the HD prior and ground truth when the window holds a cut of the map's crop.
AT_MAP_CROP = "window reaches the HD map's crop edge"

_BOUNDARY = int(ElementClass.BOUNDARY)


def perturbation_rng(seed: int, log_id: str, frame_index: int) -> np.random.Generator:
    """The generator of one frame's perturbation: a pure function of (seed, log id, frame index)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(log_id.encode("utf-8")), int(frame_index) & 0xFFFFFFFF])


def perturbation_offset(rng: np.random.Generator, perturb: HdPerturbation) -> tuple[float, float, float]:
    """Draw one frame's rigid offset (x_m, y_m, theta_rad) from its generator (the first three normals)."""
    draw = rng.standard_normal(3)
    return (float(draw[0] * perturb.sigma_x_m), float(draw[1] * perturb.sigma_y_m), float(draw[2] * perturb.sigma_theta_rad))


@dataclass
class HdSource:
    """A log's HD map as the HD prior and the ground truth read it, built once per log.

    ``hd_map``: the map (None: the log's dataset has none); ``status`` [F_log]: per frame None where the
    priors can be had, else the reason they are absent (no map; ego outside the map's coverage; the
    window holds a point where the map's crop cuts a lane, which would show the road ending there).
    """

    frames: LogFrames
    window: EgoWindow
    hd_map: HdMap | None
    status: list[str | None]
    _last: LastAnswer = field(default_factory=LastAnswer, repr=False)

    @classmethod
    def for_log(cls, context: LogContext) -> "HdSource":
        """The log's HD source, shared by the HD prior and the ground truth.

        Raises:
            MapError: the map file is malformed (the message names the file and the element).
        """
        return context.shared("hd", lambda: cls._build(context.config, context.frames))

    @classmethod
    def _build(cls, config: RunConfig, frames: LogFrames) -> "HdSource":
        return cls.from_map(load_hd_map(frames, config.hd), config.window, frames)

    @classmethod
    def from_map(cls, hd_map: HdMap | None, window: EgoWindow, frames: LogFrames) -> "HdSource":
        """The source of ``frames`` over an already loaded map (None: the log has no HD map)."""
        if hd_map is None:
            return cls(frames, window, None, [NO_HD_MAP] * len(frames))
        inside = np.atleast_1d(hd_map.contains(frames.x_m, frames.y_m))
        clear = hd_map.windows_clear_of_cuts(frames.x_m, frames.y_m, frames.yaw_rad, window.half_length_m, window.half_width_m)
        status = [None if ok else OUTSIDE_HD_MAP for ok in inside.tolist()]
        for i in np.flatnonzero(inside & ~clear).tolist():
            status[i] = AT_MAP_CROP
        return cls(frames, window, hd_map, status)

    def present(self, positions: np.ndarray) -> tuple[list[Any], np.ndarray]:
        """(each frame's ``Absent`` or None, indices into ``positions`` of the frames that have the map)."""
        values = [None if self.status[i] is None else Absent(self.status[i]) for i in positions.tolist()]
        return values, np.asarray([k for k, v in enumerate(values) if v is None], dtype=np.int64)

    def crop(self, positions: np.ndarray) -> FramePieces:
        """Every element seen from the frames at ``positions`` (unperturbed), clipped to the window.

        The last answer is kept, so the HD prior and the ground truth of one shard share one crop.
        """
        positions = np.asarray(positions, dtype=np.int64)
        f, w = self.frames, self.window
        return self._last.get(
            positions,
            lambda: self.hd_map.elements.crop_frames(
                f.x_m[positions], f.y_m[positions], f.yaw_rad[positions], w.half_length_m, w.half_width_m
            ),
        )

    def describe(self) -> dict[str, Any] | None:
        """The map's description (None: no map)."""
        return None if self.hd_map is None else self.hd_map.describe()


class HdVectorPrior(Prior):
    """The HD prior of one log (road boundaries, class 2), optionally perturbed (see the module)."""

    name = "hd"

    def __init__(self, source: HdSource, perturb: HdPerturbation | None = None):
        self.source = source
        self.perturb = perturb

    @staticmethod
    def configured(config: RunConfig) -> bool:
        return config.hd is not None

    @classmethod
    def for_log(cls, context: LogContext) -> "HdVectorPrior":
        """The HD prior of a log (the perturbation settings were checked when the config was built).

        Raises:
            MapError: the log's map file is malformed.
        """
        return cls(HdSource.for_log(context), context.config.hd.perturb)

    def extract(self, positions: np.ndarray) -> list[VectorPrior | Absent]:
        """Each frame's prior: points [N, P, 2] float32 ego-frame metres, classes [N] int8 (all 2), and
        ``offset`` (x_m, y_m, theta_rad) where perturbed; or :class:`Absent` with the reason."""
        src, w = self.source, self.source.window
        positions = np.asarray(positions, dtype=np.int64)
        out, have = src.present(positions)
        if have.size == 0:
            return out
        sel = positions[have]
        rngs: list[np.random.Generator] = []
        offsets: list[tuple[float, float, float] | None] = [None] * sel.size
        if self.perturb is None:
            pieces = src.crop(positions)
            pieces = pieces.select(src.hd_map.elements.classes[pieces.polyline] == _BOUNDARY)
            # The crop covered every position; keep the frames that have the map.
            frame_offsets = pieces.frame_offsets
            bounds = np.stack([frame_offsets[have], frame_offsets[have + 1]], axis=1)
        else:
            p, f = self.perturb, src.frames
            rngs = [perturbation_rng(p.seed, src.hd_map.log_id, int(fi)) for fi in f.frame_index[sel].tolist()]
            offsets = [perturbation_offset(r, p) for r in rngs]
            pieces = src.hd_map.elements.crop_frames(
                f.x_m[sel], f.y_m[sel], f.yaw_rad[sel], w.half_length_m, w.half_width_m,
                classes=(_BOUNDARY,), offsets=np.asarray(offsets, dtype=np.float64),
            )
            bounds = np.stack([pieces.frame_offsets[:-1], pieces.frame_offsets[1:]], axis=1)
        points, source = resample_split(pieces.coords, pieces.offsets, w.points_per_polyline, w.max_polyline_length_m)
        points = points.astype(np.float32)
        # Parts of pieces [a, b) are those whose source piece lies in [a, b): source is ascending.
        part_bounds = np.searchsorted(source, bounds)
        for j, k in enumerate(have.tolist()):
            a, b = part_bounds[j].tolist()
            pts = points[a:b]
            if rngs and self.perturb.dropout > 0 and pts.shape[0]:
                pts = pts[rngs[j].random(pts.shape[0]) >= self.perturb.dropout]
            classes = np.full(pts.shape[0], _BOUNDARY, dtype=np.int8)
            out[k] = VectorPrior(points=np.ascontiguousarray(pts), classes=classes, offset=offsets[j])
        return out

    def describe(self) -> dict[str, Any]:
        """JSON-able description for shard metadata (source, definition, perturbation, attribution)."""
        p = self.perturb
        hd_map = self.source.hd_map
        out: dict[str, Any] = {
            "kind": "hd-vector",
            "definition": "road boundaries only (class 2): outline rings of the map's merged road polygons, "
            "clipped to the window as lines, resampled to points_per_polyline points",
            "perturbation": None
            if p is None
            else {
                "sigma_x_m": p.sigma_x_m,
                "sigma_y_m": p.sigma_y_m,
                "sigma_theta_rad": p.sigma_theta_rad,
                "dropout": p.dropout,
                "seed": p.seed,
                "seeded_by": "(seed, log_id, frame_index)",
                "applied": "p' = R(theta) p + (x, y) in the ego frame, before clipping; then dropout",
            },
        }
        if hd_map is None:
            out.update({"map": None, "attribution": []})
        else:
            out.update({"map": hd_map.describe(), "attribution": list(hd_map.attribution)})
        return out
