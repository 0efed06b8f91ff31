"""The HD vector prior: the dataset map's road boundaries in the ego window, optionally perturbed.

Pure given its source (an :class:`~priorkit.sources.hd_map.HdMap` parsed and indexed once per log): a
frame's work is one index query, a transform, a clip and a resample. Following "Mind the map" (as the
UMPE paper does on nuScenes), the prior holds the map's road boundaries only (class 2); dividers and
crossings are what the model must predict.

Perturbation (off by default; :class:`~priorkit.config.HdPerturbation`): per frame a rigid offset
``(dx, dy, dtheta)`` drawn from N(0, sigma) per axis moves the prior in the ego frame
(``p' = R(dtheta) p + (dx, dy)``) before it is clipped, and each polyline is then dropped with
probability ``dropout``. The draw is seeded by (seed, log id, frame index), so it does not depend on the
order or number of workers. The applied offset is returned so the shard's ``hd_offset`` can supervise
the model's SE(2) alignment.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from priorkit.config import EgoWindow, HdPerturbation
from priorkit.errors import ConfigError
from priorkit.geometry.polylines import resample_pieces
from priorkit.priors.base import Absent, Pose, VectorPrior
from priorkit.schemas import ElementClass
from priorkit.sources.hd_map import HdMap

__all__ = ["HdPrior", "NO_HD_MAP", "OUTSIDE_HD_MAP", "perturbation_rng"]

NO_HD_MAP = "no HD map for this log"
OUTSIDE_HD_MAP = "outside HD map"

_BOUNDARY = (int(ElementClass.BOUNDARY),)


def perturbation_rng(seed: int, log_id: str, frame_index: int) -> np.random.Generator:
    """The generator of one frame's perturbation: a pure function of (seed, log id, frame index)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(log_id.encode("utf-8")), int(frame_index) & 0xFFFFFFFF])


@dataclass(frozen=True)
class HdPrior:
    """The HD prior of one log. Build with :meth:`for_log`, then call :meth:`extract` per frame."""

    hd_map: HdMap | None
    window: EgoWindow
    perturb: HdPerturbation | None = None

    @classmethod
    def for_log(cls, hd_map: HdMap | None, window: EgoWindow, perturb: HdPerturbation | None = None) -> "HdPrior":
        """The prior of a log whose map is ``hd_map`` (None: the log has no HD map; every frame is absent).

        Raises:
            ConfigError: a perturbation sigma is negative or not finite, or dropout is outside [0, 1].
        """
        if perturb is not None:
            for name in ("sigma_x_m", "sigma_y_m", "sigma_theta_rad"):
                value = getattr(perturb, name)
                if not (math.isfinite(value) and value >= 0):
                    raise ConfigError(f"[hd.perturb] {name} must be a finite number >= 0, got {value!r}")
            if not 0.0 <= perturb.dropout <= 1.0:
                raise ConfigError(f"[hd.perturb] dropout must be within [0, 1], got {perturb.dropout!r}")
        return cls(hd_map=hd_map, window=window, perturb=perturb)

    def extract(self, pose: Pose) -> tuple[VectorPrior | Absent, tuple[float, float, float] | None]:
        """The prior of one frame and the rigid offset applied to it.

        Returns:
            (``VectorPrior`` with points [N, P, 2] float32 ego-frame metres and classes [N] int8, all 2)
            or ``Absent(reason)``; and the applied offset (x_m, y_m, theta_rad) in the ego frame, None when
            the prior is not perturbed (or absent).
        """
        hd = self.hd_map
        if hd is None:
            return Absent(NO_HD_MAP), None
        if not hd.contains(pose.x_m, pose.y_m):
            return Absent(OUTSIDE_HD_MAP), None
        offset: tuple[float, float, float] | None = None
        rng = None
        if self.perturb is not None:
            p = self.perturb
            rng = perturbation_rng(p.seed, hd.log_id, pose.frame_index)
            draw = rng.standard_normal(3)
            offset = (float(draw[0] * p.sigma_x_m), float(draw[1] * p.sigma_y_m), float(draw[2] * p.sigma_theta_rad))
        w = self.window
        pieces = hd.elements.crop(
            pose.x_m, pose.y_m, pose.yaw_rad, w.half_length_m, w.half_width_m, classes=_BOUNDARY, offset=offset
        )
        points = resample_pieces(pieces.coords, pieces.offsets, w.points_per_polyline).astype(np.float32)
        if rng is not None and self.perturb.dropout > 0 and points.shape[0]:
            keep = rng.random(points.shape[0]) >= self.perturb.dropout
            points = points[keep]
        classes = np.full(points.shape[0], int(ElementClass.BOUNDARY), dtype=np.int8)
        return VectorPrior(points=np.ascontiguousarray(points), classes=classes), offset

    def describe(self) -> dict[str, Any]:
        """JSON-able description for shard metadata (source, definition, perturbation, attribution)."""
        p = self.perturb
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
        if self.hd_map is None:
            out.update({"map": None, "attribution": []})
        else:
            out.update({"map": self.hd_map.describe(), "attribution": list(self.hd_map.attribution)})
        return out
