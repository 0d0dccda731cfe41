"""A* shortest path over an 8-connected occupancy grid (octile heuristic, no corner cutting)."""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable

from sarmesh.errors import PlanningError

Cell = tuple[int, int]
_SQRT2 = math.sqrt(2.0)
_MOVES = [(1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0)] + [(dr, dc, _SQRT2) for dr in (1, -1) for dc in (1, -1)]


def _octile(a: Cell, b: Cell) -> float:
    dr, dc = abs(a[0] - b[0]), abs(a[1] - b[1])
    return max(dr, dc) + (_SQRT2 - 1.0) * min(dr, dc)


def astar(
    blocked: Callable[[Cell], bool],
    start: Cell,
    goal: Cell,
    bounds: tuple[Cell, Cell],
    max_expansions: int = 200_000,
) -> list[Cell]:
    """Cells from ``start`` to ``goal`` inclusive, avoiding ``blocked`` cells, inside ``bounds``
    (inclusive ``(min_cell, max_cell)``). The start cell may be blocked (a robot already touching an
    inflated obstacle can still leave it). Raises :class:`PlanningError` when no path exists."""
    if blocked(goal):
        raise PlanningError(f"goal cell {goal} is blocked")
    (r_lo, c_lo), (r_hi, c_hi) = bounds
    g: dict[Cell, float] = {start: 0.0}
    parent: dict[Cell, Cell] = {}
    heap = [(_octile(start, goal), 0.0, start)]
    closed: set[Cell] = set()
    expansions = 0
    while heap:
        _, cost, cell = heapq.heappop(heap)
        if cell in closed:
            continue
        if cell == goal:
            path = [cell]
            while cell in parent:
                cell = parent[cell]
                path.append(cell)
            return path[::-1]
        closed.add(cell)
        expansions += 1
        if expansions > max_expansions:
            break
        r, c = cell
        for dr, dc, step in _MOVES:
            nxt = (r + dr, c + dc)
            if not (r_lo <= nxt[0] <= r_hi and c_lo <= nxt[1] <= c_hi) or nxt in closed or blocked(nxt):
                continue
            if dr and dc and (blocked((r + dr, c)) or blocked((r, c + dc))):
                continue
            new = cost + step
            if new < g.get(nxt, math.inf):
                g[nxt] = new
                parent[nxt] = cell
                heapq.heappush(heap, (new + _octile(nxt, goal), new, nxt))
    raise PlanningError(f"no obstacle-free path from cell {start} to {goal} ({expansions} cells searched)")
