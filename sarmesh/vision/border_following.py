"""Border following: the outer border of every object in a binary mask, as ordered pixel chains.

Two implementations of the same borders:

* :func:`borders_bf8` / :func:`borders_bf4` - the paper's BF8 / BF4: Moore-neighbour tracing in the
  8- or 4-neighbourhood with Jacob's stopping criterion, pure Python over the pixel bytes (reference);
* :func:`find_borders` - ``cv2.findContours`` (Suzuki & Abe), the fast default. For 8-connectivity it
  visits the same pixels in the same order (tests/vision prove it), for every object in one raster scan.

A border is an ``int32`` array (N, 2) of ``(x, y)`` pixels, counter-clockwise on screen (OpenCV's
orientation for outer borders); a pixel on a one-pixel-wide part appears once per visit. Objects are
the non-zero pixels; one border per 8-connected object (4-connected for BF4), nested ones included.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from sarmesh.errors import VisionError
from sarmesh.vision._types import I32Array, U8Array
from sarmesh.vision.image_checks import check_image

# 8-neighbourhood in counter-clockwise order on screen (y grows down): W, SW, S, SE, E, NE, N, NW.
_DIRS8: tuple[tuple[int, int], ...] = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))


def _check_mask(mask: U8Array) -> U8Array:
    mask = check_image(mask, name="mask", channels=(1,))
    if mask.dtype != np.uint8:
        raise VisionError(f"mask must be uint8, got {mask.dtype}")
    return mask.reshape(mask.shape[0], mask.shape[1])


def _start_pixels(mask: U8Array, connectivity: int) -> list[tuple[int, int]]:
    """The first pixel in raster order of each object (its west neighbour is background)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats((mask != 0).view(np.uint8), connectivity=connectivity)
    starts = []
    for k in range(1, n):
        top, left = int(stats[k, cv2.CC_STAT_TOP]), int(stats[k, cv2.CC_STAT_LEFT])
        row = labels[top, left : left + int(stats[k, cv2.CC_STAT_WIDTH])]
        starts.append((left + int(np.argmax(row == k)), top))
    return starts


def _padded(mask: U8Array) -> tuple[bytes, int]:
    pad = np.zeros((mask.shape[0] + 2, mask.shape[1] + 2), np.uint8)
    pad[1:-1, 1:-1] = mask != 0
    return pad.tobytes(), pad.shape[1]


def _unflatten(path: list[int], width: int) -> I32Array:
    idx = np.asarray(path, np.int64)
    return np.stack([idx % width - 1, idx // width - 1], axis=1).astype(np.int32)


def follow_border_bf8(pixels: bytes, width: int, start: int) -> list[int]:
    """Moore-neighbour tracing (8-neighbourhood) from ``start`` with Jacob's stopping criterion.

    ``pixels`` is a zero-padded row-major 0/1 image of row length ``width``; indices are flat. The
    start's west neighbour must be background. Jacob's criterion: the walk stops when it enters the
    first pixel after the start again with the same backtrack (background) neighbour as the first time.
    """
    off = [dx + dy * width for dx, dy in _DIRS8]
    p, back = start, 0
    path = [start]
    first: tuple[int, int] | None = None
    while True:
        for k in range(1, 9):
            d = (back + k) & 7
            if pixels[p + off[d]]:
                break
        else:
            return path  # an isolated pixel
        p += off[d]
        # The neighbour examined just before the hit is background; seen from the new pixel it is
        # always an orthogonal neighbour, at index d-2 (d even) or d-3 (d odd).
        back = (d + 6) & 6
        if first is None:
            first = (p, back)
        elif (p, back) == first:
            path.pop()  # the start pixel, entered again just before
            return path
        path.append(p)


def follow_border_bf4(pixels: bytes, width: int, start: int) -> list[int]:
    """Moore tracing in the 4-neighbourhood (only orthogonal moves) with Jacob's stopping criterion.

    The walk visits the object pixels that touch the background in their 8-neighbourhood: a 4-connected
    border, thicker than BF8's, as the paper says.
    """
    off = [dx + dy * width for dx, dy in _DIRS8]
    p, back = start, 0
    path = [start]
    first: tuple[int, int] | None = None
    while True:
        prev = back
        for k in range(1, 9):
            d = (back + k) & 7
            if d & 1:
                continue  # diagonal positions are not in the 4-neighbourhood
            if pixels[p + off[d]]:
                break
            prev = d
        else:
            return path
        q = p + off[d]
        # The last background neighbour examined (``prev``) becomes the backtrack, seen from q.
        c = p + off[prev] - q
        p = q
        back = off.index(c)
        if first is None:
            first = (p, back)
        elif (p, back) == first:
            path.pop()
            return path
        path.append(p)


def _borders_python(mask: U8Array, connectivity: int, follow: Callable[[bytes, int, int], list[int]]) -> list[I32Array]:
    mask = _check_mask(mask)
    pixels, width = _padded(mask)
    return [
        _unflatten(follow(pixels, width, (y + 1) * width + x + 1), width) for x, y in _start_pixels(mask, connectivity)
    ]


def borders_bf8(mask: U8Array) -> list[I32Array]:
    """Outer borders of all 8-connected objects by pure-Python BF8 (reference implementation)."""
    return _borders_python(mask, 8, follow_border_bf8)


def borders_bf4(mask: U8Array) -> list[I32Array]:
    """Outer borders of all 4-connected objects by pure-Python BF4."""
    return _borders_python(mask, 4, follow_border_bf4)


def find_borders(mask: U8Array, *, nested: bool = True, simple: bool = False) -> list[I32Array]:
    """Outer borders of all 8-connected objects via ``cv2.findContours``.

    ``nested=False`` skips objects lying inside another object's hole (a little faster).
    ``simple=True`` keeps only the end points of straight runs (lossless: every dropped pixel lies on
    the segment between its kept neighbours).
    """
    mask = _check_mask(mask)
    mode = cv2.RETR_CCOMP if nested else cv2.RETR_EXTERNAL
    approx = cv2.CHAIN_APPROX_SIMPLE if simple else cv2.CHAIN_APPROX_NONE
    contours, hierarchy = cv2.findContours(mask, mode, approx)
    if not contours:
        return []
    if nested:
        # In the two-level hierarchy, outer borders are the contours without a parent.
        outer = hierarchy[0][:, 3] < 0
        contours = [c for c, keep in zip(contours, outer, strict=True) if keep]
    return [np.asarray(c.reshape(-1, 2), np.int32) for c in contours]
