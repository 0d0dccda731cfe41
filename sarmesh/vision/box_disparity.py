"""Where a box found in the left image lies in the right one, to a fraction of a pixel, by normalised
cross-correlation of the box's pixels (template matching), coarse to fine.

Sliding-window detectors (HOG people) place their boxes on a stride and scale grid: the two images' box
centres can be several pixels apart from the true correspondence, which at 16 px of disparity (a person
8 m from a 230 mm rig) is a depth error of tens of per cent. The left box's pixels are the same surface in
the right image, shifted by the disparity, so matching them recovers the shift (the box's contents sit at
nearly one depth, which holds for a person a few metres away).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from sarmesh.errors import VisionError
from sarmesh.vision._types import AnyArray

_COARSE_MAX_PX = 64  # the coarse pass shrinks the template to at most this height
_MIN_PATCH_PX = 8
MIN_SCORE = 0.6  # normalised correlation below this is no correspondence


def _gray(image: AnyArray) -> AnyArray:
    g = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    return np.ascontiguousarray(g, dtype=np.float32)


def _peak(scores: AnyArray, unique: float = 0.0, apart: int = 1) -> tuple[float, float, float] | None:
    """(x, y, score) of the best match, with a parabola through its neighbours for sub-pixel x and y; None
    unless it beats every match more than ``apart`` columns away by ``unique``."""
    _, best, _, (px, py) = cv2.minMaxLoc(scores)
    if unique > 0.0:
        others = np.concatenate([scores[:, : max(px - apart, 0)].ravel(), scores[:, px + apart + 1 :].ravel()])
        if len(others) and best - float(others.max()) < unique:
            return None  # two places look alike (e.g. two people): no way to tell which

    def vertex(a: float, b: float, c: float) -> float:
        den = a - 2.0 * b + c
        return 0.0 if den >= 0.0 else float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))

    h, w = scores.shape
    dx = vertex(scores[py, px - 1], scores[py, px], scores[py, px + 1]) if 0 < px < w - 1 else 0.0
    dy = vertex(scores[py - 1, px], scores[py, px], scores[py + 1, px]) if 0 < py < h - 1 else 0.0
    return px + dx, py + dy, float(best)


def match_box(
    left: AnyArray,
    right: AnyArray,
    box_px: tuple[int, int, int, int],
    point_px: tuple[float, float],
    guess_px: tuple[float, float],
    search_px: tuple[float, float],
    unique: float = 0.0,
    taken_u: Sequence[tuple[float, float]] = (),
) -> tuple[float, float, float] | None:
    """Where ``point_px`` (inside the left ``box_px``) lies in ``right``: (u, v, score), searched within
    ``search_px`` (x, y) of ``guess_px`` but not at a ``u`` inside any ``taken_u`` interval (where other
    objects already are); None when the box is too small, nothing correlates, or (with ``unique``) a second
    place half a box or more away correlates within ``unique`` of the best."""
    gl, gr = _gray(left), _gray(right)
    if gl.shape != gr.shape:
        raise VisionError(f"left and right images differ in size: {gl.shape} vs {gr.shape}")
    ih, iw = gl.shape
    x, y, w, h = box_px
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, iw), min(y + h, ih)
    if x1 - x0 < _MIN_PATCH_PX or y1 - y0 < _MIN_PATCH_PX:
        return None
    patch = gl[y0:y1, x0:x1]
    if float(patch.std()) < 1e-3:
        return None  # a flat patch correlates with any flat area
    # Offset of the point inside the patch; the patch's top-left lands at guess - offset.
    ox, oy = point_px[0] - x0, point_px[1] - y0
    f = max(1, (y1 - y0) // _COARSE_MAX_PX)
    sx, sy = search_px

    def window(cx: float, cy: float, rx: float, ry: float) -> tuple[int, int, AnyArray] | None:
        """The right-image region in which the patch's top-left may move ±(rx, ry) around (cx, cy)."""
        wx0, wy0 = int(np.floor(cx - rx)), int(np.floor(cy - ry))
        wx1, wy1 = int(np.ceil(cx + rx)) + (x1 - x0), int(np.ceil(cy + ry)) + (y1 - y0)
        wx0, wy0, wx1, wy1 = max(wx0, 0), max(wy0, 0), min(wx1, iw), min(wy1, ih)
        if wx1 - wx0 < x1 - x0 or wy1 - wy0 < y1 - y0:
            return None
        return wx0, wy0, gr[wy0:wy1, wx0:wx1]

    def block(scores: AnyArray, u0: float, step: float) -> AnyArray:
        """Scores with the columns whose point would fall in a taken interval ruled out."""
        if taken_u:
            u = u0 + ox + step * np.arange(scores.shape[1])
            out = np.array([(u >= a) & (u <= b) for a, b in taken_u]).any(axis=0)
            scores[:, out] = -1.0
        return scores

    tl = (guess_px[0] - ox, guess_px[1] - oy)
    if f > 1:
        coarse = window(tl[0], tl[1], sx, sy)
        if coarse is None:
            return None
        cx0, cy0, region = coarse
        small = cv2.resize(patch, ((x1 - x0) // f, (y1 - y0) // f), interpolation=cv2.INTER_AREA)
        small_region = cv2.resize(region, (region.shape[1] // f, region.shape[0] // f), interpolation=cv2.INTER_AREA)
        if small_region.shape[0] < small.shape[0] or small_region.shape[1] < small.shape[1]:
            return None
        scores = block(cv2.matchTemplate(small_region, small, cv2.TM_CCOEFF_NORMED), cx0, f)
        found = _peak(scores, unique, small.shape[1] // 2)
        if found is None:
            return None
        px, py, _ = found
        tl = (cx0 + px * f, cy0 + py * f)
        sx = sy = float(f + 1)
    fine = window(tl[0], tl[1], sx, sy)
    if fine is None:
        return None
    fx0, fy0, region = fine
    wide = unique if f == 1 else 0.0  # the coarse pass already judged the wide search
    found = _peak(block(cv2.matchTemplate(region, patch, cv2.TM_CCOEFF_NORMED), fx0, 1.0), wide, (x1 - x0) // 2)
    if found is None:
        return None
    px, py, score = found
    if not score >= MIN_SCORE:
        return None
    return fx0 + px + ox, fy0 + py + oy, score
