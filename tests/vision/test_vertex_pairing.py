"""Homologous vertex pairing: symmetric shapes, the κ tolerance, the start-shift candidates and the
geometric choice among vertex candidates."""

from __future__ import annotations

import numpy as np
import pytest

from sarmesh.vision.binarization import GlobalThreshold
from sarmesh.vision.calibration import StereoCalibration
from sarmesh.vision.camera import PinholeCamera
from sarmesh.vision.scene import intrinsics, random_scene, render, rotation_xyz, shape_outline, transfer
from sarmesh.vision.stereo_pipeline import StereoConfig, StereoPipeline
from sarmesh.vision.turning_function import N_SAMPLES, curve_candidates, turning_function
from sarmesh.vision.vertex_pairing import (
    VertexCandidates,
    assign_greedy,
    pair_vertices,
    pair_vertices_flat,
    vertex_candidates_flat,
)

SYMMETRIC = ("square", "hexagon", "star", "cross", "triangle")


def _verged_rig() -> StereoCalibration:
    """A toed-in rig with unequal intrinsics: epipolar lines are not image rows."""
    left = PinholeCamera(intrinsics(560.0), np.eye(3), np.zeros(3), 640, 480)
    K_r = np.array([[548.0, 0.0, 322.0], [0.0, 552.0, 236.0], [0.0, 0.0, 1.0]])
    R = rotation_xyz(0.01, -0.06, 0.015)
    right = PinholeCamera(K_r, R, -R @ np.array([0.23, 0.004, -0.01]), 640, 480)
    return StereoCalibration(left, right)


def _corner_scores(calib: StereoCalibration, seed0: int, frames: int) -> tuple[int, int, int, int]:
    """(correct pairs, reported pairs, true corners recovered, true corners) over scenes of symmetric shapes."""
    pipe = StereoPipeline(calib, GlobalThreshold(128, invert=True))
    correct = reported = recovered = corners = 0
    for f in range(frames):
        objs = random_scene(8, seed=seed0 + f, shapes=SYMMETRIC, camera=calib.left, right=calib.right)
        vl, vr = render(calib.left, objs), render(calib.right, objs)
        res = pipe.process(vl.image, vr.image)
        assert len(res.objects) == len(objs)
        corners += sum(len(v) for v in vl.vertices_px)
        for o in res.objects:
            k = int(np.argmin([np.hypot(*(v.mean(0) - res.left.centroids[o.left])) for v in vl.vertices_px]))
            truth = transfer(o.uv_left, objs[k], calib.left, calib.right)
            ok = np.hypot(*(truth - o.uv_right).T) < 1.5
            correct += int(ok.sum())
            reported += len(ok)
            true_v = vl.vertices_px[k]
            near = np.hypot(*(true_v[:, None, :] - o.uv_left[ok][None, :, :]).transpose(2, 0, 1)) < 3.0
            recovered += int(near.any(axis=1).sum())
    return correct, reported, recovered, corners


@pytest.mark.parametrize("verged", [False, True])
def test_every_corner_of_symmetric_shapes_is_paired(rig: StereoCalibration, verged: bool) -> None:
    # Squares, hexagons, stars and crosses have several equally good start shifts, and their short
    # edges give κ errors beyond the paper's ±0.05 rad: the geometry must pick the shift and the vertex.
    calib = _verged_rig() if verged else rig
    correct, reported, recovered, corners = _corner_scores(calib, 900, 4)
    assert corners >= 150
    # The few pairs off by more than 1.5 px are the right corners, localised 1.5-1.7 px off on near objects.
    assert correct >= 0.98 * reported
    # The previous pairing recovered 84-97 % of these corners (κ window ±0.05 rad, a lost start shift).
    assert recovered >= 0.98 * corners


def test_sharp_minimum_between_bins_stays_a_candidate() -> None:
    # D(t) of step-like patterns is V-shaped at each minimum: five equal minima (a five-fold
    # symmetric shape), one falling half a bin off the grid, is sampled half a slope too high there.
    n = N_SAMPLES
    t = np.arange(n, dtype=np.float64)
    centres = np.array([3.0, 28.6, 54.2, 79.8, 105.5])
    gap = np.abs(t[:, None] - centres[None, :])
    gap = np.minimum(gap, n - gap).min(axis=1)
    d = (0.03 + 0.25 * gap)[None, :]
    cands = curve_candidates(d)
    assert len(cands.shift) == 5
    assert np.allclose(np.sort(cands.shift) * n, centres, atol=0.5)


def test_wider_turn_window_pairs_a_vertex_the_paper_window_drops() -> None:
    star = shape_outline("star") * 40.0
    other = star.copy()
    other[3] += (0.0, 2.5)  # the edge into vertex 3 turns by ~0.08 rad: κ at vertex 2 moves as much
    a, b = turning_function(star), turning_function(other)
    narrow = pair_vertices(a, b, 0.0, float(a.samples.mean() - b.samples.mean()), tol_turn=0.05)
    wide = pair_vertices(a, b, 0.0, float(a.samples.mean() - b.samples.mean()), tol_turn=StereoConfig().tol_turn)
    assert len(narrow) < len(a.lam)
    assert np.array_equal(wide, np.column_stack([np.arange(10), np.arange(10)]))


def _two_candidates() -> VertexCandidates:
    # Vertex 0 of a is within the windows of vertices 0 and 1 of b; vertex 1 of b is the closer in
    # pattern space.
    lam_a, kappa_a = np.array([0.0, 0.5]), np.array([0.0, 3.0])
    lam_b, kappa_b = np.array([0.03, 0.01, 0.5]), np.array([0.0, 0.0, 3.0])
    one = np.array([3], np.int64)
    return vertex_candidates_flat(
        lam_a, kappa_a, np.array([2], np.int64), lam_b, kappa_b, one, [0.0], [0.0], tol_arc=0.05, tol_turn=0.15
    )


def test_greedy_assignment_follows_the_pattern_score_alone() -> None:
    c = _two_candidates()
    pick = assign_greedy(c)
    assert [(int(c.ia[p]), int(c.jb[p])) for p in pick] == [(0, 1), (1, 2)]
    owner, ia, jb = pair_vertices_flat(
        np.array([0.0, 0.5]), np.array([0.0, 3.0]), np.array([2], np.int64),
        np.array([0.03, 0.01, 0.5]), np.array([0.0, 0.0, 3.0]), np.array([3], np.int64),
        [0.0], [0.0], tol_arc=0.05, tol_turn=0.15,
    )  # fmt: skip
    assert ia.tolist() == [0, 1] and jb.tolist() == [1, 2] and owner.tolist() == [0, 0]


def test_a_geometrically_ruled_out_candidate_does_not_take_the_vertex() -> None:
    c = _two_candidates()
    extra = np.zeros(len(c))
    extra[(c.ia == 0) & (c.jb == 1)] = np.inf  # off its epipolar line, say
    pick = assign_greedy(c, extra)
    assert [(int(c.ia[p]), int(c.jb[p])) for p in pick] == [(0, 0), (1, 2)]
    # A geometric cost re-ranks candidates that both pass.
    extra[(c.ia == 0) & (c.jb == 1)] = 1.5
    pick = assign_greedy(c, extra)
    assert [(int(c.ia[p]), int(c.jb[p])) for p in pick] == [(0, 0), (1, 2)]


def _reference_greedy(c: VertexCandidates, extra: np.ndarray) -> list[int]:
    """The one-to-one greedy spelt out: lowest cost first (ties: period and vertex of a, then of b)."""
    cost = c.score + extra
    order = sorted(
        (p for p in range(len(c)) if np.isfinite(cost[p])),
        key=lambda p: (int(c.pair[p]), float(cost[p]), int(c.rank[p]), int(c.jb[p])),
    )
    used_a: set[tuple[int, int]] = set()
    used_b: set[tuple[int, int]] = set()
    found = []
    for p in order:
        ka, kb = (int(c.pair[p]), int(c.ia[p])), (int(c.pair[p]), int(c.jb[p]))
        if ka not in used_a and kb not in used_b:
            used_a.add(ka)
            used_b.add(kb)
            found.append(p)
    return sorted(found, key=lambda p: (int(c.pair[p]), int(c.ia[p])))


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("conflicts", [False, True])
def test_greedy_assignment_matches_the_reference_with_and_without_conflicts(seed: int, conflicts: bool) -> None:
    # Without conflicts every vertex is wanted at most once (assign_greedy's fast path); with them,
    # wide windows let several candidates want one vertex (the greedy loop).
    rng = np.random.default_rng(seed)
    k = 4
    count_a = rng.integers(3, 8, k)
    lam_a = np.concatenate([(np.arange(n) + rng.uniform(0, 0.5, n)) / n for n in count_a])
    kappa_a = rng.uniform(0, 0.3, len(lam_a))
    if conflicts:
        count_b = rng.integers(3, 8, k)
        lam_b = np.concatenate([np.sort(rng.uniform(0, 1, n)) for n in count_b])
        kappa_b = rng.uniform(0, 0.3, len(lam_b))
        tol_arc = 0.2
    else:
        count_b = count_a
        lam_b = lam_a + rng.uniform(-0.005, 0.005, len(lam_a))
        kappa_b = kappa_a + rng.uniform(-0.01, 0.01, len(lam_a))
        tol_arc = 0.02
    c = vertex_candidates_flat(
        lam_a, kappa_a, count_a, lam_b, kappa_b, count_b, np.zeros(k), np.zeros(k), tol_arc=tol_arc, tol_turn=0.3
    )
    wanted_twice = np.bincount(c.pair * c.width_a + c.ia).max() > 1 or np.bincount(c.pair * c.width_b + c.jb).max() > 1
    assert wanted_twice == conflicts
    ruled_out = np.where(rng.uniform(size=len(c)) < 0.3, np.inf, rng.uniform(0, 1, len(c)))
    for extra in (np.zeros(len(c)), ruled_out):
        assert assign_greedy(c, extra).tolist() == _reference_greedy(c, extra)
    assert assign_greedy(c).tolist() == _reference_greedy(c, np.zeros(len(c)))
