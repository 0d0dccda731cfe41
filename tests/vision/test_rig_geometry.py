from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from sarmesh.errors import VisionError
from sarmesh.vision.binarization import GlobalThreshold
from sarmesh.vision.calibration import StereoCalibration, stereo_from_parameters
from sarmesh.vision.camera import PinholeCamera
from sarmesh.vision.object_matching import epipolar_distances, epipolar_distances_paired, match_objects, pair_depths
from sarmesh.vision.rig_geometry import RigGeometry
from sarmesh.vision.scene import intrinsics, random_scene, render, rotation_xyz
from sarmesh.vision.stereo_pipeline import StereoPipeline
from sarmesh.vision.triangulation import covariance, triangulate
from sarmesh.vision.turning_function import shift_candidates_many, turning_distances, turning_function
from sarmesh.vision.vertex_pairing import pair_vertices, pair_vertices_many


def _verged_rig(distorted: bool) -> StereoCalibration:
    """A toed-in rig with unequal focal lengths (and optionally lens distortion): nothing is axis-aligned."""
    K_l = intrinsics(560.0)
    K_r = np.array([[548.0, 0.0, 322.0], [0.0, 552.0, 236.0], [0.0, 0.0, 1.0]])
    dist = np.array([-0.12, 0.03, 0.001, -0.0005, 0.0]) if distorted else np.zeros(5)
    left = PinholeCamera(K_l, np.eye(3), np.zeros(3), 640, 480, dist)
    R = rotation_xyz(0.01, -0.06, 0.015)
    right = PinholeCamera(K_r, R, -R @ np.array([0.23, 0.004, -0.01]), 640, 480, dist * 0.8)
    return StereoCalibration(left, right)


@pytest.mark.parametrize("distorted", [False, True])
def test_rig_geometry_equals_the_reference_functions(distorted: bool) -> None:
    calib = _verged_rig(distorted)
    rig = RigGeometry(calib)
    rng = np.random.default_rng(7)
    X = np.column_stack([rng.uniform(-0.8, 0.8, 40), rng.uniform(-0.5, 0.5, 40), rng.uniform(0.6, 6.0, 40)])
    a, b = calib.left.project(X), calib.right.project(X)
    ref = triangulate(calib.left, calib.right, a, b)
    assert np.allclose(rig.triangulate(a, b), ref, rtol=0, atol=1e-9)
    assert np.allclose(ref, X, atol=1e-6)
    cov_ref = covariance(calib.left, calib.right, ref, 0.7)
    assert np.allclose(rig.covariance(ref, 0.7), cov_ref, rtol=1e-9, atol=0)
    assert np.allclose(rig.epipolar_all(a[:9], b[:7]), epipolar_distances(calib, a[:9], b[:7]), atol=1e-9)
    assert np.allclose(rig.epipolar_paired(a, b + 1.5), epipolar_distances_paired(calib, a, b + 1.5), atol=1e-9)
    assert np.allclose(rig.depths_all(a[:6], b[:5]), pair_depths(calib, a[:6], b[:5]), atol=1e-9)


def test_degenerate_rays_raise_or_give_nan() -> None:
    calib = stereo_from_parameters(554.0, 0.230, 640, 480)
    rig = RigGeometry(calib)
    uv = np.array([[100.0, 200.0], [300.0, 240.0]])  # zero disparity on a parallel rig: parallel rays
    with pytest.raises(VisionError):
        rig.triangulate(uv, uv)
    assert np.isnan(rig.triangulate(uv, uv, strict=False)).all()


def test_batched_vertex_pairing_equals_one_at_a_time() -> None:
    rng = np.random.default_rng(3)
    pas, pbs = [], []
    for _ in range(12):
        n = int(rng.integers(3, 20))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        r = rng.uniform(0.6, 1.0, n)
        poly = np.column_stack([r * np.cos(ang), r * np.sin(ang)]) * 50
        # The "right view": the same polygon, jittered and started elsewhere.
        other = np.roll(poly + rng.normal(0, 0.4, poly.shape), int(rng.integers(0, n)), axis=0)
        pas.append(turning_function(poly))
        pbs.append(turning_function(other))
    k_idx, shifts, offsets = shift_candidates_many(pas, pbs)
    first = np.searchsorted(k_idx, np.arange(len(pas)))
    many = pair_vertices_many(pas, pbs, shifts[first], offsets[first])
    assert sum(len(p) for p in many) > 0
    for k in range(len(pas)):
        one = pair_vertices(pas[k], pbs[k], float(shifts[first[k]]), float(offsets[first[k]]))
        assert np.array_equal(many[k], one)


def test_geometry_gated_matching_equals_scoring_every_combination() -> None:
    calib = stereo_from_parameters(554.0, 0.230, 640, 480)
    rig = RigGeometry(calib)
    pipe = StereoPipeline(calib, GlobalThreshold(128, invert=True))
    for seed in range(4):
        objs = random_scene(8, seed=40 + seed)
        a = pipe.describe(render(calib.left, objs).image, side=0)
        b = pipe.describe(render(calib.right, objs).image, side=1)
        got = match_objects(calib, a.patterns, b.patterns, a.centroids, b.centroids, rig=rig)
        tm = turning_distances(a.patterns, b.patterns)
        epi = rig.epipolar_all(a.centroids, b.centroids)
        depth = rig.depths_all(a.centroids, b.centroids)
        feasible = (epi <= 4.0) & (depth >= 0.2) & (depth <= 50.0) & (tm.distance <= 0.6)
        rows, cols = linear_sum_assignment(np.where(feasible, tm.distance + 0.05 * (epi / 4.0) ** 2, 1e6))
        want = [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if feasible[i, j]]
        assert [(m.left, m.right) for m in got] == want
        for m in got:
            assert m.distance == pytest.approx(tm.distance[m.left, m.right], abs=1e-9)
            assert m.shift == pytest.approx(tm.shift[m.left, m.right], abs=1e-9)
