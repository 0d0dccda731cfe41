"""Boustrophedon (lawnmower) coverage paths inside a polygon or a set of grid cells.

Lanes run along the sweep direction, ``sweep_width_m`` apart at most, the outer ones ``sweep_width_m/2``
inside the area so the swath reaches the boundary; lane ends are inset by ``inset_m`` (default 0.25 of a
swath: a round swath at a lane end misses the corners, and the real track rounds them further).
For a polygon the default direction is parallel to the convex-hull edge that minimises the
polygon's width across it, which minimises the number of lanes (and turns). Lanes broken by a
non-convex boundary become several segments, visited greedily nearest-endpoint-first, which
reduces to the classic alternating order on a convex area.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from sarmesh.agents.common.control.pose import Point
from sarmesh.errors import PlanningError


@dataclass(frozen=True)
class Grid:
    """A row-major grid (mirrors ``schemas.GridSpec``): cell (0, 0) has its corner at the origin,
    rows grow north (+y), columns east (+x); sizes in metres."""

    origin_x_m: float
    origin_y_m: float
    cell_size_m: float
    width: int
    height: int

    def cell_center(self, row: int, col: int) -> Point:
        return (self.origin_x_m + (col + 0.5) * self.cell_size_m, self.origin_y_m + (row + 0.5) * self.cell_size_m)


Segment = tuple[Point, Point]
DEFAULT_INSET_FRAC = 0.25


def _rotate(p: Point, c: float, s: float) -> Point:
    return (c * p[0] - s * p[1], s * p[0] + c * p[1])


def _convex_hull(points: Sequence[Point]) -> list[Point]:
    pts = sorted(set(points))
    if len(pts) < 3:
        return pts

    def cross(o: Point, a: Point, b: Point) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[Point] = []
    upper: list[Point] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return lower[:-1] + upper[:-1]


def best_sweep_direction(polygon: Sequence[Point]) -> float:
    """Direction (rad) of lanes giving the fewest lanes: along the hull edge of minimum width."""
    hull = _convex_hull(polygon)
    best, best_width = 0.0, math.inf
    for i in range(len(hull)):
        a, b = hull[i], hull[(i + 1) % len(hull)]
        angle = math.atan2(b[1] - a[1], b[0] - a[0])
        c, s = math.cos(-angle), math.sin(-angle)
        ys = [_rotate(p, c, s)[1] for p in hull]
        width = max(ys) - min(ys)
        if width < best_width - 1e-9:
            best, best_width = angle, width
    return best


def _lane_offsets(lo: float, hi: float, sweep_width_m: float) -> list[float]:
    span = hi - lo
    if span <= sweep_width_m:
        return [0.5 * (lo + hi)]
    n = math.ceil(span / sweep_width_m - 1e-9)
    step = (span - sweep_width_m) / (n - 1) if n > 1 else 0.0
    return [lo + 0.5 * sweep_width_m + k * step for k in range(n)]


def _line_intervals(polygon: Sequence[Point], y: float) -> list[tuple[float, float]]:
    xs: list[float] = []
    n = len(polygon)
    for i in range(n):
        (x0, y0), (x1, y1) = polygon[i], polygon[(i + 1) % n]
        if (y0 <= y < y1) or (y1 <= y < y0):
            xs.append(x0 + (y - y0) * (x1 - x0) / (y1 - y0))
    xs.sort()
    return [(xs[i], xs[i + 1]) for i in range(0, len(xs) - 1, 2)]


def _inset(intervals: Iterable[tuple[float, float]], inset_m: float) -> list[tuple[float, float]]:
    out = []
    for a, b in intervals:
        if b - a > 2.0 * inset_m:
            out.append((a + inset_m, b - inset_m))
        else:
            mid = 0.5 * (a + b)
            out.append((mid, mid))
    return out


def _order(segments: list[Segment], start: Point | None) -> list[Point]:
    """Greedy nearest-endpoint tour over the lane segments, entering each at its nearer end."""
    if not segments:
        raise PlanningError("the area has no room for a single lane")
    remaining = list(segments)
    if start is None:
        first = min(range(len(remaining)), key=lambda i: (remaining[i][0][1], remaining[i][0][0]))
        seg = remaining.pop(first)
        path = [seg[0], seg[1]]
    else:
        path = [start]
    while remaining:
        here = path[-1]
        best_i, best_d, flip = 0, math.inf, False
        for i, (a, b) in enumerate(remaining):
            da, db = math.dist(here, a), math.dist(here, b)
            if da < best_d:
                best_i, best_d, flip = i, da, False
            if db < best_d:
                best_i, best_d, flip = i, db, True
        a, b = remaining.pop(best_i)
        path.extend((b, a) if flip else (a, b))
    if start is not None:
        path = path[1:]
    out = [path[0]]
    for p in path[1:]:
        if math.dist(p, out[-1]) > 1e-9:
            out.append(p)
    return out


def _check_width(sweep_width_m: float) -> None:
    if not (math.isfinite(sweep_width_m) and sweep_width_m > 0.0):
        raise PlanningError(f"sweep width must be a positive number of metres, got {sweep_width_m!r}")


def boustrophedon_polygon(
    polygon: Sequence[Point],
    sweep_width_m: float,
    *,
    direction_rad: float | None = None,
    inset_m: float | None = None,
    start: Point | None = None,
) -> list[Point]:
    """Waypoints (m) of a lawnmower path covering ``polygon`` (a simple polygon, vertices in order)."""
    _check_width(sweep_width_m)
    if len(polygon) < 3:
        raise PlanningError(f"a coverage polygon needs at least 3 vertices, got {len(polygon)}")
    angle = best_sweep_direction(polygon) if direction_rad is None else direction_rad
    c, s = math.cos(-angle), math.sin(-angle)
    local = [_rotate(p, c, s) for p in polygon]
    ys = [p[1] for p in local]
    inset = DEFAULT_INSET_FRAC * sweep_width_m if inset_m is None else inset_m
    segments: list[Segment] = []
    for y in _lane_offsets(min(ys), max(ys), sweep_width_m):
        for a, b in _inset(_line_intervals(local, y), inset):
            segments.append(((a, y), (b, y)))
    local_start = None if start is None else _rotate(start, c, s)
    path = _order(segments, local_start)
    cb, sb = math.cos(angle), math.sin(angle)
    return [_rotate(p, cb, sb) for p in path]


def boustrophedon_cells(
    grid: Grid,
    cells: Iterable[tuple[int, int]],
    sweep_width_m: float,
    *,
    inset_m: float | None = None,
    start: Point | None = None,
) -> list[Point]:
    """Waypoints (m) of a lawnmower path (lanes east-west) covering the ``(row, col)`` cells."""
    _check_width(sweep_width_m)
    chosen = {(r, c) for r, c in cells if 0 <= r < grid.height and 0 <= c < grid.width}
    if not chosen:
        raise PlanningError("no assigned cell lies inside the grid")
    cs = grid.cell_size_m
    rows = sorted({r for r, _ in chosen})
    y_lo = grid.origin_y_m + rows[0] * cs
    y_hi = grid.origin_y_m + (rows[-1] + 1) * cs
    inset = min(DEFAULT_INSET_FRAC * sweep_width_m, 0.5 * cs) if inset_m is None else inset_m
    by_row: dict[int, set[int]] = {}
    for r, c in chosen:
        by_row.setdefault(r, set()).add(c)
    segments: list[Segment] = []
    for y in _lane_offsets(y_lo, y_hi, sweep_width_m):
        r_lo = math.floor((y - 0.5 * sweep_width_m - grid.origin_y_m) / cs + 1e-9)
        r_hi = math.ceil((y + 0.5 * sweep_width_m - grid.origin_y_m) / cs - 1e-9) - 1
        cols = sorted(set().union(*(by_row.get(r, set()) for r in range(r_lo, r_hi + 1))))
        runs: list[tuple[float, float]] = []
        for col in cols:
            x0 = grid.origin_x_m + col * cs
            if runs and abs(runs[-1][1] - x0) < 1e-9:
                runs[-1] = (runs[-1][0], x0 + cs)
            else:
                runs.append((x0, x0 + cs))
        for a, b in _inset(runs, inset):
            segments.append(((a, y), (b, y)))
    return _order(segments, start)
