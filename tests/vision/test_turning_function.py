from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sarmesh.errors import VisionError
from sarmesh.vision.scene import SHAPES, shape_outline
from sarmesh.vision.turning_function import (
    TWO_PI,
    turning_distance,
    turning_distances,
    turning_function,
    turning_functions,
)


@st.composite
def star_polygons(draw: st.DrawFn) -> np.ndarray:
    """Random simple (star-shaped) polygons of 5..14 vertices."""
    n = draw(st.integers(5, 14))
    radii = np.array(draw(st.lists(st.floats(0.4, 1.0), min_size=n, max_size=n)))
    angles = np.sort(np.array(draw(st.lists(st.floats(0.0, 1.0), min_size=n, max_size=n, unique=True)))) * TWO_PI
    angles = np.unique(np.round(angles, 3))
    radii = radii[: len(angles)]
    if len(angles) < 5 or np.diff(np.concatenate([angles, [angles[0] + TWO_PI]])).max() > 2.5:
        angles = np.linspace(0, TWO_PI, n, endpoint=False)
        radii = np.resize(radii, n)
    return np.stack([radii * np.cos(angles), radii * np.sin(angles)], 1)


def _similar(poly: np.ndarray, angle: float, scale: float, dx: float, dy: float, start: int) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    moved = poly @ np.array([[c, -s], [s, c]]).T * scale + [dx, dy]
    return np.roll(moved, start, axis=0)


# Sampled at 128 bins, a start shift that falls between bins costs up to ~0.03 rad² on spiky polygons
# (measured max 0.030 over 3,000 random ones, and 0.035 seen once); distinct random polygons are >= ~0.19
# apart and the closest pair of scene shapes (hexagon vs disc) 0.083.
_TOL = 0.045


@settings(max_examples=40, deadline=None)
@given(
    star_polygons(),
    st.floats(0, TWO_PI),
    st.floats(0.05, 20.0),
    st.floats(-500, 500),
    st.floats(-500, 500),
    st.integers(0, 13),
)
def test_distance_invariant_to_rotation_translation_scale_and_start(
    poly: np.ndarray, angle: float, scale: float, dx: float, dy: float, start: int
) -> None:
    a = turning_function(poly)
    b = turning_function(_similar(poly, angle, scale, dx, dy, start % len(poly)))
    assert turning_distance(a, b) < _TOL
    assert turning_distance(b, a) < _TOL


@settings(max_examples=30, deadline=None)
@given(star_polygons(), st.integers(0, 13))
def test_shift_recovers_the_start_vertex(poly: np.ndarray, start: int) -> None:
    k = start % len(poly)
    a = turning_function(poly)
    b = turning_function(np.roll(poly, -k, axis=0))  # b starts at a's vertex k
    m = turning_distances([a], [b])
    shift = float(m.shift[0, 0])
    # A symmetric outline (a regular pentagon, say) has several equally right starts: any vertex j whose
    # rolled outline has the same pattern as b's counts; for an asymmetric one that is vertex k alone.
    starts = [
        float(a.lam[j])
        for j in range(len(poly))
        if j == k or turning_distance(turning_function(np.roll(poly, -j, axis=0)), b) < _TOL
    ]
    gap = min(min(abs(shift - lam), 1 - abs(shift - lam)) for lam in starts)
    assert gap < 1.5 / 128


def test_pattern_ends_at_two_pi_and_orientation_does_not_matter() -> None:
    sq = shape_outline("square")
    a, b = turning_function(sq), turning_function(sq[::-1])
    assert a.kappa[-1] + np.pi / 2 == pytest.approx(TWO_PI)
    assert turning_distance(a, b) < 1e-9


def test_different_shapes_are_far_apart() -> None:
    pats = [turning_function(shape_outline(k)) for k in SHAPES]
    d = turning_distances(pats, pats).distance
    off = d[~np.eye(len(SHAPES), dtype=bool)]
    assert off.min() > 0.07  # the closest pair is hexagon vs disc, 0.083
    assert np.allclose(np.diag(d), 0.0, atol=1e-9)


def test_batched_patterns_equal_single_ones() -> None:
    polys = [shape_outline(k) * (i + 1) for i, k in enumerate(SHAPES)]
    for single, batch in zip([turning_function(p) for p in polys], turning_functions(polys), strict=True):
        assert batch is not None
        assert np.allclose(single.samples, batch.samples)
        assert np.allclose(single.kappa, batch.kappa)


def test_degenerate_polygons() -> None:
    with pytest.raises(VisionError):
        turning_function(np.zeros((2, 2)))
    with pytest.raises(VisionError):
        turning_function(np.array([[0, 0], [1, 0], [np.nan, 1]]))
    with pytest.raises(VisionError):
        turning_function(np.array([[0, 0], [2, 0], [0, 2], [2, 2]], float))  # bow tie
    assert turning_functions([np.zeros((3, 2)), shape_outline("square")])[0] is None
