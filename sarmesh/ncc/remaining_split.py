"""Re-split after a fleet change by remaining time: survivors keep their own uncovered cells, orphans are cut up.

Each survivor keeps what is left of its previous region and walks it first (its old walk's tail is usually
a revisit-free path from where it stands). The orphaned cells (previous regions of robots that left, or
cells nobody held) are covered by one walk ``Q`` — a fresh one, or what is left of a lost robot's planned
walk (usually revisit-free), either way round; the one whose cut prices best is walked. ``Q`` is cut into
contiguous segments, one per survivor in some order, and each survivor appends a shortest transit from its
own walk's end to the nearer end of its segment. Cut points come from a bisection on the finishing time T:
in order, each survivor takes the longest segment it can finish by T (own walk + transit + segment, in
cells ÷ rate) — so shares equalise *remaining* time, transit included, rather than region sizes. Small
fleets try every order. The walk finally chosen per survivor (own walk + segment, segment first, or one
walk of both) differs from the priced one, so the cut is repeated with that difference for a few rounds;
the caller's ``polish`` then shortens each final walk once.

Units: cells and seconds, as in :mod:`sarmesh.ncc.coverage_planner`.
"""

from __future__ import annotations

import itertools
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from sarmesh.ncc.geodesic_distance import step_distances
from sarmesh.ncc.grid_geometry import Cell
from sarmesh.ncc.path_cover_walk import grid_neighbours
from sarmesh.ncc.walk_tour_search import path_between

Walker = Callable[[npt.NDArray[np.bool_], Cell], list[Cell]]
Polisher = Callable[[list[Cell], npt.NDArray[np.bool_]], list[Cell]]
_MAX_ORDERS = 24  # all orders up to 4 survivors; beyond that a nearest-first order only
_WALKED = 1  # orphan walks whose cuts are walked (the best priced ones)
_ROUNDS = 3  # cuts re-priced with the walks actually chosen


@dataclass(frozen=True)
class RemainingSplit:
    """Owner per cell (survivor index, −1 elsewhere) over the cells to cover, and each survivor's walk."""

    owner: npt.NDArray[np.int32]
    paths: tuple[tuple[Cell, ...], ...]


def split_remaining(
    cover: npt.NDArray[np.bool_],
    own: Sequence[npt.NDArray[np.bool_]],
    starts: Sequence[Cell],
    rates: Sequence[float],
    traversable: npt.NDArray[np.bool_],
    walk: Walker,
    polish: Polisher | None = None,
    orphan_orders: Sequence[Sequence[Cell]] = (),
    deadline: float | None = None,
    traversable_nbrs: list[tuple[int, ...]] | None = None,
) -> RemainingSplit | None:
    """Split ``cover`` among survivors that keep ``own[i]`` (⊆ cover); None if some cover cell is unreachable.

    All survivors share one ``traversable`` mask (one platform). ``walk(region, start)`` is the per-region
    coverage walk to use; ``polish(path, region)``, if given, may shorten a walk that covers ``region``.
    ``orphan_orders`` are visiting orders worth cutting besides a fresh walk over the orphaned cells (e.g. a
    lost robot's planned walk): their orphaned cells, in first-visit order, threaded by shortest transits;
    an order that misses some orphaned cell is ignored. Past ``deadline`` (:func:`time.perf_counter`) each
    survivor's walk is its own walk, a transit and its segment (no other walks are built), in one round.
    ``traversable_nbrs`` is :func:`~sarmesh.ncc.path_cover_walk.grid_neighbours` of ``traversable`` if the
    caller has it.
    """

    def late() -> bool:
        return deadline is not None and time.perf_counter() > deadline

    k = len(starts)
    mine = np.zeros(cover.shape, dtype=bool)
    walks: list[list[Cell]] = []
    for i in range(k):
        region = own[i] & cover & ~mine
        mine |= region
        walks.append(walk(region, starts[i]) if region.any() else [starts[i]])
    pool = cover & ~mine
    owner = np.full(cover.shape, -1, dtype=np.int32)
    for i in range(k):
        owner[own[i] & cover & (owner < 0)] = i
    if not pool.any():
        return RemainingSplit(owner=owner, paths=tuple(tuple(p) for p in walks))
    nbrs = grid_neighbours(traversable) if traversable_nbrs is None else traversable_nbrs
    w = traversable.shape[1]
    ends = [p[-1] for p in walks]
    d_end = step_distances(traversable, ends)
    # Start the orphan walk at the pool cell nearest to any survivor's walk end.
    near = np.where(pool, d_end.min(axis=0), np.inf)
    if not np.isfinite(near).any():
        return None
    q_start = np.unravel_index(int(np.argmin(near)), near.shape)
    candidates = [walk(pool, (int(q_start[0]), int(q_start[1])))]
    for order in orphan_orders:
        # E.g. a lost robot's planned visiting order: what is left of it is often a revisit-free Q.
        firsts = list(dict.fromkeys(c for c in order if pool[c]))
        if len(firsts) == int(pool.sum()):
            threaded = _thread(firsts, traversable)
            if threaded is not None:
                candidates += [threaded, threaded[::-1]]

    def along(q: list[Cell], price_only: bool) -> tuple[float, npt.NDArray[np.int32], list[list[Cell]]] | None:
        """The best cut of one orphan walk ``q``: (makespan, owner, walks); with ``price_only`` just the
        finishing time the cut prices (no walks)."""
        qa = np.asarray(q)
        lens = np.array([len(p) for p in walks], dtype=np.float64)
        rate = np.asarray(rates, dtype=np.float64)
        dq = d_end[:, qa[:, 0], qa[:, 1]]  # k × |Q|: transit steps from each walk end to each Q cell
        if not np.isfinite(dq).all():
            return None
        n = len(q)

        def cut(order: Sequence[int], t: float, corr: npt.NDArray[np.float64]) -> list[tuple[int, int, int]] | None:
            """(survivor, first, last+1) segments in order finishing by t, or None if Q is not used up."""
            pos, segs = 0, []
            for i in order:
                if pos >= n:
                    break
                if (lens[i] + corr[i]) / rate[i] > t + 1e-9:
                    continue
                ln = np.arange(1, n - pos + 1)
                entry = np.minimum(dq[i, pos], dq[i, pos:n])
                # Own walk + transit (the entry cell counted once) + segment, + the last round's correction.
                time = (lens[i] + corr[i] + np.maximum(entry - 1.0, 0.0) + ln) / rate[i]
                ok = np.flatnonzero(time <= t + 1e-9)
                if not len(ok):
                    continue
                take = int(ok[-1]) + 1
                segs.append((i, pos, pos + take))
                pos += take
            return segs if pos >= n else None

        if k <= 4:
            orders: list[tuple[int, ...]] = list(itertools.permutations(range(k)))[:_MAX_ORDERS]
        else:
            orders = [tuple(np.argsort(dq[:, 0], kind="stable").tolist())]

        def best_cut(corr: npt.NDArray[np.float64]) -> tuple[float, list[tuple[int, int, int]]] | None:
            lc = lens + corr
            hi = max(float(((lc + dq.max(axis=1) + n) / rate).min()), float((lc / rate).max())) + 1.0
            lo = max(float((lc.sum() + n) / float(rate.sum()) * 0.5), 0.0)
            best: tuple[float, list[tuple[int, int, int]]] | None = None
            for order in orders:
                if cut(order, hi, corr) is None:
                    continue
                a, b = lo, hi if best is None else min(hi, best[0])
                if cut(order, b, corr) is None:
                    continue
                for _ in range(40):
                    mid = 0.5 * (a + b)
                    if cut(order, mid, corr) is None:
                        a = mid
                    else:
                        b = mid
                    if b - a <= 1e-3 * b:
                        break
                segs = cut(order, b, corr)
                if segs is not None and (best is None or b < best[0]):
                    best = (b, segs)
            return None if best is None else best

        def build(segs: list[tuple[int, int, int]]) -> tuple[npt.NDArray[np.int32], list[list[Cell]], list[float]]:
            """Owner, walks, and each walk's length minus what the cut priced it at."""
            own_owner = owner.copy()
            paths = [list(p) for p in walks]
            priced = [float(len(p)) for p in walks]
            for i, s0, s1 in segs:
                seg = q[s0:s1]
                if dq[i, s1 - 1] < dq[i, s0]:
                    seg = seg[::-1]
                priced[i] = lens[i] + max(min(dq[i, s0], dq[i, s1 - 1]) - 1.0, 0.0) + len(seg)
                own_first = paths[i] + _join(paths[i][-1], seg, nbrs, w)
                rest = own[i] & cover & (own_owner == i)
                region = rest.copy()
                for c in seg:
                    if pool[c] and own_owner[c] < 0:
                        own_owner[c] = i
                        region[c] = True
                if late():
                    paths[i] = own_first  # the walk the cut priced; the others cost new walks
                    continue
                # Alternatives the cut did not price: segment first, then the own cells; or one walk of both.
                lead = [starts[i], *_join(starts[i], seg, nbrs, w)]
                seg_first = lead + walk(rest, lead[-1])[1:] if rest.any() else lead
                merged = walk(region, starts[i])
                paths[i] = min((own_first, seg_first, merged), key=len)
            return own_owner, paths, [len(p) - pr for p, pr in zip(paths, priced, strict=True)]

        corr = np.zeros(k)
        result: tuple[float, npt.NDArray[np.int32], list[list[Cell]]] | None = None
        for _ in range(_ROUNDS):
            # The cut prices each survivor's walk as own walk + transit + segment; the walk finally chosen
            # (e.g. one walk of both) differs, so re-cut with the difference until times stop improving.
            priced_cut = best_cut(corr)
            if priced_cut is None:
                break
            if price_only:
                return priced_cut[0], owner, []
            own_owner, paths, miss = build(priced_cut[1])
            span = max(len(p) / rt for p, rt in zip(paths, rates, strict=True))
            if result is not None and span >= result[0]:
                break
            result = (span, own_owner, paths)
            if late():
                break
            corr = corr + np.asarray(miss)
        return result

    if len(candidates) > _WALKED:
        # Walking the cuts is what costs: only the orphan walks whose cuts price best are walked.
        priced = sorted((r[0], j) for j, r in enumerate(along(q, True) for q in candidates) if r is not None)
        candidates = [candidates[j] for _, j in priced[:_WALKED]]
    found = [r for r in (along(q, False) for q in candidates) if r is not None]
    result = min(found, key=lambda r: r[0]) if found else None
    if result is None:
        return None
    _, final_owner, final_paths = result
    if polish is not None:
        # Shorten each chosen walk once, after the cut (polishing inside the rounds costs more than it buys).
        cover_left = cover & (final_owner >= 0)
        final_paths = [polish(p, cover_left & (final_owner == i)) for i, p in enumerate(final_paths)]
    return RemainingSplit(owner=final_owner, paths=tuple(tuple(p) for p in final_paths))


def _thread(order: list[Cell], traversable: npt.NDArray[np.bool_]) -> list[Cell] | None:
    """A walk visiting ``order``: consecutive cells joined by BFS-shortest transits; None if one is unreachable."""
    h, w = traversable.shape
    out = [order[0]]
    for a, b in itertools.pairwise(order):
        if abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1:
            out.append(b)
            continue
        prev: dict[Cell, Cell | None] = {a: None}
        q: deque[Cell] = deque([a])
        while q and b not in prev:
            r, c = q.popleft()
            for nxt in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
                if 0 <= nxt[0] < h and 0 <= nxt[1] < w and traversable[nxt] and nxt not in prev:
                    prev[nxt] = (r, c)
                    q.append(nxt)
        if b not in prev:
            return None
        leg = [b]
        while prev[leg[-1]] != a:
            leg.append(prev[leg[-1]])  # type: ignore[arg-type]
        out.extend(reversed(leg))
    return out


def _join(at: Cell, seg: list[Cell], nbrs: list[tuple[int, ...]], w: int) -> list[Cell]:
    """Transit from ``at`` to ``seg[0]`` followed by ``seg`` (``at`` itself excluded)."""
    leg = path_between(at[0] * w + at[1], seg[0][0] * w + seg[0][1], nbrs)
    # leg ends on seg[0]; an empty leg means the walk already stands there.
    return [divmod(v, w) for v in leg[:-1]] + seg if leg else seg[1:]
