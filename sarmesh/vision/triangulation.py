"""Least-squares triangulation of homologous points (the paper's eq. 4-7), vectorised, and its covariance.

For each view with rotation R, centre S and normalised image coordinates (U, V) of a point M:

    (r₁ − U r₃) · M = (r₁ − U r₃) · S        (r₂ − V r₃) · M = (r₂ − V r₃) · S

(rᵢ the rows of R; the paper writes L = R S). Stacking both views gives A M = B with A 4x3, and
M = (AᵀA)⁻¹ AᵀB (eq. 7). All N points are solved at once as a batch of 3x3 systems.
"""

from __future__ import annotations

import cv2
import numpy as np

from sarmesh.errors import VisionError
from sarmesh.vision._types import F64Array
from sarmesh.vision.camera import PinholeCamera


def _check_points(uv: F64Array, name: str) -> F64Array:
    pts = np.asarray(uv, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise VisionError(f"{name} must be (N, 2) pixels, got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise VisionError(f"{name} contains NaN or infinite pixels")
    return pts


def _rows(camera: PinholeCamera, uv: F64Array) -> tuple[F64Array, F64Array]:
    UV = camera.normalised(uv)
    r1, r2, r3 = camera.R
    a1 = r1[None, :] - UV[:, :1] * r3[None, :]
    a2 = r2[None, :] - UV[:, 1:] * r3[None, :]
    S = camera.centre_m
    return np.stack([a1, a2], 1), np.stack([a1 @ S, a2 @ S], 1)


def triangulate(left: PinholeCamera, right: PinholeCamera, uv_left: F64Array, uv_right: F64Array) -> F64Array:
    """World points (N, 3) (m) of N homologous pixel pairs, by eq. 7."""
    a = _check_points(uv_left, "left points")
    b = _check_points(uv_right, "right points")
    if a.shape != b.shape:
        raise VisionError(f"homologous point sets differ in size: {a.shape} vs {b.shape}")
    if len(a) == 0:
        return np.zeros((0, 3))
    AL, BL = _rows(left, a)
    AR, BR = _rows(right, b)
    A = np.concatenate([AL, AR], 1)  # (N, 4, 3)
    B = np.concatenate([BL, BR], 1)  # (N, 4)
    AtA = np.matmul(A.transpose(0, 2, 1), A)
    AtB = np.matmul(A.transpose(0, 2, 1), B[..., None])[..., 0]
    return _solve3(AtA, AtB)


def _solve3(M: F64Array, b: F64Array) -> F64Array:
    """Batched 3x3 solve by the adjugate (faster than LAPACK for many tiny systems)."""
    c0 = np.cross(M[:, 1], M[:, 2])
    c1 = np.cross(M[:, 2], M[:, 0])
    c2 = np.cross(M[:, 0], M[:, 1])
    det = np.einsum("ni,ni->n", M[:, 0], c0)
    scale = np.abs(M).max(axis=(1, 2)) ** 3
    if np.any(np.abs(det) <= 1e-12 * scale):
        raise VisionError("degenerate triangulation (rays parallel: zero baseline or points at infinity)")
    # M symmetric: inverse = [c0 c1 c2] / det.
    inv = np.stack([c0, c1, c2], axis=2) / det[:, None, None]
    return np.asarray(np.matmul(inv, b[..., None])[..., 0], np.float64)


def triangulate_dlt(left: PinholeCamera, right: PinholeCamera, uv_left: F64Array, uv_right: F64Array) -> F64Array:
    """The same points by ``cv2.triangulatePoints`` (homogeneous DLT), for cross-checks and baselines."""
    a = _check_points(uv_left, "left points")
    b = _check_points(uv_right, "right points")
    if len(a) == 0:
        return np.zeros((0, 3))
    # Undistort to normalised coordinates, then use [R | t] so distortion is handled like triangulate().
    PL = np.hstack([left.R, left.t.reshape(3, 1)])
    PR = np.hstack([right.R, right.t.reshape(3, 1)])
    X = cv2.triangulatePoints(PL, PR, left.normalised(a).T.copy(), right.normalised(b).T.copy())
    return np.asarray((X[:3] / X[3]).T, np.float64)


def covariance(left: PinholeCamera, right: PinholeCamera, points_m: F64Array, sigma_px: float = 0.5) -> F64Array:
    """First-order 3x3 covariances (N, 3, 3) (m²) of triangulated points for isotropic pixel noise.

    Σ = σ² (JᵀJ)⁻¹ with J (4x3) the derivative of both views' pixel projections at the point; it
    grows with depth squared along the viewing direction, as stereo geometry dictates.
    """
    X = np.asarray(points_m, np.float64).reshape(-1, 3)
    blocks = []
    for cam in (left, right):
        c = X @ cam.R.T + cam.t
        z = c[:, 2]
        if np.any(z <= 0):
            raise VisionError("cannot compute covariance for a point behind a camera")
        fx, fy = cam.K[0, 0], cam.K[1, 1]
        # d(u, v)/d(cam) then chain with R: d(cam)/dX = R.
        du = np.stack([fx / z, np.zeros_like(z), -fx * c[:, 0] / z**2], 1)
        dv = np.stack([np.zeros_like(z), fy / z, -fy * c[:, 1] / z**2], 1)
        blocks.append(np.stack([du @ cam.R, dv @ cam.R], 1))
    J = np.concatenate(blocks, 1)
    JtJ = np.einsum("nki,nkj->nij", J, J)
    return np.asarray(sigma_px**2 * np.linalg.inv(JtJ), np.float64)
