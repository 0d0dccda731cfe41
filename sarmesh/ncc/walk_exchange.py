"""Lower the slowest of several coverage walks by handing cells between them (inter-walk local search).

Each walk is fixed by its visiting order: the robot's cell, then the cells it covers in first-visit order,
consecutive ones joined by shortest 4-connected transits over traversable cells (covered ground included).
A walk of order v₀…vₙ has ``1 + Σ d(vₜ, vₜ₊₁)`` cells, ``d`` the step distance, and takes that ÷ its
robot's rate. Where one walk's leftovers end far from the cells it was handed, cutting the walks elsewhere
(and visiting in another order) is what pays, so two vehicle-routing neighbourhoods between walks X and Y,
for open walks pinned at their start:

- tail swap (2-opt*): X keeps v₀…vᵢ and takes what Y has after its j-th cell, Y keeps its head and takes
  X's tail; each tail as it is or reversed (an open end costs nothing to turn round);
- run relocation (inter-walk Or-opt): a run of 1–3 revisit-free pieces of X (maximal runs of unit steps)
  moves, either way round, into any link of Y.

Every move involves the slowest walk and is applied only if it lowers (makespan, total cells)
lexicographically, so the search ends. Candidates are priced first with Manhattan distances (a lower bound
of ``d``), vectorised over every cut pair, then exactly, cheapest bound first, until no bound left can beat
the best exact price. The walks a move changed are then shortened by the caller's ``polish`` (moves within
one walk, :mod:`walk_tour_search`).

Units: cells and seconds (rates in cells per second).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from sarmesh.ncc.grid_geometry import Cell
from sarmesh.ncc.walk_tour_search import StepMetric, path_between

Polisher = Callable[[list[Cell], npt.NDArray[np.bool_]], list[Cell]]
_EXACT_LIMIT = 400  # candidates priced exactly per move search
_SHORTLIST = 400  # candidates (cheapest bounds) kept for exact pricing
_MAX_PIECES = 3  # consecutive revisit-free pieces one relocation moves
_EPS = 1e-9
Priced = tuple[float, float, Callable[[], "_Move"]]  # exact steps of walks x and y after a move, and the move
Candidate = tuple[float, float, int, Callable[[], Priced]]  # bound makespan, bound cells, walk y, exact pricer


@dataclass(frozen=True)
class ExchangedWalks:
    """Owner per cell (walk index over the cells to cover, −1 elsewhere) and each walk, robot's cell first."""

    owner: npt.NDArray[np.int32]
    paths: tuple[tuple[Cell, ...], ...]


@dataclass(frozen=True)
class _Move:
    """New visiting orders (node ids) for walks ``x`` and ``y``."""

    x: int
    y: int
    order_x: list[int]
    order_y: list[int]


def exchange_walks(
    paths: Sequence[Sequence[Cell]],
    owner: npt.NDArray[np.int32],
    rates: Sequence[float],
    traversable: npt.NDArray[np.bool_],
    traversable_nbrs: list[tuple[int, ...]],
    polish: Polisher | None = None,
    max_moves: int = 12,
    deadline: float | None = None,
) -> ExchangedWalks:
    """Walks covering the same cells (``owner >= 0``) from the same robot cells, their makespan never longer.

    ``paths[i]`` starts at robot i's cell and visits every cell with ``owner == i``; all walks share one
    ``traversable`` mask and ``traversable_nbrs`` is its
    :func:`sarmesh.ncc.path_cover_walk.grid_neighbours`. ``polish(path, region)`` may shorten a walk that
    covers ``region``. At most ``max_moves`` moves are applied, none after ``deadline``
    (a :func:`time.perf_counter` value).
    """
    k = len(paths)
    h, w = owner.shape
    cover = owner >= 0
    starts = [p[0][0] * w + p[0][1] for p in paths]
    flat_cover = np.flatnonzero(cover).tolist()
    nodes = list(dict.fromkeys(flat_cover + starts))
    node_of = {v: i for i, v in enumerate(nodes)}
    own = owner.ravel()
    orders: list[list[int]] = []
    for i, p in enumerate(paths):
        order = [node_of[starts[i]]]
        seen = {starts[i]}
        for r, c in p:
            v = r * w + c
            if v not in seen and own[v] == i:
                seen.add(v)
                order.append(node_of[v])
        orders.append(order)
    if sum(len(o) - 1 for o in orders) + sum(1 for i in range(k) if own[starts[i]] == i) != len(flat_cover):
        # Some cell to cover is missing from its walk (or two walks share one): nothing safe to exchange.
        return ExchangedWalks(owner=owner.copy(), paths=tuple(tuple(p) for p in paths))
    metric = StepMetric(nodes, traversable, traversable_nbrs)
    rows = np.asarray(metric.rows_np, dtype=np.float64)
    cols = np.asarray(metric.cols_np, dtype=np.float64)
    rate = np.asarray(rates, dtype=np.float64)

    def prefix(order: list[int]) -> npt.NDArray[np.float64]:
        steps = [metric(a, b) for a, b in itertools.pairwise(order)]
        return np.concatenate([[0.0], np.cumsum(steps)]) if steps else np.zeros(1)

    def manhattan(a: npt.NDArray[np.int64], b: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
        return np.abs(rows[a] - rows[b]) + np.abs(cols[a] - cols[b])

    pre = [prefix(o) for o in orders]

    def key_of(lengths: Sequence[float]) -> tuple[float, float]:
        """(makespan in seconds, total cells) for walks of ``lengths`` steps."""
        return max((n + 1.0) / r for n, r in zip(lengths, rates, strict=True)), sum(lengths) + k

    def tail_swaps(x: int, y: int, others: tuple[float, float]) -> list[Candidate]:
        """Bound-priced tail swaps between walks x and y: (bound makespan, bound cells, exact pricer)."""
        a, b = np.asarray(orders[x]), np.asarray(orders[y])
        pa, pb = pre[x], pre[y]
        na, nb = len(a), len(b)
        la, lb = float(pa[-1]), float(pb[-1])
        # X keeps a[..i] and takes b[j+1..] (either way round); Y keeps b[..j] and takes a[i+1..].
        tail_b = np.zeros(nb)
        tail_b[: nb - 1] = lb - pb[1:]
        tail_a = np.zeros(na)
        tail_a[: na - 1] = la - pa[1:]
        ra, ca, rb, cb = rows[a], cols[a], rows[b], cols[b]
        pair = np.abs(ra[:, None] - rb[None, :]) + np.abs(ca[:, None] - cb[None, :])  # bound of d(a_i, b_j)
        into_x = np.zeros((na, nb))
        if nb > 1:
            to_last = np.abs(ra - rb[-1]) + np.abs(ca - cb[-1])
            into_x[:, : nb - 1] = np.minimum(pair[:, 1:], to_last[:, None])
        into_y = np.zeros((na, nb))
        if na > 1:
            from_last = np.abs(rb - ra[-1]) + np.abs(cb - ca[-1])
            into_y[: na - 1, :] = np.minimum(pair[1:, :], from_last[None, :])
        lx = pa[:, None] + into_x + tail_b[None, :]
        ly = pb[None, :] + into_y + tail_a[:, None]
        span = np.maximum(np.maximum((lx + 1.0) / rate[x], (ly + 1.0) / rate[y]), others[0])
        cells = lx + ly + 2.0 + others[1]
        span[na - 1, nb - 1] = np.inf  # both tails empty: no move
        out: list[Candidate] = []
        for i, j in _shortlist(span, cells, current):

            def exact(i: int = i, j: int = j) -> tuple[float, float, Callable[[], _Move]]:
                ox, oy = orders[x], orders[y]
                ex = ey = 0.0
                rev_b = rev_a = False
                if j + 1 < nb:
                    d0, d1 = metric(ox[i], oy[j + 1]), metric(ox[i], oy[-1])
                    ex, rev_b = min(d0, d1), d1 < d0
                if i + 1 < na:
                    d0, d1 = metric(oy[j], ox[i + 1]), metric(oy[j], ox[-1])
                    ey, rev_a = min(d0, d1), d1 < d0

                def build() -> _Move:
                    tb, ta = ox[i + 1 :], oy[j + 1 :]
                    return _Move(
                        x, y, ox[: i + 1] + (ta[::-1] if rev_b else ta), oy[: j + 1] + (tb[::-1] if rev_a else tb)
                    )

                lx = float(pa[i]) + (ex + lb - float(pb[j + 1]) if j + 1 < nb else 0.0)
                ly = float(pb[j]) + (ey + la - float(pa[i + 1]) if i + 1 < na else 0.0)
                return lx, ly, build

            out.append((float(span[i, j]), float(cells[i, j]), y, exact))
        return out

    def relocations(x: int, y: int, others: tuple[float, float]) -> list[Candidate]:
        """Bound-priced moves of runs of whole revisit-free pieces of walk x into a link of walk y."""
        a, b = orders[x], np.asarray(orders[y])
        pa, pb = pre[x], pre[y]
        na, nb = len(a), len(b)
        if na < 2:
            return []
        la, lb = float(pa[-1]), float(pb[-1])
        steps = np.diff(pa)
        # Pieces start after each long link; position 0 (the robot's cell) never moves.
        breaks = sorted({1, *(np.flatnonzero(steps > 1.0) + 1).tolist(), na})
        pieces = [(s, e - 1) for s, e in itertools.pairwise(breaks) if e > s]
        runs = [
            (pieces[u][0], pieces[v][1])
            for u in range(len(pieces))
            for v in range(u, min(u + _MAX_PIECES, len(pieces)))
        ]
        if not runs:
            return []
        link_b = np.zeros(nb)
        link_b[: nb - 1] = np.diff(pb)
        out: list[Candidate] = []
        spans, cellss, meta = [], [], []
        for s0, s1 in runs:
            inner = float(pa[s1] - pa[s0])
            if s1 + 1 < na:
                bridge = float(abs(rows[a[s0 - 1]] - rows[a[s1 + 1]]) + abs(cols[a[s0 - 1]] - cols[a[s1 + 1]]))
                lx = la - float(pa[s1 + 1] - pa[s0 - 1]) + bridge
            else:
                lx = float(pa[s0 - 1])
            for first, final in ((a[s0], a[s1]), (a[s1], a[s0])) if s1 > s0 else ((a[s0], a[s0]),):
                enter = manhattan(b, np.full(nb, first))
                leave = np.zeros(nb)
                if nb > 1:
                    leave[: nb - 1] = manhattan(np.full(nb - 1, final), b[1:])
                ly = lb + enter + inner + leave - link_b
                span = np.maximum(np.maximum((lx + 1.0) / rate[x], (ly + 1.0) / rate[y]), others[0])
                spans.append(span)
                cellss.append(lx + ly + 2.0 + others[1])
                meta.append((s0, s1, first == a[s0]))
        span_m = np.stack(spans)
        cells_m = np.stack(cellss)
        for r, j in _shortlist(span_m, cells_m, current):
            s0, s1, forward = meta[r]

            def exact(s0: int = s0, s1: int = s1, forward: bool = forward, j: int = j) -> Priced:
                ox, oy = orders[x], orders[y]
                first, final = (ox[s0], ox[s1]) if forward else (ox[s1], ox[s0])
                if s1 + 1 < na:
                    lx = la - float(pa[s1 + 1] - pa[s0 - 1]) + metric(ox[s0 - 1], ox[s1 + 1])
                else:
                    lx = float(pa[s0 - 1])
                ly = lb + metric(oy[j], first) + float(pa[s1] - pa[s0])
                if j + 1 < nb:
                    ly += metric(final, oy[j + 1]) - float(link_b[j])

                def build() -> _Move:
                    run = ox[s0 : s1 + 1] if forward else ox[s0 : s1 + 1][::-1]
                    return _Move(x, y, ox[:s0] + ox[s1 + 1 :], oy[: j + 1] + run + oy[j + 1 :])

                return lx, ly, build

            out.append((float(span_m[r, j]), float(cells_m[r, j]), y, exact))
        return out

    def claim() -> None:
        """Cells a walk already crosses on a transit join that walk, leaving the walk that held them: never
        longer for the crosser (the cell lies on its shortest transit), and the holder skips a cell."""
        holder = {v: z for z, o in enumerate(orders) for v in o[1:]}
        for x in range(k):
            changed = True
            while changed:
                changed = False
                order = orders[x]
                for t, (a, b) in enumerate(itertools.pairwise(order)):
                    if metric(a, b) <= 1.0:
                        continue
                    for v in path_between(nodes[a], nodes[b], traversable_nbrs)[:-1]:
                        z = holder.get(node_of.get(v, -1), -1)
                        if z < 0 or z == x:
                            continue
                        node = node_of[v]
                        oz = orders[z]
                        p = oz.index(node)
                        if p + 1 < len(oz):
                            gain = metric(oz[p - 1], node) + metric(node, oz[p + 1]) - metric(oz[p - 1], oz[p + 1])
                        else:
                            gain = metric(oz[p - 1], node)
                        if gain <= 0.0:
                            continue
                        del oz[p]
                        pre[z] = prefix(oz)
                        holder[node] = x
                        # Split the transit at the claimed cell; the rest of this link is looked at again.
                        order.insert(t + 1, node)
                        pre[x] = prefix(order)
                        changed = True
                        break
                    if changed:
                        break

    moves = 0
    claim()
    current = key_of([float(p[-1]) for p in pre])
    while moves < max_moves and (deadline is None or time.perf_counter() < deadline):
        lengths = [float(p[-1]) for p in pre]
        times = [(n + 1.0) / r for n, r in zip(lengths, rates, strict=True)]
        x = max(range(k), key=times.__getitem__)
        cands: list[Candidate] = []
        for y in range(k):
            if y == x:
                continue
            rest = [z for z in range(k) if z not in (x, y)]
            others = (max((times[z] for z in rest), default=0.0), sum(lengths[z] + 1.0 for z in rest))
            cands += tail_swaps(x, y, others)
            cands += relocations(x, y, others)
        cands.sort(key=lambda c: (c[0], c[1]))
        best: tuple[tuple[float, float], Callable[[], _Move]] | None = None
        for bound_span, bound_cells, y, exact in cands[:_EXACT_LIMIT]:
            if best is not None and (bound_span, bound_cells) >= best[0]:
                break
            lx, ly, build = exact()
            new = list(lengths)
            new[x], new[y] = lx, ly
            key = key_of(new)
            if _better(key, current) and (best is None or _better(key, best[0])):
                best = (key, build)
        if best is None:
            break
        move = best[1]()
        orders[move.x], orders[move.y] = move.order_x, move.order_y
        pre[move.x], pre[move.y] = prefix(move.order_x), prefix(move.order_y)
        moves += 1
        if polish is not None:
            for z in (move.x, move.y):
                region = np.zeros(h * w, dtype=bool)
                region[[nodes[v] for v in orders[z][1:]]] = True
                region[nodes[orders[z][0]]] |= own[nodes[orders[z][0]]] == z
                walk = [divmod(v, w) for v in _thread(orders[z], nodes, traversable_nbrs)]
                shorter = polish(walk, region.reshape(h, w))
                if len(shorter) < len(walk):
                    orders[z] = _order_of(shorter, region, node_of, w)
                    pre[z] = prefix(orders[z])
        claim()
        current = key_of([float(p[-1]) for p in pre])

    new_owner = np.full(h * w, -1, dtype=np.int32)
    for z, order in enumerate(orders):
        new_owner[[nodes[v] for v in order[1:]]] = z
    for z, order in enumerate(orders):
        s = nodes[order[0]]
        if cover.ravel()[s] and new_owner[s] < 0:
            new_owner[s] = z
    out_paths = tuple(tuple(divmod(v, w) for v in _thread(o, nodes, traversable_nbrs)) for o in orders)
    return ExchangedWalks(owner=new_owner.reshape(h, w), paths=out_paths)


def _better(a: tuple[float, float], b: tuple[float, float]) -> bool:
    return a[0] < b[0] - _EPS or (a[0] <= b[0] + _EPS and a[1] < b[1] - 0.5)


def _shortlist(
    span: npt.NDArray[np.float64], cells: npt.NDArray[np.float64], current: tuple[float, float]
) -> list[tuple[int, int]]:
    """Indices of the candidates whose bound beats ``current``, cheapest bound first (at most _SHORTLIST)."""
    ok = (span < current[0] - _EPS) | ((span <= current[0] + _EPS) & (cells < current[1] - 0.5))
    idx = np.flatnonzero(ok)
    if len(idx) > _SHORTLIST:
        idx = idx[np.argpartition(span.ravel()[idx], _SHORTLIST)[:_SHORTLIST]]
    idx = idx[np.lexsort((cells.ravel()[idx], span.ravel()[idx]))]
    rr, cc = np.divmod(idx, span.shape[1])
    return list(zip(rr.tolist(), cc.tolist(), strict=True))


def _thread(order: list[int], nodes: list[int], nbrs: list[tuple[int, ...]]) -> list[int]:
    """The walk (flat cells) of a visiting order: consecutive cells joined by BFS-shortest transits."""
    out = [nodes[order[0]]]
    for a, b in itertools.pairwise(order):
        out.extend(path_between(nodes[a], nodes[b], nbrs))
    return out


def _order_of(path: list[Cell], region: npt.NDArray[np.bool_], node_of: dict[int, int], w: int) -> list[int]:
    """Node ids of the robot's cell and then of ``region`` cells in first-visit order along ``path``."""
    first = path[0][0] * w + path[0][1]
    order = [node_of[first]]
    seen = {first}
    for r, c in path:
        v = r * w + c
        if v not in seen and region[v]:
            seen.add(v)
            order.append(node_of[v])
    return order
