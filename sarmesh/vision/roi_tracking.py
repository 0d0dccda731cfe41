"""Regions of interest: where to look in the next frame.

* :class:`RoiPredictor` - the paper's idea: when an object's velocity and acceleration are known,
  predict where it will be and search only a window around it (constant-acceleration model on the
  box centre; the window grows with the time since the last sighting).
* :func:`coarse_rois` - the paper's coarse scan (every ``step``-th row and column) done on the whole
  array at once: boxes around everything the sparse grid sees, padded by one step.
"""

from __future__ import annotations

from collections import deque

import cv2
import numpy as np

from sarmesh.vision._types import U8Array
from sarmesh.vision.stereo_pipeline import Roi


class RoiPredictor:
    """Tracks one object's box ``(x, y, w, h)`` (px) over time (s) and predicts a search window."""

    def __init__(self, *, margin_px: float = 12.0, growth: float = 0.25, history: int = 3) -> None:
        self.margin_px = margin_px
        self.growth = growth
        self._obs: deque[tuple[float, np.ndarray, np.ndarray]] = deque(maxlen=history)

    def update(self, t_s: float, box: tuple[int, int, int, int]) -> None:
        """Record a sighting at time ``t_s``."""
        x, y, w, h = box
        self._obs.append((t_s, np.array([x + w / 2.0, y + h / 2.0]), np.array([w, h], np.float64)))

    def predict(self, t_s: float, frame_size: tuple[int, int]) -> Roi | None:
        """The window to search at ``t_s`` (clipped to ``frame_size = (w, h)``), None before any sighting."""
        if not self._obs:
            return None
        t2, c2, s2 = self._obs[-1]
        centre, v, a = c2, np.zeros(2), np.zeros(2)
        if len(self._obs) >= 2:
            t1, c1, _ = self._obs[-2]
            v = (c2 - c1) / max(t2 - t1, 1e-6)
            if len(self._obs) >= 3:
                t0, c0, _ = self._obs[-3]
                v_prev = (c1 - c0) / max(t1 - t0, 1e-6)
                a = (v - v_prev) / max(0.5 * (t2 - t0), 1e-6)
        dt = t_s - t2
        centre = c2 + v * dt + 0.5 * a * dt * dt
        half = s2 / 2.0 * (1.0 + self.growth) + self.margin_px + np.abs(v) * abs(dt) * 0.5
        x0, y0 = np.floor(centre - half).astype(int)
        x1, y1 = np.ceil(centre + half).astype(int)
        w, h = frame_size
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
        if x1 <= x0 or y1 <= y0:
            return None
        return (int(x0), int(y0), int(x1 - x0), int(y1 - y0))


def coarse_rois(mask: U8Array, step: int = 10) -> list[Roi]:
    """Boxes around objects at least ``step`` px wide found on a ``step``-spaced grid of ``mask``."""
    grid = np.ascontiguousarray(mask[::step, ::step])
    n, _, stats, _ = cv2.connectedComponentsWithStats((grid != 0).view(np.uint8), connectivity=8)
    h, w = mask.shape[:2]
    out = []
    for k in range(1, n):
        gx, gy, gw, gh = (
            int(stats[k, c]) for c in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT)
        )
        x0, y0 = max(0, (gx - 1) * step), max(0, (gy - 1) * step)
        x1, y1 = min(w, (gx + gw + 1) * step), min(h, (gy + gh + 1) * step)
        out.append((x0, y0, x1 - x0, y1 - y0))
    return out
