"""Bring connected territories to exact target sizes by moving boundary cells along chains of neighbours.

A cell moves from territory X to a 4-adjacent territory Y only if Y's robot may traverse it, it is not
X's seed, and it is a *simple* cell of X: its 4-neighbours in X are connected through its 8-neighbour
ring. Removing a simple cell cannot disconnect X (any path through it detours around the ring) and
adding it to Y keeps Y connected (it touches Y), so connectivity holds after every move. An over-full
territory sends cells towards the nearest under-full one through the territory adjacency graph (so a
robot boxed in by others still gets its share; the search passes through under-full territories too, and
tries the next one when a chain moves nothing, which it then undoes); among candidates, the cell closest
to flipping in the Voronoi sense goes first, which keeps shapes compact. A round moves up to a quarter of
the chain's imbalance (a whole boundary layer on large maps), not a fixed batch: each round scans the grid.
"""

from __future__ import annotations

import itertools
from collections import deque
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from sarmesh.ncc.grid_geometry import Cell
from sarmesh.ncc.region_split import IntGrid

# 8-neighbour ring, N, NE, E, SE, S, SW, W, NW: consecutive entries are 4-adjacent; even = 4-neighbours.
_FOUR = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)
_LAYER = 0.25  # fraction of a chain's imbalance one round may move
_RING = ((1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1))


def is_simple(owner: IntGrid, r: int, c: int) -> bool:
    """Whether removing cell (r, c) from its territory keeps the rest of it connected (local sufficient test)."""
    h, w = owner.shape
    x = owner[r, c]
    inside = []
    for dr, dc in _RING:
        rr, cc = r + dr, c + dc
        inside.append(0 <= rr < h and 0 <= cc < w and owner[rr, cc] == x)
    if not any(inside[0::2]):
        return False
    # Count circular runs of ring cells in X that contain a 4-neighbour; one run = connected.
    start = inside.index(False) if not all(inside) else 0
    runs = 0
    in_run = False
    run_has_four = False
    for step in range(8):
        k = (start + step) % 8
        if inside[k]:
            if not in_run:
                in_run, run_has_four = True, False
            run_has_four |= k % 2 == 0
        elif in_run:
            runs += run_has_four
            in_run = False
    if in_run:
        runs += run_has_four
    return runs == 1


class _Boundary:
    """Candidate moves grouped by (from, to): cover cells of ``from`` 4-adjacent to ``to`` that ``to`` may take,
    each group ordered by Voronoi gap (the cells ``to`` would win with the smallest offset change first)."""

    def __init__(
        self, owner: IntGrid, cover: npt.NDArray[np.bool_], finite: npt.NDArray[np.bool_], keys: npt.NDArray[np.float64]
    ) -> None:
        h, w = owner.shape
        movable = cover & (owner >= 0)
        frm_parts, to_parts, idx_parts = [], [], []
        flat_idx = np.arange(h * w).reshape(h, w)
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            src = owner[max(0, -dr) : h - max(0, dr), max(0, -dc) : w - max(0, dc)]
            # Shifted neighbour view: nbr[r, c] = owner[r + dr, c + dc].
            nbr = owner[max(0, dr) : h + min(0, dr), max(0, dc) : w + min(0, dc)]
            mv = movable[max(0, -dr) : h - max(0, dr), max(0, -dc) : w - max(0, dc)]
            hit = mv & (nbr >= 0) & (nbr != src)
            frm_parts.append(src[hit])
            to_parts.append(nbr[hit])
            idx_parts.append(flat_idx[max(0, -dr) : h - max(0, dr), max(0, -dc) : w - max(0, dc)][hit])
        frm = np.concatenate(frm_parts).astype(np.int64)
        to = np.concatenate(to_parts).astype(np.int64)
        idx = np.concatenate(idx_parts).astype(np.int64)
        rr, cc = np.divmod(idx, w)
        ok = finite[to, rr, cc]
        frm, to, idx, rr, cc = frm[ok], to[ok], idx[ok], rr[ok], cc[ok]
        gap = keys[to, rr, cc] - keys[frm, rr, cc]
        order = np.lexsort((idx, gap, to, frm))
        frm, to, idx = frm[order], to[order], idx[order]
        # A cell next to ``to`` on two sides is listed once.
        keep = np.ones(len(idx), dtype=bool)
        keep[1:] = (idx[1:] != idx[:-1]) | (to[1:] != to[:-1]) | (frm[1:] != frm[:-1])
        frm, to, idx = frm[keep], to[keep], idx[keep]
        k = keys.shape[0]
        pair = frm * k + to
        starts = np.flatnonzero(np.concatenate(([True], pair[1:] != pair[:-1]))) if len(pair) else np.zeros(0, int)
        ends = np.concatenate((starts[1:], [len(pair)])) if len(pair) else np.zeros(0, int)
        self._w = w
        self._idx = idx
        self._span = {
            (int(pair[s]) // k, int(pair[s]) % k): (int(s), int(e))
            for s, e in zip(starts.tolist(), ends.tolist(), strict=True)
        }
        self._lists: dict[tuple[int, int], list[tuple[int, int]]] = {}

    def pairs(self) -> list[tuple[int, int]]:
        return list(self._span)

    def __getitem__(self, pair: tuple[int, int]) -> list[tuple[int, int]]:
        out = self._lists.get(pair)
        if out is None:
            s, e = self._span[pair]
            rr, cc = np.divmod(self._idx[s:e], self._w)
            out = list(zip(rr.tolist(), cc.tolist(), strict=True))
            self._lists[pair] = out
        return out


def _cut_off(owner: IntGrid, x: int, r: int, c: int, seed: Cell) -> npt.NDArray[np.bool_]:
    """Cells of territory ``x`` that removing (r, c) would cut off from ``x``'s seed, plus (r, c) itself."""
    mask = owner == x
    mask[r, c] = False
    labels, n = ndimage.label(mask, structure=_FOUR)
    if seed == (r, c):
        # Moving the seed itself: fine only if the rest stays in one piece (callers check the size).
        chunk = np.zeros(mask.shape, dtype=bool) if n <= 1 else mask.copy()
        chunk[r, c] = True
        return chunk
    keep = labels[seed]
    chunk = mask & (labels != keep) if keep > 0 else mask
    chunk[r, c] = True
    return np.asarray(chunk)


def balance_regions(
    owner: IntGrid,
    cover: npt.NDArray[np.bool_],
    keys: npt.NDArray[np.float64],
    targets: Sequence[int],
    seeds: list[Cell],
    max_rounds: int = 4000,
    batch: int = 12,
    global_checks: int = 8,
    weights: npt.NDArray[np.float64] | None = None,
) -> IntGrid:
    """Move cover cells between territories until each holds ``targets[i]`` cover cells (or no move helps).

    ``keys`` is k × H × W: ``dist + offset`` per robot, ``inf`` where that robot may not go. ``owner`` is
    copied, never modified; ``seeds`` is updated in place when a seed cell has to move. Territories must
    be connected on entry; they stay connected. Where no
    boundary cell passes the local simple-cell test, up to ``global_checks`` candidates per hop get an
    exact connectivity check instead; a cell that would cut off part of X moves together with that part
    (needed in mazes and pockets) if Y may take it all and it does not overshoot. ``weights`` (H × W,
    default 1 per cover cell) is what a cell counts for; a move happens only if it brings both ends of the
    chain closer to their targets.
    """
    out = owner.copy()
    k = keys.shape[0]
    finite = np.isfinite(keys)
    seed_mask = np.zeros(owner.shape, dtype=bool)
    for s in seeds:
        seed_mask[s] = True
    t = np.asarray(targets, dtype=np.float64)
    wgt = np.ones(owner.shape) if weights is None else np.asarray(weights, dtype=np.float64)
    wc = wgt[cover]

    def movable(x: int, y: int, r: int, c: int, room: float, budget: list[int]) -> list[tuple[int, int]]:
        """Cells to move from x to y to move (r, c): itself if simple, else the piece it would cut off."""
        if out[r, c] != x:
            return []
        if seed_mask[r, c]:
            # A seed may move (a crowded start can wall a neighbour into a pocket) if x stays connected.
            if budget[0] <= 0 or 2.0 * room <= wgt[r, c]:
                return []
            budget[0] -= 1
            chunk = _cut_off(out, x, r, c, seeds[x])
            if int(chunk.sum()) != 1 or not finite[y, r, c] or int((out == x).sum()) < 2:
                return []
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                rr, cc = r + dr, c + dc
                if 0 <= rr < out.shape[0] and 0 <= cc < out.shape[1] and out[rr, cc] == x:
                    seed_mask[r, c] = False
                    seed_mask[rr, cc] = True
                    seeds[x] = (rr, cc)
                    return [(r, c)]
            return []
        if is_simple(out, r, c):
            return [(r, c)] if 2.0 * room > wgt[r, c] else []
        if budget[0] <= 0:
            return []
        budget[0] -= 1
        chunk = _cut_off(out, x, r, c, seeds[x])
        if seed_mask[chunk].any() or not finite[y][chunk].all():
            return []
        if 2.0 * room <= float(wgt[chunk & cover].sum()):
            return []
        pr, pc = np.nonzero(chunk)
        return list(zip(pr.tolist(), pc.tolist(), strict=True))

    for _ in range(max_rounds):
        own = out[cover]
        sizes = np.bincount(own[own >= 0], weights=wc[own >= 0], minlength=k)
        err = sizes - t
        if not np.any(err >= 0.5) or not np.any(err <= -0.5):
            break
        cand = _Boundary(out, cover, finite, keys)
        ok_edge: dict[tuple[int, int], bool] = {}

        def edge_ok(
            x: int,
            y: int,
            ok_edge: dict[tuple[int, int], bool] = ok_edge,
            cand: _Boundary = cand,
        ) -> bool:
            if (x, y) not in ok_edge:
                budget = [global_checks]
                ok_edge[(x, y)] = any(movable(x, y, r, c, np.inf, budget) for r, c in cand[(x, y)])
            return ok_edge[(x, y)]

        graph: dict[int, list[int]] = {}
        for f, to in cand.pairs():
            graph.setdefault(f, []).append(to)
        moved_any = False
        for donor in np.argsort(-err).tolist():
            if err[donor] < 0.5:
                break
            prev: dict[int, int] = {donor: -1}
            q: deque[int] = deque([donor])
            goals: list[int] = []
            while q:
                x = q.popleft()
                if err[x] <= -0.5:
                    # Searched through, too: a deficit below one cell's weight must not wall off the rest.
                    goals.append(x)
                for y in graph.get(x, ()):
                    if y not in prev and edge_ok(x, y):
                        prev[y] = x
                        q.append(y)
            for goal in goals:
                # Nearest under-full territory first; if nothing reaches it (its deficit is below one cell's
                # weight, or a hop has nothing movable), the chain is undone and the next one is tried.
                chain = [goal]
                while prev[chain[-1]] >= 0:
                    chain.append(prev[chain[-1]])
                chain.reverse()
                full = float(min(err[donor], -err[goal]))
                # Large imbalances move a whole boundary layer per round (rounds cost a scan of the grid each).
                amount = min(full, max(float(batch), _LAYER * full))
                saved = (out.copy(), list(seeds), seed_mask.copy())
                for x, y in itertools.pairwise(chain):
                    done = 0.0
                    budget = [global_checks]
                    for r, c in cand[(x, y)]:
                        # Move only while it brings the chain's ends closer to target (no overshoot).
                        if 2.0 * (amount - done) <= wgt[r, c]:
                            continue
                        # Whole cut-off pieces may use the full imbalance, not just this round's batch.
                        for rc in movable(x, y, r, c, full - done, budget):
                            out[rc] = y
                            if cover[rc]:
                                done += float(wgt[rc])
                    amount = done
                    if amount == 0:
                        break
                if amount > 0:
                    # The goal gained: the total imbalance fell by twice that (intermediates keep any excess).
                    moved_any = True
                    break
                out[:] = saved[0]
                seeds[:] = saved[1]
                seed_mask[:] = saved[2]
            if moved_any:
                break
        if not moved_any:
            break
    return out
