"""Matching objects between the two images: shape (turning distance) gated by stereo geometry.

A left object i and a right object j may match only if their centroids satisfy the epipolar
constraint within ``epipolar_tol_px`` and triangulate in front of both cameras within the depth
range. Among those, the assignment minimising the sum of turning distances (plus a small epipolar
term) is chosen (Hungarian algorithm); pairs whose shapes differ by more than ``max_distance``
are dropped.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import linear_sum_assignment

from sarmesh.vision._types import F64Array
from sarmesh.vision.calibration import StereoCalibration
from sarmesh.vision.turning_function import TurningFunction, curve_minima, distance_curves

if TYPE_CHECKING:
    from sarmesh.vision.rig_geometry import RigGeometry


@dataclass(frozen=True)
class ObjectMatch:
    """Left object ``left`` and right object ``right`` are the same; ``shift``/``offset`` align their patterns."""

    left: int
    right: int
    distance: float
    shift: float
    offset: float


def epipolar_distances(calib: StereoCalibration, uv_left: F64Array, uv_right: F64Array) -> F64Array:
    """Distance (px) of every right point to the epipolar line of every left point: (n, m)."""
    a = np.hstack([uv_left, np.ones((len(uv_left), 1))])
    b = np.hstack([uv_right, np.ones((len(uv_right), 1))])
    lines = a @ calib.F.T  # line in the right image for each left point
    num = np.abs(lines @ b.T)
    return np.asarray(num / np.hypot(lines[:, 0], lines[:, 1])[:, None], np.float64)


def epipolar_distances_paired(calib: StereoCalibration, uv_left: F64Array, uv_right: F64Array) -> F64Array:
    """Distance (px) of each right point to the epipolar line of its own left point: (n,)."""
    if len(uv_left) == 0:
        return np.zeros(0)
    lines = np.hstack([uv_left, np.ones((len(uv_left), 1))]) @ calib.F.T
    num = np.abs(lines[:, 0] * uv_right[:, 0] + lines[:, 1] * uv_right[:, 1] + lines[:, 2])
    return np.asarray(num / np.hypot(lines[:, 0], lines[:, 1]), np.float64)


def pair_depths(calib: StereoCalibration, uv_left: F64Array, uv_right: F64Array) -> F64Array:
    """Left-camera depth (m) of every (left, right) point combination, (n, m); NaN if degenerate."""
    from sarmesh.vision.triangulation import triangulate

    n, m = len(uv_left), len(uv_right)
    a = np.repeat(uv_left, m, axis=0)
    b = np.tile(uv_right, (n, 1))
    try:
        X = triangulate(calib.left, calib.right, a, b)
    except Exception:  # a degenerate combination poisons the batch: fall back to NaN for all
        return np.full((n, m), np.nan)
    return np.asarray(X[:, 2].reshape(n, m), np.float64)


def match_objects(
    calib: StereoCalibration,
    left_patterns: Sequence[TurningFunction],
    right_patterns: Sequence[TurningFunction],
    left_centroids: F64Array,
    right_centroids: F64Array,
    *,
    epipolar_tol_px: float = 4.0,
    depth_range_m: tuple[float, float] = (0.2, 50.0),
    max_distance: float = 0.6,
    rig: RigGeometry | None = None,
) -> list[ObjectMatch]:
    """The best one-to-one matching between left and right objects (see module doc).

    ``rig`` (the calibration's precomputed geometry) saves recomputing F and the inverse intrinsics.
    """
    return match_objects_with_curves(
        calib, left_patterns, right_patterns, left_centroids, right_centroids,
        epipolar_tol_px=epipolar_tol_px, depth_range_m=depth_range_m, max_distance=max_distance, rig=rig,
    )[0]  # fmt: skip


def match_objects_with_curves(
    calib: StereoCalibration,
    left_patterns: Sequence[TurningFunction],
    right_patterns: Sequence[TurningFunction],
    left_centroids: F64Array,
    right_centroids: F64Array,
    *,
    epipolar_tol_px: float = 4.0,
    depth_range_m: tuple[float, float] = (0.2, 50.0),
    max_distance: float = 0.6,
    rig: RigGeometry | None = None,
) -> tuple[list[ObjectMatch], F64Array]:
    """:func:`match_objects`, plus each match's turning distance curve D(t) (K, N) for the vertex pairing.

    Geometry gates first: shapes are compared only for the (few) combinations whose centroids are
    epipolar-consistent and triangulate within the depth range, which is the same matching as
    scoring every combination and masking afterwards.
    """
    n, m = len(left_patterns), len(right_patterns)
    n_samples = len(left_patterns[0].samples) if n else 0
    none: tuple[list[ObjectMatch], F64Array] = ([], np.zeros((0, n_samples)))
    if n == 0 or m == 0:
        return none
    if rig is not None:
        epi = rig.epipolar_all(left_centroids, right_centroids)
    else:
        epi = epipolar_distances(calib, left_centroids, right_centroids)
    ii, jj = np.nonzero(epi <= epipolar_tol_px)
    if len(ii) == 0:
        return none
    if rig is not None:
        depth = rig.triangulate(left_centroids[ii], right_centroids[jj], strict=False)[:, 2]
    else:
        depth = pair_depths(calib, left_centroids, right_centroids)[ii, jj]
    with np.errstate(invalid="ignore"):
        near = (depth >= depth_range_m[0]) & (depth <= depth_range_m[1])
    ii, jj = ii[near], jj[near]
    if len(ii) == 0:
        return none
    A = np.stack([left_patterns[i].samples for i in ii.tolist()])
    B = np.stack([right_patterns[j].samples for j in jj.tolist()])
    curves = distance_curves(A, B)
    dist, shift = curve_minima(curves)
    offset = A.mean(1) - B.mean(1)
    good = dist <= max_distance
    if not good.any():
        return none
    ii, jj, dist, shift, offset, curves = ii[good], jj[good], dist[good], shift[good], offset[good], curves[good]
    big = 1e6
    cost = np.full((n, m), big)
    cost[ii, jj] = dist + 0.05 * (epi[ii, jj] / epipolar_tol_px) ** 2
    rows, cols = linear_sum_assignment(cost)
    slot = np.full((n, m), -1, np.int64)
    slot[ii, jj] = np.arange(len(ii))
    picked = slot[rows, cols]
    picked = picked[picked >= 0]
    matches = [
        ObjectMatch(int(ii[c]), int(jj[c]), float(dist[c]), float(shift[c]), float(offset[c])) for c in picked.tolist()
    ]
    return matches, curves[picked]
