"""Stereo calibration: intrinsics and extrinsics, F and E, rectification, and the calibration file.

Conventions (OpenCV's): the world frame is the left camera's; a left-camera point X maps to the right
camera as ``R @ X + T``; ``E = [T]x R`` and ``F = K_R^-T E K_L^-1`` satisfy ``x_R^T F x_L = 0``. The
paper writes the same constraint as ``W_L F' W_R = 0`` with b the right camera's position, i.e. its F'
is our F transposed, and its B R is our E up to the sign and frame of b.

Two ways to calibrate:

* :func:`calibrate_checkerboard` - OpenCV's checkerboard calibration of each camera, then
  ``cv2.stereoCalibrate`` for R, T (and E, F) with the intrinsics fixed;
* :func:`calibrate_known_positions` - the paper's simple scheme: both camera centres are measured
  and the optical axes are nearly parallel to Z (small rotation, taken as zero), so each camera's
  α, β, u₀, v₀ follow from a linear least-squares fit to target points at known 3D positions; an
  optional known distance between two targets corrects the baseline's scale.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sarmesh.errors import VisionError
from sarmesh.vision._types import AnyArray, F32Array, F64Array, U8Array
from sarmesh.vision.camera import PinholeCamera

FILE_VERSION = 1


def skew(v: F64Array) -> F64Array:
    """The cross-product matrix ``[v]x``."""
    x, y, z = np.asarray(v, np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def essential_matrix(R: F64Array, T: F64Array) -> F64Array:
    """``E = [T]x R`` for the right camera's pose relative to the left."""
    return np.asarray(skew(T) @ R, np.float64)


def fundamental_matrix(K_left: F64Array, K_right: F64Array, R: F64Array, T: F64Array) -> F64Array:
    """``F = K_R^-T [T]x R K_L^-1``, normalised so ``||F|| = 1`` (x_R^T F x_L = 0 in pixels)."""
    F = np.linalg.inv(K_right).T @ essential_matrix(R, T) @ np.linalg.inv(K_left)
    return np.asarray(F / np.linalg.norm(F), np.float64)


@dataclass(frozen=True)
class StereoCalibration:
    """Two cameras in the left camera's frame (``left.R = I``, ``left.t = 0``) and their epipolar geometry."""

    left: PinholeCamera
    right: PinholeCamera
    rms_px: float = float("nan")

    @property
    def R(self) -> F64Array:
        """Rotation from the left to the right camera frame."""
        return np.asarray(self.right.R @ self.left.R.T, np.float64)

    @property
    def T(self) -> F64Array:
        """Translation (m) from the left to the right camera frame."""
        return np.asarray(self.right.t - self.R @ self.left.t, np.float64)

    @property
    def baseline_m(self) -> float:
        """Distance between the camera centres (m)."""
        return float(np.linalg.norm(self.right.centre_m - self.left.centre_m))

    @property
    def E(self) -> F64Array:
        """Essential matrix."""
        return essential_matrix(self.R, self.T)

    @property
    def F(self) -> F64Array:
        """Fundamental matrix (pixels, distortion ignored)."""
        return fundamental_matrix(self.left.K, self.right.K, self.R, self.T)


def stereo_from_parameters(
    f_px: float, baseline_m: float, width: int, height: int, *, cx: float | None = None, cy: float | None = None
) -> StereoCalibration:
    """An ideal parallel rig: equal intrinsics, the right camera ``baseline_m`` along +x of the left."""
    if not (f_px > 0 and baseline_m > 0 and width > 0 and height > 0):
        raise VisionError(f"bad rig parameters f={f_px} baseline={baseline_m} size={width}x{height}")
    K = np.array(
        [
            [f_px, 0.0, (width - 1) / 2 if cx is None else cx],
            [0.0, f_px, (height - 1) / 2 if cy is None else cy],
            [0, 0, 1.0],
        ]
    )
    left = PinholeCamera(K, np.eye(3), np.zeros(3), width, height)
    right = PinholeCamera(K.copy(), np.eye(3), np.array([-baseline_m, 0.0, 0.0]), width, height)
    return StereoCalibration(left, right)


# --- checkerboard calibration ---------------------------------------------------------------


@dataclass(frozen=True)
class CheckerboardResult:
    """A calibration and how well it fits: per-camera and stereo RMS reprojection error (px)."""

    calibration: StereoCalibration
    rms_left_px: float
    rms_right_px: float
    rms_stereo_px: float
    views_used: int


def find_corners(image: U8Array, inner: tuple[int, int]) -> F32Array | None:
    """Sub-pixel inner corners (N, 1, 2) of a checkerboard, or None when the board is not found."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    found, corners = cv2.findChessboardCornersSB(grey, inner, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    return np.asarray(corners, np.float32)


def board_points(inner: tuple[int, int], square_m: float) -> F32Array:
    """Board-frame 3D corners (N, 3) in the order OpenCV returns them (row by row)."""
    grid = np.zeros((inner[0] * inner[1], 3), np.float32)
    grid[:, :2] = np.mgrid[0 : inner[0], 0 : inner[1]].T.reshape(-1, 2) * square_m
    return grid


def calibrate_checkerboard(
    pairs: Sequence[tuple[U8Array, U8Array]],
    inner: tuple[int, int] = (9, 6),
    square_m: float = 0.025,
    *,
    min_views: int = 5,
) -> CheckerboardResult:
    """Calibrate a stereo rig from image pairs that both show the whole checkerboard.

    Pairs where either view misses the board are skipped; fewer than ``min_views`` usable pairs is a
    :class:`VisionError`.
    """
    if not pairs:
        raise VisionError("no calibration images")
    size = (pairs[0][0].shape[1], pairs[0][0].shape[0])
    obj, left_pts, right_pts = [], [], []
    for a, b in pairs:
        if a.shape[:2] != pairs[0][0].shape[:2] or b.shape[:2] != pairs[0][0].shape[:2]:
            raise VisionError("calibration images differ in size")
        ca, cb = find_corners(a, inner), find_corners(b, inner)
        if ca is None or cb is None:
            continue
        obj.append(board_points(inner, square_m))
        left_pts.append(ca)
        right_pts.append(cb)
    if len(obj) < min_views:
        raise VisionError(f"checkerboard found in only {len(obj)} pair(s); need {min_views}")
    try:
        rms_l, K_l, d_l, _, _ = cv2.calibrateCamera(obj, left_pts, size, None, None)
        rms_r, K_r, d_r, _, _ = cv2.calibrateCamera(obj, right_pts, size, None, None)
        rms_s, K_l, d_l, K_r, d_r, R, T, _, _ = cv2.stereoCalibrate(
            obj, left_pts, right_pts, K_l, d_l, K_r, d_r, size, flags=cv2.CALIB_FIX_INTRINSIC
        )
    except cv2.error as exc:
        raise VisionError(f"OpenCV calibration failed: {exc}") from exc
    left = PinholeCamera(
        np.asarray(K_l, np.float64),
        np.eye(3),
        np.zeros(3),
        size[0],
        size[1],
        np.asarray(d_l, np.float64).reshape(-1)[:5],
    )
    right = PinholeCamera(
        np.asarray(K_r, np.float64),
        np.asarray(R, np.float64),
        np.asarray(T, np.float64).reshape(3),
        size[0],
        size[1],
        np.asarray(d_r, np.float64).reshape(-1)[:5],
    )
    return CheckerboardResult(
        StereoCalibration(left, right, float(rms_s)), float(rms_l), float(rms_r), float(rms_s), len(obj)
    )


# --- the paper's simple scheme ----------------------------------------------------------------


def _fit_intrinsics(points_m: F64Array, uv: F64Array, centre_m: F64Array) -> F64Array:
    rel = points_m - centre_m
    if np.any(rel[:, 2] <= 0):
        raise VisionError("a calibration target lies behind a camera")
    x, y = rel[:, 0] / rel[:, 2], rel[:, 1] / rel[:, 2]
    ones = np.ones_like(x)
    (alpha, u0), *_ = np.linalg.lstsq(np.stack([x, ones], 1), uv[:, 0], rcond=None)
    (beta, v0), *_ = np.linalg.lstsq(np.stack([y, ones], 1), uv[:, 1], rcond=None)
    return np.array([[alpha, 0.0, u0], [0.0, beta, v0], [0.0, 0.0, 1.0]])


def calibrate_known_positions(
    points_m: F64Array,
    uv_left: F64Array,
    uv_right: F64Array,
    left_centre_m: Sequence[float],
    right_centre_m: Sequence[float],
    width: int,
    height: int,
    *,
    known_distance: tuple[int, int, float] | None = None,
) -> StereoCalibration:
    """The paper's scheme: measured camera centres, optical axes ≈ Z, targets at known 3D points (m).

    ``points_m`` (N, 3) are in a frame whose axes the cameras are (nearly) aligned with; the result is
    re-expressed in the left camera's frame. ``known_distance = (i, j, d_m)`` rescales the baseline so
    that targets i and j triangulate ``d_m`` apart.
    """
    P = np.asarray(points_m, np.float64).reshape(-1, 3)
    a, b = np.asarray(uv_left, np.float64).reshape(-1, 2), np.asarray(uv_right, np.float64).reshape(-1, 2)
    if len(P) < 4 or len(a) != len(P) or len(b) != len(P):
        raise VisionError(f"need >= 4 targets with both views, got {len(P)}, {len(a)}, {len(b)}")
    cl, cr = np.asarray(left_centre_m, np.float64), np.asarray(right_centre_m, np.float64)
    K_l, K_r = _fit_intrinsics(P, a, cl), _fit_intrinsics(P, b, cr)
    calib = StereoCalibration(
        PinholeCamera(K_l, np.eye(3), np.zeros(3), width, height),
        PinholeCamera(K_r, np.eye(3), -(cr - cl), width, height),
    )
    if known_distance is not None:
        from sarmesh.vision.triangulation import triangulate

        i, j, d_m = known_distance
        X = triangulate(calib.left, calib.right, a[[i, j]], b[[i, j]])
        measured = float(np.linalg.norm(X[0] - X[1]))
        if measured <= 0:
            raise VisionError("known-distance targets triangulate to the same point")
        scale = d_m / measured
        calib = StereoCalibration(calib.left, PinholeCamera(K_r, np.eye(3), calib.right.t * scale, width, height))
    return calib


# --- rectification -----------------------------------------------------------------------------


class Rectifier:
    """Row-aligns a stereo pair (``cv2.stereoRectify``); remaps into buffers kept between frames."""

    def __init__(self, calib: StereoCalibration, *, alpha: float = 0.0) -> None:
        size = (calib.left.width, calib.left.height)
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            calib.left.K, calib.left.dist, calib.right.K, calib.right.dist, size, calib.R, calib.T, alpha=alpha
        )
        self.R1, self.R2, self.P1, self.P2, self.Q = R1, R2, P1, P2, Q
        self._maps = [
            cv2.initUndistortRectifyMap(cam.K, cam.dist, Rr, Pr[:, :3], size, cv2.CV_16SC2)
            for cam, Rr, Pr in ((calib.left, R1, P1), (calib.right, R2, P2))
        ]
        self._out: list[AnyArray | None] = [None, None]
        f, b = float(P1[0, 0]), abs(float(P2[0, 3] / P2[0, 0]))
        self.rectified = stereo_from_parameters(f, b, size[0], size[1], cx=float(P1[0, 2]), cy=float(P1[1, 2]))

    def __call__(self, left: AnyArray, right: AnyArray) -> tuple[AnyArray, AnyArray]:
        """The rectified pair (views of buffers reused on the next call)."""
        out = []
        for k, (img, (m1, m2)) in enumerate(zip((left, right), self._maps, strict=True)):
            buf = self._out[k]
            if buf is None or buf.shape != img.shape or buf.dtype != img.dtype:
                buf = np.empty_like(img)
                self._out[k] = buf
            cv2.remap(img, m1, m2, cv2.INTER_LINEAR, dst=buf)
            out.append(buf)
        return out[0], out[1]


# --- the calibration file ----------------------------------------------------------------------


def _camera_dict(cam: PinholeCamera) -> dict[str, Any]:
    return {
        "K": cam.K.tolist(),
        "dist": cam.dist.tolist(),
        "R": cam.R.tolist(),
        "t": cam.t.tolist(),
        "width": cam.width,
        "height": cam.height,
    }


def _camera_from(d: Any, name: str) -> PinholeCamera:
    try:
        cam = PinholeCamera(
            np.array(d["K"], np.float64),
            np.array(d["R"], np.float64),
            np.array(d["t"], np.float64),
            int(d["width"]),
            int(d["height"]),
            np.array(d.get("dist", [0.0] * 5), np.float64).reshape(-1),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise VisionError(f"calibration file: bad {name} camera: {exc!r}") from exc
    if not np.allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-6):
        raise VisionError(f"calibration file: {name} R is not a rotation")
    return cam


def save_calibration(path: str | Path, calib: StereoCalibration) -> None:
    """Write ``calib`` as JSON (with E, F and the baseline for people reading it)."""
    doc = {
        "version": FILE_VERSION,
        "left": _camera_dict(calib.left),
        "right": _camera_dict(calib.right),
        "rms_px": None if math.isnan(calib.rms_px) else calib.rms_px,
        "baseline_m": calib.baseline_m,
        "E": calib.E.tolist(),
        "F": calib.F.tolist(),
    }
    Path(path).write_text(json.dumps(doc, indent=2))


def load_calibration(path: str | Path) -> StereoCalibration:
    """Read a calibration file written by :func:`save_calibration`; malformed files raise :class:`VisionError`."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise VisionError(f"cannot read calibration file {path}: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("version") != FILE_VERSION:
        raise VisionError(
            f"calibration file {path}: unsupported version {doc.get('version') if isinstance(doc, dict) else doc!r}"
        )
    rms = doc.get("rms_px")
    return StereoCalibration(
        _camera_from(doc.get("left"), "left"),
        _camera_from(doc.get("right"), "right"),
        float("nan") if rms is None else float(rms),
    )
