from __future__ import annotations

import numpy as np
import pytest
import skimage.data

from sarmesh.errors import VisionError
from sarmesh.vision.calibration import StereoCalibration, stereo_from_parameters
from sarmesh.vision.camera import PinholeCamera
from sarmesh.vision.scene import rotation_xyz
from sarmesh.vision.triangulation import covariance, triangulate, triangulate_dlt


def _general_rig() -> tuple[PinholeCamera, PinholeCamera]:
    K = np.array([[600.0, 0, 330], [0, 590.0, 245], [0, 0, 1]])
    left = PinholeCamera(K, np.eye(3), np.zeros(3), 640, 480, np.array([0.05, -0.01, 0.001, 0.0, 0.0]))
    R = rotation_xyz(0.02, -0.08, 0.01)
    right = PinholeCamera(K, R, -R @ np.array([0.25, 0.01, 0.02]), 640, 480)
    return left, right


def test_noise_free_points_are_recovered_and_equal_cv2() -> None:
    left, right = _general_rig()
    X = np.random.default_rng(1).uniform([-1, -1, 0.5], [1, 1, 6], (500, 3))
    ul, ur = left.project(X), right.project(X)
    ours = triangulate(left, right, ul, ur)
    assert np.abs(ours - X).max() < 1e-6
    assert np.abs(ours - triangulate_dlt(left, right, ul, ur)).max() < 1e-6


def test_noisy_points_agree_with_cv2_to_a_fraction_of_their_error() -> None:
    left, right = _general_rig()
    rng = np.random.default_rng(2)
    X = rng.uniform([-1, -1, 0.5], [1, 1, 4], (500, 3))
    ul = left.project(X) + rng.normal(0, 0.5, (500, 2))
    ur = right.project(X) + rng.normal(0, 0.5, (500, 2))
    ours, dlt = triangulate(left, right, ul, ur), triangulate_dlt(left, right, ul, ur)
    err_ours = np.linalg.norm(ours - X, axis=1)
    err_dlt = np.linalg.norm(dlt - X, axis=1)
    assert np.median(np.linalg.norm(ours - dlt, axis=1)) < 0.2 * np.median(err_ours)
    assert np.median(err_ours) == pytest.approx(np.median(err_dlt), rel=0.1)


def test_covariance_matches_the_stereo_depth_formula(rig: StereoCalibration) -> None:
    X = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 4.0]])
    cov = covariance(rig.left, rig.right, X, sigma_px=0.5)
    f, b = 554.0, 0.230
    expected = X[:, 2] ** 2 / (f * b) * 0.5 * np.sqrt(2)  # σ_d = √2 σ_px
    assert np.sqrt(cov[:, 2, 2]) == pytest.approx(expected, rel=0.02)
    # Monte Carlo agrees with first order.
    rng = np.random.default_rng(3)
    ul = np.repeat(rig.left.project(X[1:]), 4000, 0) + rng.normal(0, 0.5, (4000, 2))
    ur = np.repeat(rig.right.project(X[1:]), 4000, 0) + rng.normal(0, 0.5, (4000, 2))
    z = triangulate(rig.left, rig.right, ul, ur)[:, 2]
    assert z.std() == pytest.approx(np.sqrt(cov[1, 2, 2]), rel=0.1)


def test_middlebury_motorcycle_ground_truth_depth() -> None:
    # Calibration from the skimage docstring (valid for its 4x down-sampled images).
    f, cx, cy, doffs, baseline = 994.978, 311.193, 254.877, 31.086, 0.193001
    left_img, right_img, disp = skimage.data.stereo_motorcycle()  # type: ignore[no-untyped-call]
    d = disp if disp.ndim == 2 else disp[..., 0]
    K0 = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    K1 = np.array([[f, 0, cx + doffs], [0, f, cy], [0, 0, 1.0]])
    h, w = d.shape
    left = PinholeCamera(K0, np.eye(3), np.zeros(3), w, h)
    right = PinholeCamera(K1, np.eye(3), np.array([-baseline, 0.0, 0.0]), w, h)
    rng = np.random.default_rng(4)
    ys, xs = np.nonzero(np.isfinite(d) & (d > 0))
    pick = rng.choice(len(xs), 3000, replace=False)
    xs, ys = xs[pick], ys[pick]
    dd = d[ys, xs].astype(np.float64)
    ul = np.stack([xs, ys], 1).astype(np.float64)
    ur = np.stack([xs - dd, ys], 1)
    Z = triangulate(left, right, ul, ur)[:, 2]
    truth = baseline * f / (dd + doffs)
    assert np.abs(Z / truth - 1).max() < 1e-9
    assert 1.0 < np.median(Z) < 4.0  # a motorcycle a couple of metres in front of the rig
    # The correspondences really are homologous: the right image at x - d looks like the left at x.
    gl = left_img.mean(2)[ys, xs]
    gr = right_img.mean(2)[ys, np.clip(np.round(xs - dd).astype(int), 0, w - 1)]
    wrong = right_img.mean(2)[ys, np.clip(np.round(xs + dd).astype(int), 0, w - 1)]
    assert np.corrcoef(gl, gr)[0, 1] > 0.9 > np.corrcoef(gl, wrong)[0, 1]


# The paper's set S: 14 homologous pixel pairs of one object, C170 cameras 230 mm apart.
SET_S = [
    ((390, 242), (187, 191)), ((417, 248), (212, 198)), ((458, 272), (243, 216)), ((514, 273), (310, 213)),
    ((511, 354), (307, 295)), ((440, 347), (233, 292)), ((436, 333), (225, 277)), ((351, 329), (146, 281)),
    ((274, 294), (73, 256)), ((250, 265), (46, 221)), ((253, 257), (49, 215)), ((292, 274), (94, 230)),
    ((341, 277), (140, 227)), ((388, 244), (181, 196)),
]  # fmt: skip


def test_paper_set_s_is_a_plausible_planar_object() -> None:
    # The paper gives no intrinsics; a C170 has ~58 deg horizontal field of view: f ≈ 577 px at 640 px.
    calib = stereo_from_parameters(577.0, 0.230, 640, 480)
    ul = np.array([p[0] for p in SET_S], np.float64)
    ur = np.array([p[1] for p in SET_S], np.float64)
    X = triangulate(calib.left, calib.right, ul, ur)
    assert (X[:, 2] > 0.4).all() and (X[:, 2] < 1.0).all()  # an object on a table in front of the rig
    extent = np.ptp(X, axis=0)
    assert 0.1 < extent.max() < 0.5
    s = np.linalg.svd(X - X.mean(0), compute_uv=False)
    plane_rms = s[2] / np.sqrt(len(X))
    assert plane_rms < 0.05 * extent.max()  # flat to within 5 % of its size (measured: 1 cm over 28 cm)


def test_bad_point_sets(rig: StereoCalibration) -> None:
    with pytest.raises(VisionError):
        triangulate(rig.left, rig.right, np.zeros((3, 2)), np.zeros((4, 2)))
    with pytest.raises(VisionError):
        triangulate(rig.left, rig.right, np.full((2, 2), np.nan), np.zeros((2, 2)))
    with pytest.raises(VisionError):
        triangulate(rig.left, rig.right, np.zeros((2, 3)), np.zeros((2, 3)))
    same = stereo_from_parameters(554.0, 1e-12, 640, 480)
    with pytest.raises(VisionError):
        triangulate(same.left, same.left, np.array([[100.0, 100.0]]), np.array([[100.0, 100.0]]))
    assert triangulate(rig.left, rig.right, np.zeros((0, 2)), np.zeros((0, 2))).shape == (0, 3)
