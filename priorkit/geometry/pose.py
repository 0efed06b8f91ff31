"""One frame's ego pose: the value that frame sources produce and priors consume. Pure data, no I/O.

It lives in ``geometry`` so that ``sources`` (which make poses) and ``priors`` (which use them) both
import it without importing each other.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Pose"]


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
