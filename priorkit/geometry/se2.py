"""Rigid motions of the plane and the yaw of scalar-first quaternions. Pure NumPy, no I/O."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SE2", "yaw_from_quaternion_wxyz", "world_to_ego", "wrap_angle"]


def wrap_angle(theta_rad: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi), radians."""
    return (np.asarray(theta_rad) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class SE2:
    """A rigid motion ``p' = R(theta) p + t`` of the plane.

    Named by the frames it maps between, as in av2-api: ``city_SE2_ego`` takes ego-frame points to the
    city frame (its translation is the ego position in the city, its angle the ego yaw).
    """

    x_m: float = 0.0
    y_m: float = 0.0
    theta_rad: float = 0.0

    @property
    def rotation(self) -> np.ndarray:
        """The rotation matrix R(theta), [2, 2]."""
        c, s = np.cos(self.theta_rad), np.sin(self.theta_rad)
        return np.array([[c, -s], [s, c]])

    @property
    def translation(self) -> np.ndarray:
        """The translation t, [2] metres."""
        return np.array([self.x_m, self.y_m])

    def transform_points(self, points_xy: np.ndarray) -> np.ndarray:
        """Apply the motion to points [..., 2] (metres); returns float64 [..., 2]."""
        p = np.asarray(points_xy, dtype=np.float64)
        return p @ self.rotation.T + self.translation

    def inverse(self) -> "SE2":
        """The inverse motion: ``ego_SE2_city`` from ``city_SE2_ego``."""
        c, s = np.cos(self.theta_rad), np.sin(self.theta_rad)
        return SE2(
            x_m=float(-(c * self.x_m + s * self.y_m)),
            y_m=float(s * self.x_m - c * self.y_m),
            theta_rad=float(-self.theta_rad),
        )

    def compose(self, other: "SE2") -> "SE2":
        """``self ∘ other``: apply ``other`` first, then ``self`` (``a_SE2_c = a_SE2_b.compose(b_SE2_c)``)."""
        t = self.transform_points(other.translation)
        return SE2(x_m=float(t[0]), y_m=float(t[1]), theta_rad=float(wrap_angle(self.theta_rad + other.theta_rad)))


def yaw_from_quaternion_wxyz(
    qw: np.ndarray, qx: np.ndarray, qy: np.ndarray, qz: np.ndarray
) -> np.ndarray:
    """Yaw (rotation about +z, counter-clockwise, radians in [-pi, pi]) of scalar-first quaternions.

    Argoverse 2 stores ``city_SE3_egovehicle`` rotations scalar-first (qw, qx, qy, qz); scipy's are
    scalar-last. The quaternions need not be normalised. Returns an array of the inputs' shape.
    """
    qw, qx, qy, qz = (np.asarray(q, dtype=np.float64) for q in (qw, qx, qy, qz))
    return np.arctan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)


def world_to_ego(points_xy: np.ndarray, ego_x_m: float, ego_y_m: float, yaw_rad: float) -> np.ndarray:
    """Move world-frame points [..., 2] into the ego frame of a pose (x, y, yaw): ``R(yaw)^T (p - t)``."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    p = np.asarray(points_xy, dtype=np.float64)
    dx = p[..., 0] - ego_x_m
    dy = p[..., 1] - ego_y_m
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)
