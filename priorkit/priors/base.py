"""What every prior returns: a value, or :class:`Absent` with the reason. Pure data, no I/O.

A prior that could not be had (outside the source's coverage, no tile, no HD map, source not configured)
is absent, never filled with zeros and called present.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Absent", "Pose", "VectorPrior", "ElementSet", "EncodedImage", "NOT_CONFIGURED", "PRIOR_NAMES"]

#: The priors in the paper's order, wherever an order is needed (``present`` [B, 4] follows it).
PRIOR_NAMES: tuple[str, ...] = ("hd", "sd", "satellite", "sd_raster")

#: The reason recorded for a prior whose config section is missing.
NOT_CONFIGURED = "not configured"


@dataclass(frozen=True)
class Absent:
    """A prior (or the ground truth) that this frame does not have, and why (one short phrase)."""

    reason: str


@dataclass(frozen=True)
class Pose:
    """One frame's ego pose in its log's metric CRS (and in WGS84).

    ``x_m``, ``y_m``: ego position in the log CRS, metres; ``yaw_rad``: counter-clockwise from the CRS's
    +x axis; ``lon_deg``, ``lat_deg``: the same position in WGS84.
    """

    frame_index: int
    timestamp_ns: int
    x_m: float
    y_m: float
    yaw_rad: float
    lon_deg: float
    lat_deg: float


@dataclass(frozen=True)
class VectorPrior:
    """Resampled polylines in the ego frame.

    ``points``: [N, P, 2] float32 metres (x forward, y left), P = ``EgoWindow.points_per_polyline``.
    ``classes``: [N] int8 class index (SD classes for the SD prior, map-element classes for the HD prior).
    N may be 0: the prior is present and the window holds nothing.
    """

    points: np.ndarray
    classes: np.ndarray

    @property
    def count(self) -> int:
        """Number of polylines N."""
        return int(self.classes.shape[0])


@dataclass(frozen=True)
class ElementSet:
    """Clipped but not resampled map elements (the ground truth), as coordinates + offsets.

    ``coords``: [V, 2] float32 ego-frame metres. ``offsets``: [M + 1] int64, element m is the polyline
    ``coords[offsets[m]:offsets[m+1]]`` (an element that leaves and re-enters the window is several
    elements). ``classes``: [M] int8 map-element class (0 divider, 1 ped_crossing, 2 boundary).
    """

    coords: np.ndarray
    offsets: np.ndarray
    classes: np.ndarray

    @property
    def count(self) -> int:
        """Number of elements M."""
        return int(self.classes.shape[0])


@dataclass(frozen=True)
class EncodedImage:
    """An encoded H x W x 3 RGB image (``encoding``: "png" or "jpeg")."""

    data: bytes
    encoding: str
