"""Rotations and pose conventions.

Conventions: see :mod:`app.positioning` (world x east / y north / z up, metres; OpenCV camera
axes; ``R_wc = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, angles in degrees at the API boundary).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

GRAVITY_WORLD: FloatArray = np.array([0.0, 0.0, -1.0])


def rot_x(angle_rad: float) -> FloatArray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> FloatArray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> FloatArray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_ypr(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> FloatArray:
    """``R_wc`` (3, 3) from yaw, pitch, roll in degrees (intrinsic z-y-x)."""
    return rot_z(np.radians(yaw_deg)) @ rot_y(np.radians(pitch_deg)) @ rot_x(np.radians(roll_deg))


def ypr_from_rotation(r_wc: FloatArray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees from ``R_wc`` (3, 3); yaw in (-180, 180]."""
    yaw = np.arctan2(r_wc[1, 0], r_wc[0, 0])
    pitch = np.arcsin(np.clip(-r_wc[2, 0], -1.0, 1.0))
    roll = np.arctan2(r_wc[2, 1], r_wc[2, 2])
    return float(np.degrees(yaw)), float(np.degrees(pitch)), float(np.degrees(roll))


def gravity_in_camera(r_wc: FloatArray) -> FloatArray:
    """Unit gravity vector (3,) in camera axes for a camera with rotation ``R_wc``."""
    return np.asarray(r_wc.T @ GRAVITY_WORLD, dtype=np.float64)


def tilt_from_gravity(gravity_cam: FloatArray) -> FloatArray:
    """Rotation ``R_lc`` (3, 3) from camera axes to a *levelled* frame whose z is up.

    The levelled frame differs from the world frame by a yaw only: ``R_wc = Rz(yaw) @ R_lc``.
    The returned rotation is the one with zero yaw of the camera x axis, so yaw extracted from
    ``Rz(yaw) @ R_lc`` equals ``heading_deg``.
    """
    g = np.asarray(gravity_cam, dtype=np.float64)
    norm = float(np.linalg.norm(g))
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError("gravity_cam must be a finite non-zero vector")
    up_cam = -g / norm  # world +z expressed in camera axes
    # Build R_lc whose third row is up_cam (so R_lc @ up_cam = e_z) and whose first row is
    # the camera x axis projected onto the horizontal plane: zero yaw of the x axis.
    x_cam = np.array([1.0, 0.0, 0.0])
    x_h = x_cam - up_cam * float(up_cam @ x_cam)
    if np.linalg.norm(x_h) < 1e-6:  # camera x axis vertical: fall back to the y axis
        y_cam = np.array([0.0, 1.0, 0.0])
        y_h = y_cam - up_cam * float(up_cam @ y_cam)
        y_h /= np.linalg.norm(y_h)
        x_h = np.cross(y_h, up_cam)
    x_h /= np.linalg.norm(x_h)
    y_h = np.cross(up_cam, x_h)
    # Rows are the levelled axes expressed in camera coordinates.
    return np.vstack([x_h, y_h, up_cam])


@dataclass(frozen=True)
class Pose:
    """Camera pose: ``position`` (3,) in world metres and ``r_wc`` (3, 3)."""

    position: FloatArray
    r_wc: FloatArray

    @classmethod
    def from_ypr(
        cls,
        x: float,
        y: float,
        z: float,
        yaw_deg: float = 0.0,
        pitch_deg: float = 0.0,
        roll_deg: float = 0.0,
    ) -> Pose:
        rotation = rotation_from_ypr(yaw_deg, pitch_deg, roll_deg)
        return cls(np.array([x, y, z], dtype=np.float64), rotation)

    def ypr(self) -> tuple[float, float, float]:
        return ypr_from_rotation(self.r_wc)

    def world_to_camera(self, points_w: FloatArray) -> FloatArray:
        """Points (N, 3) in world -> (N, 3) in camera axes."""
        pts = np.asarray(points_w, dtype=np.float64).reshape(-1, 3)
        return np.asarray((pts - self.position) @ self.r_wc, dtype=np.float64)
