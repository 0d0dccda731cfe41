from __future__ import annotations

import cv2
import numpy as np
import pytest

from sarmesh.errors import VisionError
from sarmesh.vision.border_following import find_borders
from sarmesh.vision.scene import random_scene, render, stereo_cameras
from sarmesh.vision.wide_hull import max_border_distance, polygonize_borders, polygonize_exact


def _scene_borders(seed: int) -> list[np.ndarray]:
    left, _ = stereo_cameras()
    img = render(left, random_scene(8, seed=seed)).image
    return find_borders(np.where(img[:, :, 0] < 128, 255, 0).astype(np.uint8))


@pytest.mark.parametrize("eps", [1.5, 4.0, 8.0])
def test_every_border_point_within_eps(eps: float) -> None:
    borders = _scene_borders(1)
    rng = np.random.default_rng(0)
    blob = np.zeros((120, 120), np.uint8)
    pts = rng.integers(20, 100, (12, 2)).astype(np.int32)
    cv2.fillPoly(blob, [cv2.convexHull(pts)], 255)
    cv2.circle(blob, (30, 30), 15, 255, -1)
    borders += find_borders(blob)
    for poly in polygonize_borders(borders, eps):
        assert max_border_distance(poly) <= eps + 1e-9
        assert (np.diff(poly.vertex_index) > 0).all()
    for b in borders[:3]:
        assert max_border_distance(polygonize_exact(b, eps)) <= eps + 1e-9


def test_fast_and_exact_give_similar_vertex_counts() -> None:
    borders = _scene_borders(2)
    fast = polygonize_borders(borders, 4.0)
    exact = [polygonize_exact(b, 4.0) for b in borders]
    for f, e in zip(fast, exact, strict=True):
        assert abs(f.n_vertices - e.n_vertices) <= max(2, e.n_vertices // 3)


def test_polygons_of_rendered_shapes_have_their_corners() -> None:
    left, _ = stereo_cameras()
    objects = random_scene(8, seed=4, shapes=("square", "triangle", "hexagon", "cross"))
    view = render(left, objects)
    borders = find_borders(np.where(view.image[:, :, 0] < 128, 255, 0).astype(np.uint8))
    polys = polygonize_borders(borders, 4.0)
    for poly in polys:
        centre = poly.border.mean(0)
        k = int(np.argmin([np.hypot(*(v.mean(0) - centre)) for v in view.vertices_px]))
        true = view.vertices_px[k]
        assert poly.n_vertices == len(true)
        # Refined corners sit within about a pixel of the true (sub-pixel) corners.
        d = np.hypot(*(poly.refined[:, None, :] - true[None]).transpose(2, 0, 1)).min(1)
        assert np.median(d) < 1.0


def test_bad_parameters() -> None:
    b = _scene_borders(1)
    with pytest.raises(VisionError):
        polygonize_borders(b, 0.0)
    with pytest.raises(VisionError):
        polygonize_borders(b, 4.0, delta=5.0)
    assert polygonize_borders([], 4.0) == []
    tiny = polygonize_borders([np.array([[3, 3]], np.int32)], 4.0)
    assert tiny[0].n_vertices == 1


def test_batched_images_with_crossing_borders_give_the_same_polygons() -> None:
    # Two "images" whose borders cross, plus a one-pixel-wide spur (pixels visited twice).
    a = np.zeros((120, 120), np.uint8)
    cv2.rectangle(a, (20, 20), (80, 70), 255, -1)
    cv2.line(a, (80, 45), (110, 45), 255, 1)
    b = np.zeros((120, 120), np.uint8)
    cv2.circle(b, (75, 65), 30, 255, -1)
    ba, bb = find_borders(a), find_borders(b)
    alone = polygonize_borders(ba, 4.0) + polygonize_borders(bb, 4.0)
    for layers in (None, [0] * len(ba) + [1] * len(bb)):
        both = polygonize_borders(ba + bb, 4.0, layers=layers)
        for p, q in zip(alone, both, strict=True):
            assert np.array_equal(p.vertex_index, q.vertex_index)
            assert np.allclose(p.refined, q.refined)
            assert max_border_distance(q) <= 4.0 + 1e-9
    with pytest.raises(VisionError):
        polygonize_borders(ba + bb, 4.0, layers=[0])


def test_far_coordinates_take_the_float64_path_and_give_the_same_polygons() -> None:
    # Run tests use exact float32 arithmetic only for coordinates below 2048 px; beyond it float64.
    borders = _scene_borders(3)
    near = polygonize_borders(borders, 4.0)
    far = polygonize_borders([b + np.int32(3000) for b in borders], 4.0)
    for p, q in zip(near, far, strict=True):
        assert np.array_equal(p.vertex_index, q.vertex_index)
        assert np.allclose(p.refined + 3000.0, q.refined)
        assert max_border_distance(q) <= 4.0 + 1e-9
