"""Split connected cells into connected parts of given sizes by cutting whole branches of a spanning tree.

Boundary moves between territories (:mod:`region_balance`) get stuck where the free space is tree-shaped
(perfect mazes, corridors): every boundary cell is then a cut vertex of its territory. Here a BFS spanning
tree of the cells is rooted at one robot's cell; the other robots, one at a time, each take a whole branch
(a subtree: connected, and what stays is still one connected tree) whose size lies in that robot's window,
choosing the branch nearest (in steps) to the robot; the root robot keeps what is left. Several roots are
tried (every robot's cell); the first root for which every part lands in its window wins.

Units: cells. Sizes are checked against windows ``[low_i, high_i]`` of cell counts given by the caller.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from sarmesh.ncc.grid_geometry import Cell

_MAX_TRIES = 400  # branch choices tried per root before giving up


def _tree(cells: npt.NDArray[np.bool_], root: int) -> tuple[list[int], list[int]]:
    """BFS order and parent (flat indices, parent −1 at the root) of the 4-connected ``cells`` from ``root``."""
    h, w = cells.shape
    flat = cells.ravel()
    parent = {root: -1}
    order = [root]
    q: deque[int] = deque([root])
    while q:
        x = q.popleft()
        r, c = divmod(x, w)
        for y, ok in ((x + w, r + 1 < h), (x - w, r > 0), (x + 1, c + 1 < w), (x - 1, c > 0)):
            if ok and flat[y] and y not in parent:
                parent[y] = x
                order.append(y)
                q.append(y)
    return order, [parent[v] for v in order]


def tree_partition(
    cells: npt.NDArray[np.bool_],
    starts: Sequence[Cell],
    windows: Sequence[tuple[int, int]],
    steps_from_start: npt.NDArray[np.float64],
) -> npt.NDArray[np.int32] | None:
    """Owner per cell (robot index; −1 outside ``cells``) with part i connected and its size in ``windows[i]``.

    ``cells`` must be one 4-connected piece; ``steps_from_start`` is k × H × W step distances from each
    robot's cell (used to give each robot a nearby branch and to root the tree). Returns None when no
    root gives every part a size in its window.
    """
    h, w = cells.shape
    k = len(starts)
    n_cells = int(cells.sum())
    if k == 0 or n_cells == 0:
        return None
    flat_idx = np.flatnonzero(cells)
    roots: list[tuple[int, int]] = []  # (robot keeping the rest, root cell)
    near = []
    for i in range(k):
        d = steps_from_start[i].ravel()[flat_idx]
        if np.isfinite(d).any():
            near.append(int(flat_idx[int(np.argmin(d))]))
            roots.append((i, near[-1]))
    if near:
        # A cell far from every robot (a leaf of the tree): rooted there, any robot may keep the rest.
        far = steps_from_start[:, cells].min(axis=0)
        if np.isfinite(far).any():
            leaf = int(flat_idx[int(np.argmax(np.where(np.isfinite(far), far, -1.0)))])
            roots.extend((i, leaf) for i in range(k))
    for keeper, root in roots:
        order, parent = _tree(cells, root)
        if len(order) != n_cells:
            return None  # not one connected piece
        order_np = np.asarray(order)
        pos = {v: j for j, v in enumerate(order)}
        par = [pos[p] if p >= 0 else -1 for p in parent]
        size_l = [1] * len(order)
        for j in range(len(order) - 1, 0, -1):
            size_l[par[j]] += size_l[j]
        size = np.asarray(size_l, dtype=np.int64)
        alive = np.ones(len(order), dtype=bool)
        part = np.full(len(order), -1, dtype=np.int32)
        budget = [_MAX_TRIES]
        if not _carve(
            [i for i in range(k) if i != keeper],
            windows[keeper],
            order_np,
            par,
            size,
            alive,
            part,
            windows,
            steps_from_start,
            budget,
        ):
            continue
        owner = np.full(h * w, -1, dtype=np.int32)
        owner[order_np] = np.where(alive, keeper, part)
        return owner.reshape(h, w)
    return None


def _carve(
    left: list[int],
    keep_window: tuple[int, int],
    order: npt.NDArray[np.intp],
    par: list[int],
    size: npt.NDArray[np.int64],
    alive: npt.NDArray[np.bool_],
    part: npt.NDArray[np.int32],
    windows: Sequence[tuple[int, int]],
    steps: npt.NDArray[np.float64],
    budget: list[int],
) -> bool:
    """Give each robot in ``left`` a live branch in its window (nearest first, backtracking); True on success.

    ``size`` (live subtree sizes), ``alive`` and ``part`` are updated in place and restored on failure.
    """
    if not left:
        rest = int(alive.sum())
        return keep_window[0] <= rest <= keep_window[1]
    options: list[tuple[float, int, int]] = []  # (steps to the branch, robot, branch top)
    live = alive.copy()
    live[0] = False  # the root stays with the keeper
    total = int(alive.sum())
    for i in left:
        lo, hi = windows[i]
        fits = live & (size >= lo) & (size <= hi)
        if len(left) == 1:
            # Last branch: what stays must fit the keeper's window too.
            fits &= (total - size >= keep_window[0]) & (total - size <= keep_window[1])
        cand = np.flatnonzero(fits)
        if len(cand):
            dist = steps[i].ravel()[order[cand]]
            options.extend(zip(dist.tolist(), [i] * len(cand), cand.tolist(), strict=True))
    options.sort()
    for _, i, top in options:
        if budget[0] <= 0:
            return False
        budget[0] -= 1
        # The branch: live descendants of top (they follow their parent in BFS order).
        branch = [top]
        inside = {top}
        for j in range(top + 1, len(order)):
            if alive[j] and par[j] in inside:
                inside.add(j)
                branch.append(j)
        cut = int(size[top])
        alive[branch] = False
        part[branch] = i
        p = par[top]
        while p >= 0:
            size[p] -= cut
            p = par[p]
        if _carve([r for r in left if r != i], keep_window, order, par, size, alive, part, windows, steps, budget):
            return True
        alive[branch] = True
        part[branch] = -1
        p = par[top]
        while p >= 0:
            size[p] += cut
            p = par[p]
    return False
