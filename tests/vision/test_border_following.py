from __future__ import annotations

import cv2
import numpy as np
import pytest

from sarmesh.errors import VisionError
from sarmesh.vision.border_following import borders_bf4, borders_bf8, find_borders
from sarmesh.vision.scene import random_scene, render, stereo_cameras


def _canon(borders: list[np.ndarray]) -> list[bytes]:
    return sorted(b.astype(np.int32).tobytes() for b in borders)


def _random_masks(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    masks: list[np.ndarray] = []
    for k in range(n):
        m = (rng.random((24, 32)) < rng.uniform(0.15, 0.7)).astype(np.uint8) * 255
        if k % 2:
            m = np.asarray(cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)), np.uint8)
        masks.append(m)
    return masks


def test_bf8_equals_opencv_on_random_masks_pixel_for_pixel() -> None:
    # Same start pixel, same order, same revisits of one-pixel-wide parts, for every object.
    for m in _random_masks(120):
        assert _canon(borders_bf8(m)) == _canon(find_borders(m))


def test_bf8_equals_opencv_on_a_rendered_scene() -> None:
    left, _ = stereo_cameras()
    img = render(left, random_scene(8, seed=3)).image
    mask = np.where(img[:, :, 0] < 128, 255, 0).astype(np.uint8)
    ours, cv = borders_bf8(mask), find_borders(mask)
    assert len(ours) == 8
    assert _canon(ours) == _canon(cv)


def test_single_pixels_lines_and_nested_objects() -> None:
    m = np.zeros((12, 12), np.uint8)
    m[1, 1] = 255  # isolated pixel
    m[3, 2:9] = 255  # one-pixel line: traced out and back
    m[6:11, 5:11] = 255
    m[7:10, 6:10] = 0  # a hole ...
    m[8, 8] = 255  # ... with an object inside it
    ours = borders_bf8(m)
    assert _canon(ours) == _canon(find_borders(m))
    assert sorted(len(b) for b in ours) == [1, 1, 12, 18]


def test_bf4_border_is_4_connected_and_thicker() -> None:
    m = np.zeros((40, 40), np.uint8)
    cv2.circle(m, (20, 20), 12, 255, -1)
    (b4,) = borders_bf4(m)
    (b8,) = borders_bf8(m)
    steps = np.abs(np.diff(np.vstack([b4, b4[:1]]), axis=0)).sum(1)
    assert (steps == 1).all()
    assert len(b4) > len(b8)
    assert {tuple(p) for p in b8} <= {tuple(p) for p in b4}
    # BF4's pixels are exactly the object pixels with background among their 8 neighbours.
    eroded = cv2.erode(m, np.ones((3, 3), np.uint8))
    expected = {(int(x), int(y)) for y, x in zip(*np.nonzero((m > 0) & (eroded == 0)), strict=True)}
    assert {tuple(int(v) for v in p) for p in b4} == expected


def test_masks_are_validated() -> None:
    with pytest.raises(VisionError):
        find_borders(np.zeros((0, 0), np.uint8))
    with pytest.raises(VisionError):
        borders_bf8(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(VisionError):
        find_borders(np.zeros((10, 10), np.float32))
    assert find_borders(np.zeros((10, 10), np.uint8)) == []
