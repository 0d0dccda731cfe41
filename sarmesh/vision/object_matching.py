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
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from sarmesh.vision._types import F64Array
from sarmesh.vision.calibration import StereoCalibration
from sarmesh.vision.turning_function import TurningFunction, curve_candidates, distance_curves_offsets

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
    a = uv_left.repeat(m, axis=0)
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
    """:func:`match_objects`, plus each match's turning distance curve D(t) (K, N) for the vertex pairing."""
    n, m = len(left_patterns), len(right_patterns)
    if n == 0 or m == 0:
        n_samples = len(left_patterns[0].samples) if n else 0
        return [], np.zeros((0, n_samples))
    got = match_samples(
        calib, np.stack([p.samples for p in left_patterns]), np.stack([p.samples for p in right_patterns]),
        left_centroids, right_centroids,
        epipolar_tol_px=epipolar_tol_px, depth_range_m=depth_range_m, max_distance=max_distance, rig=rig,
    )  # fmt: skip
    return got.as_list(), got.curves


@dataclass(frozen=True)
class SampleMatches:
    """The matches of :func:`match_samples` as arrays (K,) in match order: left and right object index,
    turning distance, start shift, turn offset, and D(t) (K, N); and every match's start-shift
    candidates (C,) (see :func:`~sarmesh.vision.turning_function.curve_candidates`): the match they
    belong to (non-decreasing), their shift and turn offset."""

    left: npt.NDArray[np.int64]
    right: npt.NDArray[np.int64]
    distance: F64Array
    shift: F64Array
    offset: F64Array
    curves: F64Array
    cand_match: npt.NDArray[np.int64]
    cand_shift: F64Array
    cand_offset: F64Array

    def __len__(self) -> int:
        return len(self.left)

    def as_list(self) -> list[ObjectMatch]:
        """The same matches as :class:`ObjectMatch` values."""
        cols = (self.left.tolist(), self.right.tolist(), self.distance.tolist(), self.shift.tolist())
        return [ObjectMatch(*row) for row in zip(*cols, self.offset.tolist(), strict=True)]


def match_samples(
    calib: StereoCalibration,
    left_samples: F64Array,
    right_samples: F64Array,
    left_centroids: F64Array,
    right_centroids: F64Array,
    *,
    epipolar_tol_px: float = 4.0,
    depth_range_m: tuple[float, float] = (0.2, 50.0),
    max_distance: float = 0.6,
    rig: RigGeometry | None = None,
    left_spectra: npt.NDArray[np.complex128] | None = None,
    right_spectra: npt.NDArray[np.complex128] | None = None,
) -> SampleMatches:
    """:func:`match_objects_with_curves` on the patterns' sample rows (n, N) and (m, N), as arrays.

    Geometry gates first: shapes are compared only for the (few) combinations whose centroids are
    epipolar-consistent and triangulate within the depth range, which is the same matching as
    scoring every combination and masking afterwards. ``*_spectra`` are the rows' ``np.fft.rfft``
    when the caller has them already.
    """
    n, m = len(left_samples), len(right_samples)
    n_samples = left_samples.shape[1] if n else right_samples.shape[1] if m else 0
    e64 = np.zeros(0, np.int64)
    none = SampleMatches(
        e64, e64, np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, n_samples)), e64, np.zeros(0), np.zeros(0)
    )
    if n == 0 or m == 0:
        return none
    if rig is not None:
        epi = rig.epipolar_all(left_centroids, right_centroids)
    else:
        epi = epipolar_distances(calib, left_centroids, right_centroids)
    ii, jj = (epi <= epipolar_tol_px).nonzero()
    if len(ii) == 0:
        return none
    if rig is not None:
        depth = rig.triangulate(left_centroids[ii], right_centroids[jj], strict=False)[:, 2]
    else:
        depth = pair_depths(calib, left_centroids, right_centroids)[ii, jj]
    with np.errstate(invalid="ignore"):
        near = (depth >= depth_range_m[0]) & (depth <= depth_range_m[1])
    if not near.all():
        ii, jj = ii[near], jj[near]
        if len(ii) == 0:
            return none
    A, B = left_samples[ii], right_samples[jj]
    fa = None if left_spectra is None else left_spectra[ii]
    fb = None if right_spectra is None else right_spectra[jj]
    curves, offset = distance_curves_offsets(A, B, fa, fb)
    cands = curve_candidates(curves)
    dist, shift = cands.distance[cands.best], cands.shift[cands.best]
    good = dist <= max_distance
    if not good.any():
        return none
    big = 1e6
    cost = np.full((n, m), big)
    cost[ii[good], jj[good]] = dist[good] + 0.05 * (epi[ii[good], jj[good]] / epipolar_tol_px) ** 2
    rows, cols = linear_sum_assignment(cost)
    slot = np.full((n, m), -1, np.int64)
    slot[ii[good], jj[good]] = good.nonzero()[0]
    picked = slot[rows, cols]
    picked = picked[picked >= 0]
    # Candidates of the picked pairs, renumbered in match order (picked rises, so they stay sorted).
    renumber = np.full(len(ii), -1, np.int64)
    renumber[picked] = np.arange(len(picked))
    owner = renumber[cands.pair]
    sel = owner >= 0
    return SampleMatches(
        ii[picked], jj[picked], dist[picked], shift[picked], offset[picked], curves[picked],
        owner[sel], cands.shift[sel], offset[cands.pair[sel]],
    )  # fmt: skip
