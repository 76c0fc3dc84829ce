"""Pinhole camera with OpenCV lens distortion.

Conventions: OpenCV camera axes (x right, y down, z forward); pixel (u, v) with the origin at the
centre of the top-left pixel; ``dist`` is OpenCV's (k1, k2, p1, p2, k3); timings in microseconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from app.positioning.geometry import FloatArray, Pose

#: Termination of the iterative undistortion: up to 20 iterations or a reprojection change
#: below 1e-10 px.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10)
_UNDISTORT_ITER = getattr(cv2, "undistortPointsIter", None)


@dataclass(frozen=True)
class CameraModel:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))
    row_time_us: float | None = None
    exposure_us: float | None = None

    @property
    def matrix(self) -> FloatArray:
        """Intrinsic matrix K (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> FloatArray:
        coeffs = np.zeros(5)
        given = np.asarray(self.dist, dtype=np.float64).ravel()[:5]
        coeffs[: given.size] = given
        return coeffs

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist_coeffs != 0.0))

    def project(self, points_w: FloatArray, pose: Pose) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Project world points (N, 3) -> pixels (N, 2) and a mask (N,) of points in front."""
        p_c = pose.world_to_camera(points_w)
        in_front = p_c[:, 2] > 1e-9
        z = np.where(in_front, p_c[:, 2], 1.0)
        xn = p_c[:, :2] / z[:, None]
        if self.has_distortion:
            pts, _ = cv2.projectPoints(
                np.column_stack([xn, np.ones(len(xn))]).reshape(-1, 1, 3),
                np.zeros(3),
                np.zeros(3),
                self.matrix,
                self.dist_coeffs,
            )
            uv = pts.reshape(-1, 2)
        else:
            uv = np.column_stack([self.fx * xn[:, 0] + self.cx, self.fy * xn[:, 1] + self.cy])
        return np.asarray(uv, dtype=np.float64), in_front

    def in_image(self, uv: FloatArray, margin_px: float = 0.0) -> NDArray[np.bool_]:
        """Mask (N,) of pixels inside the image, ``margin_px`` away from its border."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        return (
            (uv[:, 0] >= -0.5 + margin_px)
            & (uv[:, 0] <= self.width - 0.5 - margin_px)
            & (uv[:, 1] >= -0.5 + margin_px)
            & (uv[:, 1] <= self.height - 0.5 - margin_px)
        )

    def normalized(self, uv: FloatArray) -> FloatArray:
        """Pixels (N, 2) -> undistorted normalised image coordinates (N, 2).

        With distortion the fixed-point inversion runs to convergence (``UNDISTORT_CRITERIA``:
        ~1e-13 in normalised units for the lenses we use); OpenCV's default stops after 5
        iterations, which is visibly off towards the corners of a strongly distorted lens.
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if self.has_distortion:
            if _UNDISTORT_ITER is not None:  # OpenCV 4.x
                out = _UNDISTORT_ITER(
                    uv, self.matrix, self.dist_coeffs, None, None, UNDISTORT_CRITERIA
                )
            else:  # OpenCV 5 folded undistortPointsIter into undistortPoints
                out = cv2.undistortPoints(
                    uv, self.matrix, self.dist_coeffs, criteria=UNDISTORT_CRITERIA
                )
            return np.asarray(out, dtype=np.float64).reshape(-1, 2)
        uv2 = uv.reshape(-1, 2)
        return np.column_stack([(uv2[:, 0] - self.cx) / self.fx, (uv2[:, 1] - self.cy) / self.fy])

    def bearings(self, uv: FloatArray) -> FloatArray:
        """Pixels (N, 2) -> unit rays (N, 3) in camera axes."""
        xn = self.normalized(uv)
        rays = np.column_stack([xn, np.ones(len(xn))])
        return np.asarray(rays / np.linalg.norm(rays, axis=1, keepdims=True), dtype=np.float64)
