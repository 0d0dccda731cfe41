"""A coverage walk of one region: a 4-connected path from the robot's cell visiting every region cell.

Warnsdorff's rule (step to the unvisited neighbour with the fewest unvisited neighbours) keeps the
unvisited part in one piece, so the walk rarely strands cells; dead ends are entered as soon as they are
passed. Ties go to going straight on, then to hugging visited/blocked cells. When no unvisited neighbour
is left, the walk takes a shortest path (BFS over the robot's traversable cells, possibly outside the
region) to the nearest unvisited region cell. Unlike STC it needs no 2×2 blocks, so partly blocked
blocks cost nothing but the unavoidable dead-end revisits.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from sarmesh.errors import PlanningError
from sarmesh.ncc.grid_geometry import Cell, bfs_path
from sarmesh.ncc.path_cover_walk import grid_neighbours

_STEPS = ((1, 0), (0, 1), (-1, 0), (0, -1))


class _Flags(list[bool]):
    """One flag per flat cell that is also a set of the flagged cells (``i in flags`` is ``flags[i]``),
    so :func:`~sarmesh.ncc.grid_geometry.bfs_path` can search for the nearest flagged cell."""

    __contains__ = list.__getitem__  # type: ignore[assignment]


def cover_walk(
    region: npt.NDArray[np.bool_],
    traversable: npt.NDArray[np.bool_],
    start: Cell,
    traversable_nbrs: list[tuple[int, ...]] | None = None,
) -> list[Cell]:
    """Cells in visiting order, from ``start``; consecutive cells are 4-adjacent and all in ``traversable``.

    ``region`` ⊆ ``traversable``. ``traversable_nbrs`` is ``path_cover_walk.grid_neighbours(traversable)``
    if the caller has it (same S, E, N, W order). Raises PlanningError if some region cell cannot be
    reached from ``start``.
    """
    h, w = region.shape
    if not traversable[start]:
        raise PlanningError(f"walk start {start} is not traversable")
    n = h * w
    reg = region.ravel().tolist()
    offs = (w, 1, -w, -1)
    nbrs = grid_neighbours(traversable) if traversable_nbrs is None else traversable_nbrs
    unvisited = _Flags(reg)
    deg = [0] * n
    solid = [0] * n  # blocked/outside/visited 4-neighbours: hugging them leaves no gaps
    remaining = 0
    for idx in np.flatnonzero(region).tolist():
        remaining += 1
        deg[idx] = sum(1 for j in nbrs[idx] if reg[j])
        solid[idx] = 4 - deg[idx]

    def visit(idx: int) -> None:
        nonlocal remaining
        if unvisited[idx]:
            unvisited[idx] = False
            remaining -= 1
            for j in nbrs[idx]:
                if unvisited[j]:
                    deg[j] -= 1
                    solid[j] += 1

    cur = start[0] * w + start[1]
    path = [cur]
    visit(cur)
    heading = 0
    while remaining:
        best = -1
        best_key: tuple[int, int, int] = (9, 9, 9)
        for j in nbrs[cur]:
            if unvisited[j]:
                d = j - cur
                straight = 0 if d == offs[heading] else 1
                key = (deg[j], straight, -solid[j])
                if key < best_key:
                    best, best_key = j, key
        if best >= 0:
            heading = offs.index(best - cur)
            cur = best
            path.append(cur)
            visit(cur)
            continue
        # The walk stands on a visited cell, so the search's "already at a target" case never applies.
        leg = bfs_path(cur, nbrs, unvisited)
        if leg is None:
            raise PlanningError(f"{remaining} region cells cannot be reached from {start}")
        for j in leg:
            path.append(j)
            visit(j)
        if len(leg) >= 2:
            heading = offs.index(leg[-1] - leg[-2])
        elif leg:
            heading = offs.index(leg[-1] - cur)
        cur = leg[-1]
    return [divmod(i, w) for i in path]
