"""A calibrated rig's constants, computed once, and the lean batched geometry of the per-frame hot path.

:class:`RigGeometry` holds F, the inverse intrinsics, rotations and centres of both cameras, so a frame
pays for none of them again; its methods compute the same quantities as
:func:`~sarmesh.vision.object_matching.epipolar_distances`,
:func:`~sarmesh.vision.triangulation.triangulate` (the paper's eq. 7) and
:func:`~sarmesh.vision.triangulation.covariance`, with fewer temporaries. Distorted cameras
undistort through OpenCV exactly like :meth:`PinholeCamera.normalised`.
"""

from __future__ import annotations

import numpy as np

from sarmesh.errors import VisionError
from sarmesh.vision._types import F64Array
from sarmesh.vision.calibration import StereoCalibration
from sarmesh.vision.camera import PinholeCamera

# Symmetric 3x3 matrices as their 9 entries row-major (a b c / b d e / c e f): the six distinct
# cofactors A = d·f − e·e, B = c·e − b·f, C = b·e − c·d, D = a·f − c·c, E = b·c − a·e, F = a·d − b·b
# are _P·_Q − _R·_S by entry index, and _FULL lays them out as the full adjugate.
_P = np.array([4, 2, 1, 0, 1, 0])
_Q = np.array([8, 5, 5, 8, 2, 4])
_R = np.array([5, 1, 2, 2, 0, 1])
_S = np.array([5, 8, 4, 2, 5, 1])
_FULL = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])


def _cofactors(Mt: F64Array) -> tuple[F64Array, F64Array]:
    """Cofactors (6, N) and determinants (N,) of symmetric 3x3 matrices given entry-major, ``Mt`` (9, N):
    a few whole-row operations instead of dozens of strided ones (N is small on the hot path)."""
    cof = Mt[_P] * Mt[_Q]
    cof -= Mt[_R] * Mt[_S]
    det = Mt[0] * cof[0]
    det += Mt[1] * cof[1]
    det += Mt[2] * cof[2]
    return cof, det


class _View:
    def __init__(self, cam: PinholeCamera) -> None:
        self.cam = cam
        self.R = np.asarray(cam.R, np.float64)
        self.t = np.asarray(cam.t, np.float64)
        self.centre = cam.centre_m
        self.kinv_t = np.linalg.inv(cam.K[:2, :2]).T
        self.pp = cam.K[:2, 2].copy()
        self.fx, self.fy = float(cam.K[0, 0]), float(cam.K[1, 1])
        self.distorted = cam.has_distortion

    def normalised(self, uv: F64Array) -> F64Array:
        if self.distorted:
            return self.cam.normalised(uv)
        return np.asarray((uv - self.pp) @ self.kinv_t, np.float64)


class RigGeometry:
    """Precomputed geometry of one :class:`StereoCalibration`."""

    def __init__(self, calib: StereoCalibration) -> None:
        self.calib = calib
        self.F = calib.F
        self.F_T = np.ascontiguousarray(self.F.T)
        self.views = (_View(calib.left), _View(calib.right))
        # Eq. 7's normal equations are quadratic in each view's (U, V): with features
        # [1, U_L, V_L, U_L², V_L², U_R, V_R, U_R², V_R²], AᵀA (9 entries) and AᵀB (3) are one matmul.
        tri = np.zeros((9, 12))
        # The covariance's JᵀJ likewise, with features [wx, wx·x, wx·x², wy, wy·y, wy·y²] per view
        # (x, y normalised camera coordinates of the point, wx = (fx/z)², wy = (fy/z)²).
        cov = np.zeros((12, 9))
        for v, view in enumerate(self.views):
            r1, r2, r3 = view.R
            s1, s2, s3 = view.R @ view.centre
            o = 1 + 4 * v
            tri[0] += np.concatenate([(np.outer(r1, r1) + np.outer(r2, r2)).ravel(), r1 * s1 + r2 * s2])
            tri[o] += np.concatenate([-(np.outer(r1, r3) + np.outer(r3, r1)).ravel(), -(r3 * s1 + r1 * s3)])
            tri[o + 1] += np.concatenate([-(np.outer(r2, r3) + np.outer(r3, r2)).ravel(), -(r3 * s2 + r2 * s3)])
            tri[o + 2] += np.concatenate([np.outer(r3, r3).ravel(), r3 * s3])
            tri[o + 3] += np.concatenate([np.outer(r3, r3).ravel(), r3 * s3])
            c = 6 * v
            cov[c] = np.outer(r1, r1).ravel()
            cov[c + 1] = -(np.outer(r1, r3) + np.outer(r3, r1)).ravel()
            cov[c + 2] = np.outer(r3, r3).ravel()
            cov[c + 3] = np.outer(r2, r2).ravel()
            cov[c + 4] = -(np.outer(r2, r3) + np.outer(r3, r2)).ravel()
            cov[c + 5] = np.outer(r3, r3).ravel()
        self._tri = tri
        self._cov = cov
        self._R_both_T = np.ascontiguousarray(np.vstack([v.R for v in self.views]).T)  # (3, 6)
        self._t_both = np.concatenate([v.t.reshape(3) for v in self.views])
        self._f2 = np.array([[v.fx**2, v.fy**2] for v in self.views])  # (view, axis)

    def epipolar_all(self, uv_left: F64Array, uv_right: F64Array) -> F64Array:
        """Distance (px) of every right point to every left point's epipolar line, (n, m)."""
        lines = uv_left @ self.F_T[:2] + self.F_T[2]
        num = np.abs(lines[:, :2] @ uv_right.T + lines[:, 2:])
        return np.asarray(num / np.hypot(lines[:, 0], lines[:, 1])[:, None], np.float64)

    def epipolar_paired(self, uv_left: F64Array, uv_right: F64Array) -> F64Array:
        """Distance (px) of each right point to its own left point's epipolar line, (n,)."""
        lines = uv_left @ self.F_T[:2] + self.F_T[2]
        num = np.abs(np.einsum("ij,ij->i", lines[:, :2], uv_right) + lines[:, 2])
        return np.asarray(num / np.hypot(lines[:, 0], lines[:, 1]), np.float64)

    def triangulate(self, uv_left: F64Array, uv_right: F64Array, *, strict: bool = True) -> F64Array:
        """Points (N, 3) (m, left frame) by eq. 7, M = (AᵀA)⁻¹AᵀB; inputs must be finite (N, 2).

        ``strict`` raises :class:`VisionError` on a degenerate system; otherwise its row is NaN.
        """
        n = len(uv_left)
        feats = np.empty((n, 9))
        feats[:, 0] = 1.0
        feats[:, 1:3] = self.views[0].normalised(uv_left)
        feats[:, 5:7] = self.views[1].normalised(uv_right)
        np.multiply(feats[:, 1:3], feats[:, 1:3], out=feats[:, 3:5])
        np.multiply(feats[:, 5:7], feats[:, 5:7], out=feats[:, 7:9])
        normal = (feats @ self._tri).T.copy()  # (12, n): AᵀA row-major, then AᵀB
        cof, det = _cofactors(normal[:9])
        scale = np.maximum.reduce(np.abs(normal[:9]), axis=0) ** 3
        bad = np.abs(det) <= 1e-12 * scale
        if bad.any():
            if strict:
                raise VisionError("degenerate triangulation (rays parallel: zero baseline or points at infinity)")
            det = np.where(bad, np.nan, det)
        # M = adj(AᵀA) AᵀB / det, summed over j in order as a row-by-row product would.
        adj = cof[_FULL].reshape(3, 3, n)
        adj *= normal[None, 9:]
        out = np.add.reduce(adj, axis=1)
        out /= det
        return np.ascontiguousarray(out.T)

    def depths_all(self, uv_left: F64Array, uv_right: F64Array) -> F64Array:
        """Left-camera depth (m) of every (left, right) combination, (n, m); NaN where degenerate."""
        n, m = len(uv_left), len(uv_right)
        X = self.triangulate(np.repeat(uv_left, m, axis=0), np.tile(uv_right, (n, 1)), strict=False)
        return np.asarray(X[:, 2].reshape(n, m), np.float64)

    def covariance(self, points_m: F64Array, sigma_px: float) -> F64Array:
        """First-order covariances (N, 3, 3) (m²), as :func:`~sarmesh.vision.triangulation.covariance`."""
        n = len(points_m)
        cam = (points_m @ self._R_both_T + self._t_both).reshape(n, 2, 3)  # both views' camera coordinates
        z = cam[:, :, 2:]
        if (z <= 0).any():
            raise VisionError("cannot compute covariance for a point behind a camera")
        q = cam[:, :, :2] / z  # (n, view, axis): x, y normalised
        # Features (n, view, axis, power): w, w·q, w·q² with w = (f/z)² per view and axis.
        feats = np.empty((n, 2, 2, 3))
        np.divide(self._f2, z * z, out=feats[..., 0])
        np.multiply(feats[..., 0], q, out=feats[..., 1])
        np.multiply(feats[..., 1], q, out=feats[..., 2])
        JtJ = (feats.reshape(n, 12) @ self._cov).T.copy()  # (9, n)
        cof, det = _cofactors(JtJ)
        inv = cof[_FULL]
        inv *= sigma_px**2 / det
        return np.ascontiguousarray(inv.T).reshape(n, 3, 3)
