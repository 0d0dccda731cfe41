"""How much of an area a path covers when it sweeps a swath of a given width (raster estimate)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence

import numpy as np
import numpy.typing as npt

from sarmesh.agents.common.control.boustrophedon import Grid
from sarmesh.agents.common.control.pose import Point

FloatArray = npt.NDArray[np.float64]


def _inside(polygon: Sequence[Point], x: FloatArray, y: FloatArray) -> npt.NDArray[np.bool_]:
    inside = np.zeros(x.shape, dtype=bool)
    n = len(polygon)
    for i in range(n):
        (x0, y0), (x1, y1) = polygon[i], polygon[(i + 1) % n]
        if y0 == y1:
            continue
        crosses = (y0 <= y) != (y1 <= y)
        x_at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < x_at)
    return inside


def _near_path(path: Sequence[Point], x: FloatArray, y: FloatArray, radius: float) -> npt.NDArray[np.bool_]:
    near = np.zeros(x.shape, dtype=bool)
    pts = list(path)
    if len(pts) == 1:
        pts = pts * 2
    r2 = radius * radius
    for (ax, ay), (bx, by) in itertools.pairwise(pts):
        dx, dy = bx - ax, by - ay
        length2 = dx * dx + dy * dy
        if length2 == 0.0:
            t: FloatArray | float = 0.0
        else:
            t = np.clip(((x - ax) * dx + (y - ay) * dy) / length2, 0.0, 1.0)
        px, py = ax + t * dx, ay + t * dy
        near |= (x - px) ** 2 + (y - py) ** 2 <= r2
    return near


def coverage_fraction(
    path: Sequence[Point], sweep_width_m: float, polygon: Sequence[Point], resolution_m: float | None = None
) -> float:
    """Fraction (0..1) of ``polygon``'s area within ``sweep_width_m / 2`` of the polyline ``path``."""
    if not path:
        return 0.0
    res = resolution_m or sweep_width_m / 10.0
    xs = [p[0] for p in polygon]
    ys = [p[1] for p in polygon]
    gx, gy = np.meshgrid(np.arange(min(xs) + 0.5 * res, max(xs), res), np.arange(min(ys) + 0.5 * res, max(ys), res))
    inside = _inside(polygon, gx, gy)
    total = int(inside.sum())
    if total == 0:
        return 0.0
    covered = _near_path(path, gx[inside], gy[inside], 0.5 * sweep_width_m)
    return float(covered.sum()) / total


def cells_covered(
    grid: Grid, cells: Iterable[tuple[int, int]], path: Sequence[Point], sweep_width_m: float
) -> list[tuple[int, int]]:
    """The cells whose centre lies within ``sweep_width_m / 2`` of the polyline ``path`` (e.g. the
    track driven so far), in the order given."""
    chosen = list(cells)
    if not chosen or not path:
        return []
    centres = np.array([grid.cell_center(r, c) for r, c in chosen], dtype=np.float64)
    near = _near_path(path, centres[:, 0], centres[:, 1], 0.5 * sweep_width_m + 1e-9)
    return [cell for cell, hit in zip(chosen, near.tolist(), strict=True) if hit]


def path_length(path: Sequence[Point]) -> float:
    """Length (m) of a polyline."""
    return sum(math.dist(a, b) for a, b in itertools.pairwise(path))
