"""Run the batched priors on hand-made poses: the tests' bridge from a Pose to the Prior interface.

The priors extract a log's frames by position; here a list of poses becomes a small log of its own.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from priorkit.config import EgoWindow, HdPerturbation
from priorkit.geometry.pose import Pose
from priorkit.geometry.projection import LogCRS, transverse_mercator_crs
from priorkit.priors.ground_truth import GroundTruthPrior
from priorkit.priors.hd_vector import HdSource, HdVectorPrior
from priorkit.sources.hd_map import HdMap
from priorkit.sources.logs import LogFrames


def frames_of(poses: Sequence[Pose], crs: LogCRS | None = None, log_id: str = "poses") -> LogFrames:
    """A LogFrames holding exactly ``poses`` (positions 0..n-1)."""
    crs = crs if crs is not None else transverse_mercator_crs(0.0, 0.0)

    def col(name: str, dtype: Any) -> np.ndarray:
        return np.asarray([getattr(p, name) for p in poses], dtype=dtype)

    return LogFrames(
        log_id=log_id,
        source_path=Path(log_id),
        crs=crs,
        frame_index=col("frame_index", np.int64),
        timestamp_ns=col("timestamp_ns", np.int64),
        x_m=col("x_m", np.float64),
        y_m=col("y_m", np.float64),
        yaw_rad=col("yaw_rad", np.float64),
        lon_deg=col("lon_deg", np.float64),
        lat_deg=col("lat_deg", np.float64),
        split=np.full(len(poses), None, dtype=object),
    )


def hd_prior(hd_map: HdMap | None, window: EgoWindow, poses: Sequence[Pose] = (), perturb: HdPerturbation | None = None) -> HdVectorPrior:
    """The HD prior of ``poses`` over ``hd_map`` (log id: the map's)."""
    frames = frames_of(poses, log_id=hd_map.log_id if hd_map is not None else "poses")
    return HdVectorPrior(HdSource.from_map(hd_map, window, frames), perturb)


def hd_many(hd_map: HdMap | None, window: EgoWindow, poses: Sequence[Pose], perturb: HdPerturbation | None = None) -> list[tuple[Any, Any]]:
    """(value, offset) of every pose, extracted as one batch."""
    values = hd_prior(hd_map, window, poses, perturb).extract(np.arange(len(poses)))
    return [(v, getattr(v, "offset", None)) for v in values]


def hd_one(hd_map: HdMap | None, window: EgoWindow, pose: Pose, perturb: HdPerturbation | None = None) -> tuple[Any, Any]:
    """(value, offset) of one pose."""
    return hd_many(hd_map, window, [pose], perturb)[0]


def gt_prior(hd_map: HdMap | None, window: EgoWindow, poses: Sequence[Pose] = ()) -> GroundTruthPrior:
    """The ground truth of ``poses`` over ``hd_map``."""
    return GroundTruthPrior(HdSource.from_map(hd_map, window, frames_of(poses)))


def gt_many(hd_map: HdMap | None, window: EgoWindow, poses: Sequence[Pose]) -> list[Any]:
    """The ground truth of every pose, extracted as one batch."""
    return gt_prior(hd_map, window, poses).extract(np.arange(len(poses)))


def gt_one(hd_map: HdMap | None, window: EgoWindow, pose: Pose) -> Any:
    """The ground truth of one pose."""
    return gt_many(hd_map, window, [pose])[0]
