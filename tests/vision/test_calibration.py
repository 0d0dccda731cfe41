from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sarmesh.errors import VisionError
from sarmesh.vision.calibration import (
    Rectifier,
    StereoCalibration,
    calibrate_checkerboard,
    calibrate_known_positions,
    load_calibration,
    save_calibration,
    stereo_from_parameters,
)
from sarmesh.vision.camera import PinholeCamera
from sarmesh.vision.scene import render_checkerboard, rotation_xyz, stereo_cameras


def _board_pairs(n: int, seed: int = 1) -> list[tuple[np.ndarray, np.ndarray]]:
    left, right = stereo_cameras()
    rng = np.random.default_rng(seed)
    pairs = []
    for _ in range(n):
        Rb = rotation_xyz(rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3))
        tb = np.array([rng.uniform(-0.15, 0.05), rng.uniform(-0.1, 0.0), rng.uniform(0.6, 1.0)])
        pairs.append((render_checkerboard(left, Rb, tb), render_checkerboard(right, Rb, tb)))
    return pairs


@pytest.fixture(scope="module")
def checkerboard() -> StereoCalibration:
    result = calibrate_checkerboard(_board_pairs(10), (9, 6), 0.025)
    assert result.views_used == 10
    assert result.rms_stereo_px < 0.5
    return result.calibration


def test_checkerboard_recovers_intrinsics_and_baseline(checkerboard: StereoCalibration) -> None:
    assert checkerboard.left.K[0, 0] == pytest.approx(554.0, rel=0.01)
    assert checkerboard.right.K[1, 1] == pytest.approx(554.0, rel=0.01)
    assert checkerboard.baseline_m == pytest.approx(0.230, rel=0.01)
    assert np.abs(checkerboard.R - np.eye(3)).max() < 0.01


def test_f_and_e_satisfy_the_epipolar_constraint(checkerboard: StereoCalibration) -> None:
    left, right = stereo_cameras()
    X = np.random.default_rng(5).uniform([-0.5, -0.4, 0.8], [0.5, 0.4, 3.0], (50, 3))
    xl = np.hstack([left.project(X), np.ones((50, 1))])
    xr = np.hstack([right.project(X), np.ones((50, 1))])
    lines = xl @ checkerboard.F.T
    dist = np.abs((lines * xr).sum(1)) / np.hypot(lines[:, 0], lines[:, 1])
    assert dist.max() < 1.0
    # E from the ideal rig, F = K^-T E K^-1, and E = K^T F K (up to scale).
    ideal = stereo_from_parameters(554.0, 0.230, 640, 480)
    K = ideal.left.K
    E2 = K.T @ ideal.F @ K
    assert np.allclose(E2 / np.linalg.norm(E2), ideal.E / np.linalg.norm(ideal.E), atol=1e-9)
    assert np.linalg.matrix_rank(ideal.F, tol=1e-9) == 2


def test_rectification_aligns_rows(checkerboard: StereoCalibration) -> None:
    rect = Rectifier(checkerboard)
    pairs = _board_pairs(2, seed=9)
    from sarmesh.vision.calibration import find_corners

    for a, b in pairs:
        ra, rb = rect(a, b)
        ca, cb = find_corners(ra, (9, 6)), find_corners(rb, (9, 6))
        assert ca is not None and cb is not None
        assert np.abs(ca[:, 0, 1] - cb[:, 0, 1]).max() < 0.7


def test_paper_simple_scheme_known_positions() -> None:
    left, right = stereo_cameras()
    rng = np.random.default_rng(6)
    targets = rng.uniform([-0.4, -0.3, 1.0], [0.4, 0.3, 2.5], (20, 3))
    ul = left.project(targets) + rng.normal(0, 0.2, (20, 2))
    ur = right.project(targets) + rng.normal(0, 0.2, (20, 2))
    # Measured centres with 5 mm error on the right one; a known distance between two targets fixes it.
    calib = calibrate_known_positions(targets, ul, ur, [0, 0, 0], [0.235, 0, 0], 640, 480)
    assert calib.left.K[0, 0] == pytest.approx(554.0, rel=0.01)
    assert calib.left.K[0, 2] == pytest.approx(319.5, abs=2.0)
    gaps = np.linalg.norm(targets[:, None] - targets[None], axis=2)
    a, b = (int(v) for v in np.unravel_index(gaps.argmax(), gaps.shape))
    d = float(gaps[a, b])
    fixed = calibrate_known_positions(targets, ul, ur, [0, 0, 0], [0.235, 0, 0], 640, 480, known_distance=(a, b, d))
    from sarmesh.vision.triangulation import triangulate

    for c in (calib, fixed):
        X = triangulate(c.left, c.right, ul, ur)
        assert np.median(np.abs(X[:, 2] / targets[:, 2] - 1)) < 0.02  # measured 0.3 % and 1.2 %
    X = triangulate(fixed.left, fixed.right, ul[[a, b]], ur[[a, b]])
    assert float(np.linalg.norm(X[0] - X[1])) == pytest.approx(d, rel=1e-9)
    with pytest.raises(VisionError):
        calibrate_known_positions(targets[:3], ul[:3], ur[:3], [0, 0, 0], [0.23, 0, 0], 640, 480)


def test_save_and_load_round_trip(tmp_path: Path, checkerboard: StereoCalibration) -> None:
    path = tmp_path / "rig.json"
    save_calibration(path, checkerboard)
    back = load_calibration(path)
    for a, b in ((back.left, checkerboard.left), (back.right, checkerboard.right)):
        assert np.allclose(a.K, b.K) and np.allclose(a.R, b.R) and np.allclose(a.t, b.t)
        assert np.allclose(a.dist, b.dist)
    assert back.baseline_m == pytest.approx(checkerboard.baseline_m)
    doc = json.loads(path.read_text())
    assert np.allclose(np.array(doc["F"]), checkerboard.F)


@pytest.mark.parametrize(
    "content",
    ["not json", "[]", '{"version": 99}', '{"version": 1, "left": {"K": 1}, "right": {}}'],
)
def test_malformed_calibration_files(tmp_path: Path, content: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(VisionError):
        load_calibration(path)
    with pytest.raises(VisionError):
        load_calibration(tmp_path / "missing.json")


def test_checkerboard_needs_enough_views() -> None:
    blank = np.full((480, 640), 255, np.uint8)
    with pytest.raises(VisionError):
        calibrate_checkerboard([(blank, blank)] * 6)
    with pytest.raises(VisionError):
        calibrate_checkerboard([])
    with pytest.raises(VisionError):
        PinholeCamera(np.eye(2), np.eye(3), np.zeros(3), 640, 480)
