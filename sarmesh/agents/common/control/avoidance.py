"""Obstacle avoidance: an inflated obstacle map, a blocked-path check, and re-planning around obstacles.

Obstacles arrive as points (vision detections) or occupied map cells. Each is inflated by the robot's
radius plus a margin onto a fine hashed grid, so "is this point safe" is one set lookup. When the
path ahead crosses an inflated cell the follower stops and :func:`replan_around` splices in an A*
detour to the first waypoint beyond the blockage, dropping waypoints that lie inside obstacles.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

from sarmesh.agents.common.control.boustrophedon import Grid
from sarmesh.agents.common.control.grid_astar import Cell, astar
from sarmesh.agents.common.control.pose import Point
from sarmesh.errors import PlanningError


class ObstacleMap:
    """Obstacles inflated by ``inflation_m`` (robot radius + margin) on a ``resolution_m`` grid."""

    def __init__(self, inflation_m: float, resolution_m: float = 0.1) -> None:
        if not (inflation_m >= 0.0 and resolution_m > 0.0):
            raise ValueError(f"bad obstacle map geometry: inflation {inflation_m}, resolution {resolution_m}")
        self.inflation_m = inflation_m
        self.resolution_m = resolution_m
        self._blocked: set[Cell] = set()
        self._points: list[Point] = []
        r = math.ceil(inflation_m / resolution_m)
        reach = (inflation_m / resolution_m + 0.5) ** 2
        self._stamp = [(dr, dc) for dr in range(-r, r + 1) for dc in range(-r, r + 1) if dr * dr + dc * dc <= reach]
        self.version = 0

    def cell(self, point: Point) -> Cell:
        return (math.floor(point[1] / self.resolution_m), math.floor(point[0] / self.resolution_m))

    def center(self, cell: Cell) -> Point:
        return ((cell[1] + 0.5) * self.resolution_m, (cell[0] + 0.5) * self.resolution_m)

    @property
    def points(self) -> tuple[Point, ...]:
        return tuple(self._points)

    def add_point(self, x_m: float, y_m: float) -> None:
        if not (math.isfinite(x_m) and math.isfinite(y_m)):
            raise ValueError(f"obstacle point ({x_m!r}, {y_m!r}) is not finite")
        self._points.append((x_m, y_m))
        r, c = self.cell((x_m, y_m))
        self._blocked.update((r + dr, c + dc) for dr, dc in self._stamp)
        self.version += 1

    def add_points(self, points: Iterable[Point]) -> None:
        for x, y in points:
            self.add_point(x, y)

    def add_cells(self, grid: Grid, cells: Iterable[tuple[int, int]]) -> None:
        """Mark map cells occupied: their area is sampled at this map's resolution, then inflated."""
        step = max(1, math.ceil(grid.cell_size_m / self.resolution_m))
        for row, col in cells:
            x0 = grid.origin_x_m + col * grid.cell_size_m
            y0 = grid.origin_y_m + row * grid.cell_size_m
            for i in range(step + 1):
                for j in range(step + 1):
                    self.add_point(x0 + grid.cell_size_m * i / step, y0 + grid.cell_size_m * j / step)

    def is_blocked(self, point: Point) -> bool:
        return self.cell(point) in self._blocked

    def blocked_cell(self, cell: Cell) -> bool:
        return cell in self._blocked

    def segment_blocked(self, a: Point, b: Point) -> bool:
        n = max(1, math.ceil(math.dist(a, b) / (0.5 * self.resolution_m)))
        return any(self.is_blocked((a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n)) for k in range(n + 1))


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
        while j > i + 1 and obstacles.segment_blocked(points[i], points[j]):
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
    while j < len(path) and obstacles.is_blocked(path[j]):
        j += 1
        dropped += 1
    if j >= len(path):
        raise PlanningError(f"every remaining waypoint from {start_index} lies inside an obstacle")
    goal = path[j]
    s, g = obstacles.cell(position), obstacles.cell(goal)
    pad = math.ceil(margin_m / obstacles.resolution_m)
    bounds = ((min(s[0], g[0]) - pad, min(s[1], g[1]) - pad), (max(s[0], g[0]) + pad, max(s[1], g[1]) + pad))
    cells = astar(obstacles.blocked_cell, s, g, bounds)
    points = [position] + [obstacles.center(c) for c in cells[1:-1]] + [goal]
    detour = _shortcut(obstacles, points)
    return detour[1:] + list(path[j + 1 :]), dropped


__all__ = ["ObstacleMap", "PlanningError", "first_blocked", "replan_around"]
