"""Shorten a coverage walk by local search on its visiting order (2-opt and Or-opt over geodesic steps).

A walk that covers a region is fixed by the order in which it first reaches each region cell: between two
consecutive cells of that order it takes a shortest 4-connected path over traversable cells. Its length is
then ``1 + Σ d(consecutive)`` with ``d`` the step distance — an open travelling-salesman path in the grid's
shortest-path metric, pinned at the robot's cell. Most consecutive pairs are grid neighbours (``d = 1``);
every extra step is a revisit. The search keeps only moves that remove steps:

- 2-opt: replace links (a, a⁺), (c, c⁺) by (a, c), (a⁺, c⁺) and reverse what lies between (also with
  predecessors, and with the walk's free end);
- Or-opt: move a run of 1–3 cells, either way round, into another link.

An improving move always creates a link shorter than one it removes, and links longer than one step are
few, so candidates are drawn only from cells within ``_NEAR`` steps of the ends of long links: a pass
costs O(long links × nearby cells), not O(cells²). Distances up to ``_NEAR`` come from one bounded
breadth-first search per cell (scipy), longer ones from a cached full search.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from collections import deque

import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from sarmesh.ncc.geodesic_distance import step_graph
from sarmesh.ncc.grid_geometry import Cell, bfs_path

_NEAR = 4  # steps; candidate links are looked for within this distance
_MAX_PASSES = 30
_BOUNDED = 12  # steps; distances that only matter below this are found by a bounded search
_A_STAR_LIMIT = 400  # cells one pair search may expand before a full search (cached per source) takes over
_TWO_STEP_MIN = 2.0  # only links longer than this get depth-2 moves (a 2-step link is one revisit: cheap)
_KICKS_PER_LINK = 2  # iterated-local-search kicks per long link of the descended walk
_MAX_KICKS = 60
_KICK_RADIUS = 8  # cells (Manhattan) around a kick's first cut within which its other two cuts are drawn
_MAX_RUN = 40  # longest run of cells Or-opt moves as one piece


class _Metric:
    """Step distances between walk nodes: near tables built lazily per node, cached searches for far pairs."""

    def __init__(self, nodes: list[int], traversable: npt.NDArray[np.bool_], nbrs: list[tuple[int, ...]]) -> None:
        h, w = traversable.shape
        rr, cc = np.divmod(np.asarray(nodes), w)
        self.row = rr.tolist()
        self.col = cc.tolist()
        self.rows_np = rr
        self.cols_np = cc
        self._node_of = {v: i for i, v in enumerate(nodes)}
        self._nbrs = nbrs
        self._flat = nodes
        self._near: dict[int, dict[int, int]] = {}
        self._order: dict[int, list[int]] = {}
        # Far searches run on the nodes' bounding box widened by a margin, falling back to the whole map.
        m = 8
        self._r0, r1 = max(int(rr.min()) - m, 0), min(int(rr.max()) + m + 1, h)
        self._c0, c1 = max(int(cc.min()) - m, 0), min(int(cc.max()) + m + 1, w)
        self._bw = c1 - self._c0
        self._box = traversable[self._r0 : r1, self._c0 : c1]
        self._box_graph: csr_matrix | None = None
        self._box_index = (rr - self._r0) * self._bw + (cc - self._c0)
        self._traversable = traversable
        self._full_graph: csr_matrix | None = None
        self._rows: dict[int, npt.NDArray[np.float64]] = {}
        self._pairs: dict[tuple[int, int], float] = {}

    def near(self, a: int) -> dict[int, int]:
        """Nodes within ``_NEAR`` steps of node ``a`` and their distances."""
        out = self._near.get(a)
        if out is not None:
            return out
        src = self._flat[a]
        seen = {src: 0}
        frontier = [src]
        nbrs = self._nbrs
        for step in range(1, _NEAR + 1):
            nxt = []
            for x in frontier:
                for y in nbrs[x]:
                    if y not in seen:
                        seen[y] = step
                        nxt.append(y)
            frontier = nxt
        node_of = self._node_of
        out = {node_of[v]: dv for v, dv in seen.items() if dv > 0 and v in node_of}
        self._near[a] = out
        return out

    def order(self, a: int) -> list[int]:
        """``near(a)`` nearest first."""
        out = self._order.get(a)
        if out is None:
            nb = self.near(a)
            out = sorted(nb, key=nb.__getitem__)
            self._order[a] = out
        return out

    def low(self, a: int, b: int) -> float:
        """A lower bound of the distance (Manhattan), free to compute."""
        return float(abs(self.row[a] - self.row[b]) + abs(self.col[a] - self.col[b]))

    def __call__(self, a: int, b: int) -> float:
        if a == b:
            return 0.0
        lo = abs(self.row[a] - self.row[b]) + abs(self.col[a] - self.col[b])
        if lo == 1:
            return 1.0
        if lo <= _NEAR:
            v = self.near(a).get(b)
            if v is not None:
                return float(v)
        row = self._rows.get(a)
        if row is None:
            row = self._rows.get(b)
            if row is not None:
                a, b = b, a
        if row is not None:
            return float(row[b])
        key = (a, b) if a < b else (b, a)
        v2 = self._pairs.get(key)
        if v2 is None:
            v2 = self._a_star(a, b)
            if v2 is None:
                row = self._search(a)
                self._rows[a] = row
                v2 = float(row[b])
            self._pairs[key] = v2
        return v2

    def _a_star(self, a: int, b: int) -> float | None:
        """Steps from node a to node b by A* (Manhattan heuristic), or None if it explores too much."""
        w = self._traversable.shape[1]
        src, dst = self._flat[a], self._flat[b]
        tr, tc = divmod(dst, w)
        g = {src: 0}
        r0, c0 = divmod(src, w)
        heap = [(abs(r0 - tr) + abs(c0 - tc), 0, src)]
        nbrs = self._nbrs
        expanded = 0
        while heap:
            _, gx, x = heapq.heappop(heap)
            if x == dst:
                return float(gx)
            if gx > g[x]:
                continue
            expanded += 1
            if expanded > _A_STAR_LIMIT:
                return None
            for y in nbrs[x]:
                gy = gx + 1
                if gy < g.get(y, 1 << 30):
                    g[y] = gy
                    yr, yc = divmod(y, w)
                    heapq.heappush(heap, (gy + abs(yr - tr) + abs(yc - tc), gy, y))
        return math.inf

    def within(self, a: int, b: int, limit: float) -> float:
        """The distance if it is below ``limit``; otherwise any value ≥ ``limit`` (possibly inf)."""
        lo = abs(self.row[a] - self.row[b]) + abs(self.col[a] - self.col[b])
        if lo >= limit:
            return float(lo)
        if lo == 1 or lo <= _NEAR or a in self._rows or b in self._rows or limit > _BOUNDED:
            return self(a, b)
        # A short bounded search from a beats a full one when only small distances matter.
        src, dst = self._flat[a], self._flat[b]
        seen = {src}
        frontier = [src]
        nbrs = self._nbrs
        for step in range(1, math.ceil(limit)):
            nxt = []
            for x in frontier:
                for y in nbrs[x]:
                    if y == dst:
                        return float(step)
                    if y not in seen:
                        seen.add(y)
                        nxt.append(y)
            frontier = nxt
        return math.inf

    def _search(self, a: int) -> npt.NDArray[np.float64]:
        if self._box_graph is None:
            self._box_graph = step_graph(self._box)
        d = dijkstra(self._box_graph, directed=True, unweighted=True, indices=int(self._box_index[a]))
        row: npt.NDArray[np.float64] = np.asarray(d, dtype=np.float64)[self._box_index]
        if not np.isfinite(row).all():
            # Some shortest path leaves the box: search the whole map.
            if self._full_graph is None:
                self._full_graph = step_graph(self._traversable)
            d = dijkstra(self._full_graph, directed=True, unweighted=True, indices=self._flat[a])
            row = np.minimum(row, np.asarray(d, dtype=np.float64)[np.asarray(self._flat)])
        return row


def _improve(
    tour: list[int],
    d: _Metric,
    pin_end: bool = False,
    deep: bool = True,
    kicks: bool = False,
    deadline: float | None = None,
) -> list[int]:
    """2-opt / Or-opt descent on an open path whose first node (and last, with ``pin_end``) is pinned; no move
    is tried after ``deadline`` (a :func:`time.perf_counter` value), the tour so far is returned."""
    n = len(tour)
    last_free = n if not pin_end else n - 1  # positions < last_free may move
    pos = [0] * n
    for i, v in enumerate(tour):
        pos[v] = i

    def link(i: int) -> float:
        """Length of the link from position i to i+1 (0 past the end)."""
        return d(tour[i], tour[i + 1]) if i + 1 < n else 0.0

    touched: list[int] = []  # positions next to links changed by the last moves
    row, col = d.row, d.col  # hot loops below read coordinates directly (Manhattan bounds inline)

    def reverse(i: int, j: int) -> None:
        tour[i : j + 1] = tour[i : j + 1][::-1]
        for k in range(i, j + 1):
            pos[tour[k]] = k
        touched.extend((i - 1, i, j, j + 1))

    def two_opt(i: int, need: float = 0.0) -> bool:
        """Apply a move that shortens the walk by more than ``need`` steps at a link touching position i."""
        a = tour[i]
        # Successor form: (a, a+), (c, c+) -> (a, c), (a+, c+).
        near_a = d.near(a)
        if i + 1 < n:
            da = d(a, tour[i + 1])
            for c in d.order(a):
                dac = near_a[c]
                if dac >= da:
                    break
                j = pos[c]
                if j == i + 1:
                    continue
                lo, hi = (i, j) if i < j else (j, i)
                if hi >= last_free:
                    continue
                p, q = tour[lo + 1], (tour[hi + 1] if hi + 1 < n else -1)
                old = link(lo) + link(hi) - need
                if q >= 0 and dac + abs(row[p] - row[q]) + abs(col[p] - col[q]) >= old:
                    continue
                new = dac + (d.within(p, q, old - dac) if q >= 0 else 0.0)
                if new < old:
                    reverse(lo + 1, hi)
                    return True
        # Predecessor form: (a-, a), (c-, c) -> (a, c), (a-, c-); position 0 is pinned.
        if i >= 1:
            da = d(tour[i - 1], a)
            for c in d.order(a):
                dac = near_a[c]
                if dac >= da:
                    break
                j = pos[c]
                if j == i - 1 or j == 0:
                    continue
                lo, hi = (i, j) if i < j else (j, i)
                old = link(lo - 1) + link(hi - 1) - need
                p, q = tour[lo - 1], tour[hi - 1]
                if dac + abs(row[p] - row[q]) + abs(col[p] - col[q]) >= old:
                    continue
                new = dac + d.within(tour[lo - 1], tour[hi - 1], old - dac)
                if new < old:
                    reverse(lo, hi - 1)
                    return True
        # Free end: (a, a+) -> (a, last), reversing the tail.
        if not pin_end and i + 1 < n - 1:
            last = tour[-1]
            dl = near_a.get(last)
            if dl is not None and dl < link(i) - need:
                reverse(i + 1, n - 1)
                return True
        return False

    def two_step(i: int) -> bool:
        """A 2-opt move that does not pay by itself (one long link traded for another) followed by one that
        more than makes up for it: the sequential depth-2 step of Lin–Kernighan."""
        a = tour[i]
        for succ in (True, False):
            if (succ and i + 1 >= n) or (not succ and i < 1):
                continue
            da = link(i) if succ else link(i - 1)
            if da <= _TWO_STEP_MIN:
                continue
            for c in d.order(a):
                if d.near(a)[c] != 1:
                    break
                j = pos[c]
                if succ:
                    if j == i + 1:
                        continue
                    lo, hi = (i, j) if i < j else (j, i)
                    if hi >= last_free or hi + 1 >= n:
                        continue
                    old = link(lo) + link(hi)
                    gained = old - 1.0 - d.within(tour[lo + 1], tour[hi + 1], old + 2.0)
                    span, at = (lo + 1, hi), hi
                else:
                    if j == i - 1 or j == 0:
                        continue
                    lo, hi = (i, j) if i < j else (j, i)
                    old = link(lo - 1) + link(hi - 1)
                    gained = old - 1.0 - d.within(tour[lo - 1], tour[hi - 1], old + 2.0)
                    span, at = (lo, hi - 1), lo - 1
                if gained < -2.0 or gained > 0.0:
                    continue  # too costly to repair, or plain 2-opt's business
                reverse(*span)
                if two_opt(at, -gained) or two_opt(at + 1, -gained):
                    return True
                reverse(*span)
        return False

    def or_opt(i: int) -> bool:
        """Move a run of 1–3 cells next to position i's long link into a cheaper place, or into that link."""
        segs = [(st, st + ln - 1) for st in (i - 2, i - 1, i, i + 1) for ln in (1, 2, 3)]
        # Whole runs of unit links on either side of position i (the pieces the walk is made of).
        hi = i + 1
        while hi + 1 < n and hi - i < _MAX_RUN:
            a, b = tour[hi], tour[hi + 1]
            if abs(row[a] - row[b]) + abs(col[a] - col[b]) != 1:
                break
            hi += 1
        lo = i
        while lo - 1 >= 1 and i - lo < _MAX_RUN:
            a, b = tour[lo - 1], tour[lo]
            if abs(row[a] - row[b]) + abs(col[a] - col[b]) != 1:
                break
            lo -= 1
        segs += [(i + 1, hi), (lo, i)]
        for s0, s1 in segs:
            ln = s1 - s0 + 1
            if s0 < 1 or s1 >= last_free or ln < 1:
                continue
            x, y = tour[s0], tour[s1]
            prev = tour[s0 - 1]
            nxt = tour[s1 + 1] if s1 + 1 < n else -1
            if nxt >= 0:
                cut = d(prev, x) + d(y, nxt)
                if cut - (abs(row[prev] - row[nxt]) + abs(col[prev] - col[nxt])) <= 0:
                    continue
                removed = cut - d.within(prev, nxt, cut)
            else:
                removed = d(prev, x)
            if removed <= 0:
                continue
            best: tuple[float, int, bool] | None = None
            for end in (x, y):
                near_end = d.near(end)
                for p in d.order(end):
                    if near_end[p] >= removed:
                        break
                    k = pos[p]
                    if s0 - 1 <= k <= s1:
                        continue
                    for kk in (k - 1, k):  # link (kk, kk+1) with p at one end
                        if kk < 0 or (s0 - 1 <= kk <= s1):
                            continue
                        u = tour[kk]
                        v = tour[kk + 1] if kk + 1 < n else -1
                        if v < 0 and pin_end:
                            continue
                        ru, cu = row[u], col[u]
                        if v < 0:
                            base = 0.0
                        elif abs(ru - row[v]) + abs(cu - col[v]) == 1:
                            base = 1.0  # most links are unit steps: skip the metric call
                        else:
                            base = d(u, v)
                        for rev in (False, True):
                            first, final = (y, x) if rev else (x, y)
                            if v >= 0:
                                bound = abs(ru - row[first]) + abs(cu - col[first])
                                bound += abs(row[final] - row[v]) + abs(col[final] - col[v])
                                if bound - base >= removed:
                                    continue
                            cost = d.within(u, first, removed + base) - base
                            if v >= 0:
                                cost += d.within(final, v, removed + base)
                            gain = removed - cost
                            if gain > 1e-9 and (best is None or gain > best[0]):
                                best = (gain, kk, rev)
            if best is not None:
                _, kk, rev = best
                seg = tour[s0 : s1 + 1]
                if rev:
                    seg.reverse()
                rest = tour[:s0] + tour[s1 + 1 :]
                at = kk if kk < s0 else kk - ln
                tour[:] = rest[: at + 1] + seg + rest[at + 1 :]
                lo, hi = min(s0, at + 1), max(s1, at + ln)
                for k2 in range(lo, min(hi + 1, n)):
                    pos[tour[k2]] = k2
                touched.extend((s0 - 1, s0, at, at + 1, at + ln, at + ln + 1))
                return True
        return False

    def long_links() -> list[int]:
        t_arr = np.asarray(tour)
        gap = np.abs(np.diff(d.rows_np[t_arr])) + np.abs(np.diff(d.cols_np[t_arr]))
        return np.flatnonzero(gap > 1).tolist()

    def late() -> bool:
        return deadline is not None and time.perf_counter() > deadline

    def descend(nodes: list[int]) -> None:
        """Apply improving moves around ``nodes`` and around every link those moves change."""
        queue = deque(nodes)
        queued = set(nodes)
        # Every applied move leaves a valid, shorter tour, so stopping between nodes is safe.
        while queue and not late():
            node = queue.popleft()
            queued.discard(node)
            # Positions shift as moves are applied; follow the node, not the index.
            while True:
                i = pos[node]
                touched.clear()
                if not (two_opt(i) or or_opt(i) or (deep and two_step(i))):
                    break
                for k in touched:
                    if 0 <= k < n and tour[k] not in queued:
                        queued.add(tour[k])
                        queue.append(tour[k])

    def cost() -> float:
        return sum(d(a, b) for a, b in itertools.pairwise(tour))

    for _ in range(_MAX_PASSES):
        if late():
            return tour
        before = list(tour)
        descend(sorted({tour[j] for i in long_links() for j in (i, i + 1)}))
        if tour == before:
            break
    if not (deep and kicks):
        return tour
    # Iterated local search: a double-bridge kick (A B C D -> A C B D, cut at three long links, which no
    # 2-opt or Or-opt move undoes), a local descent around it, kept only if the walk got shorter.
    rng = np.random.default_rng(len(tour))
    best = cost()
    longs = long_links()
    for _ in range(min(_KICKS_PER_LINK * len(longs), _MAX_KICKS)):
        if late():
            break
        longs = long_links()
        cuts = np.asarray([i for i in longs if i + 1 < (n - 1 if pin_end else n)], dtype=np.int64)
        if len(cuts) < 3:
            break
        # Three long links close together in the grid, so the new links are short to price.
        centre = int(cuts[rng.integers(len(cuts))])
        at = np.asarray(tour)[cuts]
        near_cut = cuts[
            (np.abs(d.rows_np[at] - d.row[tour[centre]]) + np.abs(d.cols_np[at] - d.col[tour[centre]]) <= _KICK_RADIUS)
            & (cuts != centre)
        ]
        if len(near_cut) < 2:
            continue
        p1, p2, p3 = sorted([centre, *rng.choice(near_cut, size=2, replace=False).tolist()])
        saved = list(tour)
        tour[:] = tour[: p1 + 1] + tour[p2 + 1 : p3 + 1] + tour[p1 + 1 : p2 + 1] + tour[p3 + 1 :]
        for k in range(p1 + 1, p3 + 1):
            pos[tour[k]] = k
        ends = {tour[k] for k in (p1, p1 + 1, p1 + p3 - p2, p1 + p3 - p2 + 1, p3, p3 + 1) if 0 <= k < n}
        descend(sorted(ends))
        now = cost()
        if now < best:
            best = now
            continue
        tour[:] = saved
        for k, v in enumerate(tour):
            pos[v] = k
    return tour


def shorten_walk(
    walk: list[Cell],
    region: npt.NDArray[np.bool_],
    traversable: npt.NDArray[np.bool_],
    traversable_nbrs: list[tuple[int, ...]],
    pin_end: bool = False,
    deep: bool = True,
    kicks: bool = False,
    deadline: float | None = None,
) -> list[Cell]:
    """A walk from ``walk[0]`` covering the same ``region`` cells, never longer than ``walk``.

    ``walk`` must start at the robot's cell and visit every ``region`` cell; with ``pin_end`` the result
    also ends where ``walk`` ends; ``deep`` adds the depth-2 (Lin–Kernighan) moves, worth their time
    where revisits are many, and ``kicks`` (with ``deep``) an iterated local search on top (slowest, best);
    past ``deadline`` (:func:`time.perf_counter`) the search stops with what it has.
    ``traversable_nbrs`` is
    :func:`sarmesh.ncc.path_cover_walk.grid_neighbours` of ``traversable``.
    """
    w = region.shape[1]
    reg = region.ravel()
    flat = [r * w + c for r, c in walk]
    last = flat[-1]
    seen: set[int] = set()
    order: list[int] = []
    for v in flat:
        if v not in seen and (reg[v] or not order) and not (pin_end and v == last and order):
            seen.add(v)
            order.append(v)
    if pin_end and order[-1] != last:
        order.append(last)
    if len(order) < 3 or (deadline is not None and time.perf_counter() > deadline):
        return walk
    d = _Metric(order, traversable, traversable_nbrs)
    tour = _improve(list(range(len(order))), d, pin_end, deep, kicks, deadline)
    out = [order[tour[0]]]
    for a, b in itertools.pairwise(tour):
        out.extend(path_between(order[a], order[b], traversable_nbrs))
    if len(out) >= len(walk):
        return walk
    return [divmod(v, w) for v in out]


StepMetric = _Metric
"""Step distances between a fixed list of cells (flat indices), for other walk searches (node ids = positions)."""


def path_between(src: int, dst: int, nbrs: list[tuple[int, ...]]) -> list[int]:
    """Flat cells after ``src`` up to and including ``dst`` on a BFS-shortest path over ``nbrs``."""
    path = bfs_path(src, nbrs, (dst,))
    if path is None:  # pragma: no cover - callers pass connected cells
        raise ValueError(f"no path from {src} to {dst}")
    return path
