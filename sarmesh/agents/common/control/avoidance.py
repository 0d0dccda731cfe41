"""Obstacle avoidance: an inflated obstacle map, a blocked-path check, and re-planning around obstacles.

Obstacles arrive as points (vision detections) or occupied map cells. Each is inflated by the robot's
radius plus a margin onto a fine hashed grid, so "is this point safe" is one set lookup. When the
path ahead crosses an inflated cell the follower stops and :func:`replan_around` splices in an A*
detour to the first waypoint beyond the blockage, dropping waypoints that lie inside obstacles.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable, Sequence

import numpy as np
from scipy import ndimage

from sarmesh.agents.common.control.boustrophedon import Grid
from sarmesh.agents.common.control.grid_astar import Cell, astar
from sarmesh.agents.common.control.pose import Point
from sarmesh.errors import PlanningError

# A map layer's occupied area is rasterised at the obstacle resolution; cap it (≈ 400 x 400 m at 0.1 m).
_MAX_LAYER_CELLS = 16_000_000


class ObstacleMap:
    """Obstacles inflated by ``inflation_m`` (robot radius + margin) on a ``resolution_m`` grid.

    Two zones, for hysteresis: a path is *blocked* when it enters ``inflation_m``; detours are
    *planned* ``clearance_m`` further out, so tracking error on a detour does not trigger the next
    re-plan, and the driven track keeps the margin.

    Thread-safe for one writer and many readers: the blocked set is copied on write and swapped, so a
    control loop checking its path never sees a half-applied update. Points (vision detections) only
    accumulate; a map layer's contribution is replaced whole by :meth:`set_layer`.
    """

    def __init__(self, inflation_m: float, resolution_m: float = 0.1, clearance_m: float = 0.0) -> None:
        if not (inflation_m >= 0.0 and resolution_m > 0.0 and clearance_m >= 0.0):
            raise ValueError(
                f"bad obstacle map geometry: inflation {inflation_m}, resolution {resolution_m}, "
                f"clearance {clearance_m}"
            )
        self.inflation_m = inflation_m
        self.resolution_m = resolution_m
        self.clearance_m = clearance_m
        self._write = threading.Lock()
        self._hard = _Zone(inflation_m, resolution_m)
        self._plan = _Zone(inflation_m + clearance_m, resolution_m) if clearance_m > 0.0 else self._hard
        self._points: tuple[Point, ...] = ()
        self.version = 0

    def cell(self, point: Point) -> Cell:
        return (math.floor(point[1] / self.resolution_m), math.floor(point[0] / self.resolution_m))

    def center(self, cell: Cell) -> Point:
        return ((cell[1] + 0.5) * self.resolution_m, (cell[0] + 0.5) * self.resolution_m)

    @property
    def points(self) -> tuple[Point, ...]:
        return self._points

    def add_point(self, x_m: float, y_m: float) -> None:
        self.add_points([(x_m, y_m)])

    def add_points(self, points: Iterable[Point]) -> None:
        """Add obstacle points (m, mission frame); a non-finite one raises ValueError and adds nothing."""
        pts = [(float(x), float(y)) for x, y in points]
        for x, y in pts:
            if not (math.isfinite(x) and math.isfinite(y)):
                raise ValueError(f"obstacle point ({x!r}, {y!r}) is not finite")
        if not pts:
            return
        cells = [self.cell(p) for p in pts]
        with self._write:
            for zone in self._zones():
                zone.add_cells(cells)
            self._points = self._points + tuple(pts)
            self.version += 1

    def add_cells(self, grid: Grid, cells: Iterable[tuple[int, int]]) -> None:
        """Mark map cells occupied (accumulating, like points); see :meth:`set_layer` to replace a layer."""
        chosen = list(cells)
        with self._write:
            for zone in self._zones():
                zone.add_area(grid, chosen)
            self.version += 1

    def set_layer(self, name: str, grid: Grid, cells: Iterable[tuple[int, int]]) -> None:
        """Replace layer ``name``'s occupied ``(row, col)`` cells (their whole area, inflated)."""
        chosen = list(cells)
        with self._write:
            changed = [zone.set_layer(name, grid, chosen) for zone in self._zones()]
            if any(changed):
                self.version += 1

    def _zones(self) -> list[_Zone]:
        return [self._hard] if self._plan is self._hard else [self._hard, self._plan]

    def is_blocked(self, point: Point) -> bool:
        return self.cell(point) in self._hard.blocked

    def blocked_cell(self, cell: Cell) -> bool:
        return cell in self._hard.blocked

    def plan_blocked(self, point: Point) -> bool:
        """Inside the planning zone (inflation + clearance)."""
        return self.cell(point) in self._plan.blocked

    def plan_blocked_cell(self, cell: Cell) -> bool:
        return cell in self._plan.blocked

    def segment_blocked(self, a: Point, b: Point, *, plan: bool = False) -> bool:
        blocked = (self._plan if plan else self._hard).blocked
        if not blocked:
            return False
        n = max(1, math.ceil(math.dist(a, b) / (0.5 * self.resolution_m)))
        res = self.resolution_m
        for k in range(n + 1):
            x = a[0] + (b[0] - a[0]) * k / n
            y = a[1] + (b[1] - a[1]) * k / n
            if (math.floor(y / res), math.floor(x / res)) in blocked:
                return True
        return False


class _Zone:
    """Cells within ``inflation_m`` of any obstacle; copy-on-write frozenset in :attr:`blocked`."""

    def __init__(self, inflation_m: float, resolution_m: float) -> None:
        self.resolution_m = resolution_m
        r = math.ceil(inflation_m / resolution_m)
        self._reach = (inflation_m / resolution_m + 0.5) ** 2
        self._radius = r
        span = range(-r, r + 1)
        self._stamp = [(dr, dc) for dr in span for dc in span if dr * dr + dc * dc <= self._reach]
        self._from_points: set[Cell] = set()
        self._layers: dict[str, frozenset[Cell]] = {}
        self.blocked: frozenset[Cell] = frozenset()

    def add_cells(self, cells: Iterable[Cell]) -> None:
        for r, c in cells:
            self._from_points.update((r + dr, c + dc) for dr, dc in self._stamp)
        self._publish()

    def add_area(self, grid: Grid, cells: list[tuple[int, int]]) -> None:
        self._from_points |= self._inflate_cells(grid, cells)
        self._publish()

    def set_layer(self, name: str, grid: Grid, cells: list[tuple[int, int]]) -> bool:
        inflated = frozenset(self._inflate_cells(grid, cells))
        if self._layers.get(name) == inflated:
            return False
        self._layers[name] = inflated
        self._publish()
        return True

    def _publish(self) -> None:
        # Readers keep the old frozenset until they look again: never a half-applied update.
        blocked = set(self._from_points)
        for layer in self._layers.values():
            blocked |= layer
        self.blocked = frozenset(blocked)

    def _inflate_cells(self, grid: Grid, cells: list[tuple[int, int]]) -> set[Cell]:
        """Fine cells within the inflation of the area of ``cells``: rasterise their bounding box at
        this resolution, then dilate with the inflation disc (vectorised: layers have thousands)."""
        if not cells:
            return set()
        res, cs = self.resolution_m, grid.cell_size_m
        rows = np.array([r for r, _ in cells], dtype=np.int64)
        cols = np.array([c for _, c in cells], dtype=np.int64)
        pad = self._radius + 1
        r0 = math.floor((grid.origin_y_m + rows.min() * cs) / res) - pad
        c0 = math.floor((grid.origin_x_m + cols.min() * cs) / res) - pad
        r1 = math.floor((grid.origin_y_m + (rows.max() + 1) * cs) / res) + pad
        c1 = math.floor((grid.origin_x_m + (cols.max() + 1) * cs) / res) + pad
        shape = (r1 - r0 + 1, c1 - c0 + 1)
        if shape[0] * shape[1] > _MAX_LAYER_CELLS:
            raise ValueError(
                f"occupied area spans {shape[0]}x{shape[1]} cells at {res} m, over the {_MAX_LAYER_CELLS} limit"
            )
        occupied = np.zeros(shape, dtype=bool)
        for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
            # Fine cells overlapping the map cell's area [y0, y0 + cs) x [x0, x0 + cs).
            y0, x0 = grid.origin_y_m + r * cs, grid.origin_x_m + c * cs
            fr0, fc0 = math.floor(y0 / res + 1e-9) - r0, math.floor(x0 / res + 1e-9) - c0
            fr1, fc1 = math.ceil((y0 + cs) / res - 1e-9) - r0, math.ceil((x0 + cs) / res - 1e-9) - c0
            occupied[fr0:fr1, fc0:fc1] = True
        k = self._radius
        yy, xx = np.mgrid[-k : k + 1, -k : k + 1]
        disc = (yy * yy + xx * xx) <= self._reach
        inflated = ndimage.binary_dilation(occupied, structure=disc)
        rr, cc = np.nonzero(inflated)
        return set(zip((rr + r0).tolist(), (cc + c0).tolist(), strict=True))


def first_blocked(
    obstacles: ObstacleMap, position: Point, path: Sequence[Point], start_index: int, lookahead_m: float
) -> int | None:
    """Index of the first path segment end whose segment (within ``lookahead_m`` of travel from
    ``position`` along the path from ``start_index``) crosses an obstacle, or None if clear."""
    travelled = 0.0
    prev = position
    for i in range(start_index, len(path)):
        seg = math.dist(prev, path[i])
        end = path[i]
        if travelled + seg > lookahead_m and seg > 0.0:
            f = (lookahead_m - travelled) / seg
            end = (prev[0] + (path[i][0] - prev[0]) * f, prev[1] + (path[i][1] - prev[1]) * f)
        if obstacles.segment_blocked(prev, end):
            return i
        travelled += seg
        if travelled >= lookahead_m:
            return None
        prev = path[i]
    return None


def _shortcut(obstacles: ObstacleMap, points: list[Point]) -> list[Point]:
    """Drop intermediate A* cells while the straight line stays clear."""
    out = [points[0]]
    i = 0
    while i < len(points) - 1:
        j = len(points) - 1
        while j > i + 1 and obstacles.segment_blocked(points[i], points[j], plan=True):
            j -= 1
        out.append(points[j])
        i = j
    return out


def replan_around(
    obstacles: ObstacleMap, position: Point, path: Sequence[Point], start_index: int, margin_m: float = 5.0
) -> tuple[list[Point], int]:
    """A new path from ``position``: an A* detour to the first free waypoint at or after
    ``start_index`` whose approach is blocked, then the rest of ``path``. Returns the path and how many
    waypoints were dropped because they lie inside obstacles. Raises :class:`PlanningError`."""
    j = start_index
    dropped = 0
    while j < len(path) and obstacles.plan_blocked(path[j]):
        j += 1
        dropped += 1
    if j >= len(path):
        raise PlanningError(f"every remaining waypoint from {start_index} lies inside an obstacle")
    goal = path[j]
    s, g = obstacles.cell(position), obstacles.cell(goal)
    pad = math.ceil(margin_m / obstacles.resolution_m)
    bounds = ((min(s[0], g[0]) - pad, min(s[1], g[1]) - pad), (max(s[0], g[0]) + pad, max(s[1], g[1]) + pad))
    # Leaving the planning zone is allowed where the hard zone is clear: a robot that drifted into
    # its clearance must be able to get out.
    escape = math.ceil(obstacles.clearance_m / obstacles.resolution_m) + 1

    def blocked(cell: Cell) -> bool:
        if not obstacles.plan_blocked_cell(cell):
            return False
        near_start = max(abs(cell[0] - s[0]), abs(cell[1] - s[1])) <= escape
        return not near_start or obstacles.blocked_cell(cell)

    cells = astar(blocked, s, g, bounds)
    points = [position] + [obstacles.center(c) for c in cells[1:-1]] + [goal]
    detour = _shortcut(obstacles, points)
    return detour[1:] + list(path[j + 1 :]), dropped


__all__ = ["ObstacleMap", "PlanningError", "first_blocked", "replan_around"]
