"""The pinhole camera model shared by calibration, rendering and triangulation."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from sarmesh.errors import VisionError
from sarmesh.vision._types import F64Array


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics ``K`` (px), distortion ``dist`` (OpenCV's k1 k2 p1 p2 k3) and pose.

    A world point X (m) maps to the camera frame (OpenCV: x right, y down, z forward) as ``R @ X + t``.
    """

    K: F64Array
    R: F64Array
    t: F64Array
    width: int
    height: int
    dist: F64Array = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self) -> None:
        shapes = (np.shape(self.K), np.shape(self.R), np.shape(self.t))
        if shapes != ((3, 3), (3, 3), (3,)):
            raise VisionError(f"camera needs K 3x3, R 3x3, t (3,), got {shapes}")
        if not (np.isfinite(self.K).all() and np.isfinite(self.R).all() and np.isfinite(self.t).all()):
            raise VisionError("camera parameters must be finite")
        if self.width <= 0 or self.height <= 0:
            raise VisionError(f"camera image size must be positive, got {self.width}x{self.height}")

    @property
    def centre_m(self) -> F64Array:
        """Camera centre in the world frame (m)."""
        return np.asarray(-self.R.T @ self.t, np.float64)

    @property
    def P(self) -> F64Array:
        """3x4 projection matrix ``K [R | t]`` (distortion not included)."""
        return np.asarray(self.K @ np.hstack([self.R, self.t.reshape(3, 1)]), np.float64)

    @property
    def has_distortion(self) -> bool:
        """True when any distortion coefficient is non-zero."""
        return bool(np.any(self.dist != 0))

    def project(self, points_m: F64Array) -> F64Array:
        """Pixels (N, 2) of world points (N, 3), distortion included; points behind give NaN."""
        pts = np.asarray(points_m, np.float64).reshape(-1, 3)
        cam = pts @ self.R.T + self.t
        z = cam[:, 2]
        behind = z <= 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = cam[:, :2] / z[:, None]
        if self.has_distortion:
            xy = self._distort(xy)
        uv = xy @ self.K[:2, :2].T + self.K[:2, 2]
        uv[behind] = np.nan
        return np.asarray(uv, np.float64)

    def _distort(self, xy: F64Array) -> F64Array:
        k1, k2, p1, p2, k3 = (list(self.dist) + [0.0] * 5)[:5]
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], 1)

    def normalised(self, uv: F64Array) -> F64Array:
        """Normalised image coordinates (N, 2) (the paper's U, V in focal-length units), undistorted."""
        pts = np.asarray(uv, np.float64).reshape(-1, 2)
        if self.has_distortion:
            # The iterative variant with a tight criterion: the default 5 iterations leave ~1e-4 errors.
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
            eye = np.eye(3)
            out = cv2.undistortPointsIter(pts.reshape(-1, 1, 2), self.K, self.dist, eye, eye, crit)
            return np.asarray(out.reshape(-1, 2), np.float64)
        return np.asarray((pts - self.K[:2, 2]) @ np.linalg.inv(self.K[:2, :2]).T, np.float64)
