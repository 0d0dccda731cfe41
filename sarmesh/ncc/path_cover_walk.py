"""A coverage walk of one region: a maximum 2-matching cover, spliced into few pieces, stitched by transits.

1. Maximum 2-matching of the region's 4-connected grid graph (every cell gets at most two links; grid
   graphs are bipartite, so this is a max-flow). Its components are vertex-disjoint paths and cycles and
   it has the fewest path pieces any such cover can have. The robot's cell may take only one link, so the
   walk can start there.
2. Splice: where a link (a, b) of one component runs parallel to a link (x, y) of another (a 2×2 square),
   swap them for (a, x) and (b, y). With a cycle on either side this merges the two into one component —
   STC's block merging, without needing whole 2×2 blocks. A path end next to a cycle opens the cycle
   into the path; two adjacent path ends join.
3. Stitch: walk the robot's own piece, then take the BFS-shortest transit over traversable cells to the
   nearest entry of a remaining piece (a path end, or any cell of a cycle), walk it whole, repeat.

Revisits come only from the transits (a region that ends as one piece is walked without revisits).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import maximum_flow

from sarmesh.errors import PlanningError
from sarmesh.ncc.grid_geometry import Cell, bfs_path


def grid_neighbours(mask: npt.NDArray[np.bool_]) -> list[tuple[int, ...]]:
    """4-neighbours (flat indices) of every ``mask`` cell; reuse it across walks on the same mask."""
    h, w = mask.shape
    m = mask.ravel().tolist()
    out: list[tuple[int, ...]] = [()] * (h * w)
    for idx in np.flatnonzero(mask).tolist():
        r, c = divmod(idx, w)
        nb = []
        if r + 1 < h and m[idx + w]:
            nb.append(idx + w)
        if c + 1 < w and m[idx + 1]:
            nb.append(idx + 1)
        if r > 0 and m[idx - w]:
            nb.append(idx - w)
        if c > 0 and m[idx - 1]:
            nb.append(idx - 1)
        out[idx] = tuple(nb)
    return out


def _two_matching(region: npt.NDArray[np.bool_], pinned: int) -> list[list[int]]:
    """Links per cell (flat index) of a maximum 2-matching; ``pinned`` gets at most one link."""
    h, w = region.shape
    cells = np.flatnonzero(region)
    m = len(cells)
    node = np.full(h * w, -1, dtype=np.int64)
    node[cells] = np.arange(m)
    rr, cc = np.divmod(cells, w)
    black = (rr + cc) % 2 == 0
    src, dst, cap = [], [], []
    s_node, t_node = m, m + 1
    caps = np.full(m, 2, dtype=np.int32)
    if pinned >= 0:
        caps[node[pinned]] = 1
    src.append(np.full(int(black.sum()), s_node))
    dst.append(np.arange(m)[black])
    cap.append(caps[black])
    src.append(np.arange(m)[~black])
    dst.append(np.full(int((~black).sum()), t_node))
    cap.append(caps[~black])
    bcells = cells[black]
    br, bc = rr[black], cc[black]
    for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        nr, nc = br + dr, bc + dc
        ok = (nr >= 0) & (nr < h) & (nc >= 0) & (nc < w)
        nidx = np.where(ok, nr * w + nc, 0)
        ok &= region.ravel()[nidx]
        src.append(node[bcells[ok]])
        dst.append(node[nidx[ok]])
        cap.append(np.ones(int(ok.sum()), dtype=np.int32))
    s = np.concatenate(src)
    d = np.concatenate(dst)
    c = np.concatenate(cap).astype(np.int32)
    graph = csr_matrix((c, (s, d)), shape=(m + 2, m + 2))
    flow = maximum_flow(graph, s_node, t_node).flow.tocoo()
    links: list[list[int]] = [[] for _ in range(h * w)]
    sel = (flow.data > 0) & (flow.row < m) & (flow.col < m)
    for a, b in zip(cells[flow.row[sel]].tolist(), cells[flow.col[sel]].tolist(), strict=True):
        links[a].append(b)
        links[b].append(a)
    return links


class _Pieces:
    """Union-find over link components, with a cycle flag per root."""

    def __init__(self, links: list[list[int]], cells: list[int]) -> None:
        self.parent = {v: v for v in cells}
        self.cycle: dict[int, bool] = {}
        for v in cells:
            for u in links[v]:
                self.union(u, v)
        size: dict[int, int] = {}
        edges: dict[int, int] = {}
        for v in cells:
            r = self.find(v)
            size[r] = size.get(r, 0) + 1
            edges[r] = edges.get(r, 0) + len(links[v])
        for r, n in size.items():
            self.cycle[r] = edges[r] // 2 == n

    def find(self, x: int) -> int:
        p = self.parent
        while p[x] != x:
            p[x] = p[p[x]]
            x = p[x]
        return x

    def union(self, a: int, b: int, cycle: bool | None = None) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[rb] = ra
        if cycle is not None:
            self.cycle[ra] = cycle


def _splice(links: list[list[int]], cells: list[int], w: int, h: int, cap: dict[int, int]) -> None:
    """Merge components by parallel-link swaps and end joins until no move applies."""
    pieces = _Pieces(links, cells)
    in_region = set(cells)
    changed = True
    while changed:
        changed = False
        for a in cells:
            swapped = False
            for b in list(links[a]):
                if b < a:
                    continue
                ra = pieces.find(a)
                horizontal = b - a == 1
                for p in (w, -w) if horizontal else (1, -1):
                    x, y = a + p, b + p
                    if x not in in_region or y not in in_region:
                        continue
                    if not horizontal and (x // w != a // w or y // w != b // w):
                        continue
                    if y not in links[x]:
                        continue
                    rx = pieces.find(x)
                    if rx == ra or not (pieces.cycle[ra] or pieces.cycle[rx]):
                        continue
                    links[a].remove(b)
                    links[b].remove(a)
                    links[x].remove(y)
                    links[y].remove(x)
                    links[a].append(x)
                    links[x].append(a)
                    links[b].append(y)
                    links[y].append(b)
                    both = pieces.cycle[ra] and pieces.cycle[rx]
                    pieces.union(a, x, cycle=both)
                    changed = swapped = True
                    break
                if swapped:
                    break
        # Path ends: join to another path's end, or open an adjacent cycle into the path.
        for e in cells:
            if len(links[e]) >= cap.get(e, 2):
                continue
            re = pieces.find(e)
            if pieces.cycle[re]:
                continue
            r = e // w
            for f in (e + w, e - w, e + 1, e - 1):
                if f not in in_region or (f in (e + 1, e - 1) and f // w != r):
                    continue
                rf = pieces.find(f)
                if rf == re:
                    continue
                if len(links[f]) < cap.get(f, 2) and not pieces.cycle[rf]:
                    links[e].append(f)
                    links[f].append(e)
                    pieces.union(e, f, cycle=False)
                    changed = True
                    break
                if pieces.cycle[rf] and cap.get(f, 2) == 2:
                    g = links[f][0]
                    links[f].remove(g)
                    links[g].remove(f)
                    links[e].append(f)
                    links[f].append(e)
                    pieces.union(e, f, cycle=False)
                    changed = True
                    break


def _pieces_of(links: list[list[int]], cells: list[int]) -> list[tuple[bool, list[int]]]:
    """(is_cycle, cells in walking order) for every component."""
    seen: set[int] = set()
    out: list[tuple[bool, list[int]]] = []
    for v in cells:
        if v in seen or len(links[v]) == 2:
            continue
        seq = [v]
        seen.add(v)
        prev, cur = -1, v
        while True:
            nxt = [u for u in links[cur] if u != prev]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
            seen.add(cur)
            seq.append(cur)
        out.append((False, seq))
    for v in cells:
        if v in seen:
            continue
        seq = [v]
        seen.add(v)
        back, at = v, links[v][0]
        while at != v:
            seq.append(at)
            seen.add(at)
            step = links[at][0] if links[at][0] != back else links[at][1]
            back, at = at, step
        out.append((True, seq))
    return out


def _ends(is_cycle: bool, seq: list[int]) -> list[tuple[int, int, int, bool]]:
    """Ways to walk a piece whole as (first, last, rotation, forward): a path from either end; a cycle from
    any cell in either direction. :func:`_order` builds the cell list of one of them."""
    if not is_cycle:
        return (
            [(seq[0], seq[-1], 0, True), (seq[-1], seq[0], 0, False)] if len(seq) > 1 else [(seq[0], seq[0], 0, True)]
        )
    m = len(seq)
    out = []
    for i in range(m):
        out.append((seq[i], seq[i - 1], i, True))
        out.append((seq[i], seq[(i + 1) % m], i, False))
    return out


def _order(is_cycle: bool, seq: list[int], i: int, forward: bool) -> list[int]:
    if not is_cycle:
        return seq if forward else seq[::-1]
    rot = seq[i:] + seq[:i]
    return rot if forward else [rot[0], *rot[:0:-1]]


def path_cover_walk(
    region: npt.NDArray[np.bool_],
    traversable: npt.NDArray[np.bool_],
    start: Cell,
    traversable_nbrs: list[tuple[int, ...]] | None = None,
) -> list[Cell]:
    """Cells in visiting order from ``start``: 4-adjacent steps over ``traversable``, covering ``region``.

    ``traversable_nbrs`` is :func:`grid_neighbours` of ``traversable``, if the caller has it. Raises
    PlanningError if ``start`` is not traversable or some region cell cannot be reached from it.
    """
    w = region.shape[1]
    if not traversable[start]:
        raise PlanningError(f"walk start {start} is not traversable")
    region = region & traversable
    s = start[0] * w + start[1]
    cells = np.flatnonzero(region).tolist()
    if not cells:
        return [start]
    # Match and splice on the region's bounding box: per-cell tables then scale with the region, not the map.
    rr, cc = np.nonzero(region)
    r0, c0 = int(rr.min()), int(cc.min())
    sub = region[r0 : int(rr.max()) + 1, c0 : int(cc.max()) + 1]
    hs, ws = sub.shape
    local = (rr - r0) * ws + (cc - c0)
    pinned = (start[0] - r0) * ws + (start[1] - c0) if region[start] else -1
    links = _two_matching(sub, pinned)
    cap = {pinned: 1} if pinned >= 0 else {}
    _splice(links, local.tolist(), ws, hs, cap)
    to_global = {int(a): int(b) for a, b in zip(local.tolist(), cells, strict=True)}
    pieces = [(cyc, [to_global[v] for v in seq]) for cyc, seq in _pieces_of(links, local.tolist())]
    pinned = s if region[start] else -1
    nbrs_t = grid_neighbours(traversable) if traversable_nbrs is None else traversable_nbrs
    walk = [s]
    remaining: dict[int, tuple[bool, list[int]]] = dict(enumerate(pieces))
    entry: dict[int, int] = {}
    for pid, (is_cycle, seq) in remaining.items():
        for v in seq if is_cycle else {seq[0], seq[-1]}:
            entry[v] = pid
    if pinned >= 0:
        pid = entry[s]
        _, seq = remaining.pop(pid)
        for v in (seq[0], seq[-1]):
            entry.pop(v, None)
        walk.extend((seq if seq[0] == s else seq[::-1])[1:])
    while remaining:
        # Cheapest of: detour into a piece from the middle of the walk and back, or transit from the end.
        pos: dict[int, int] = {}
        for i, v in enumerate(walk[:-1]):
            pos.setdefault(v, i)
        # (estimated extra cells, pid, walk index, (rotation, forward))
        best: tuple[int, int, int, tuple[int, bool]] | None = None
        for pid, (is_cycle, seq) in remaining.items():
            for first, end, rot, fwd in _ends(is_cycle, seq):
                for u in nbrs_t[first]:
                    i = pos.get(u, -1)
                    if i < 0:
                        continue
                    back = walk[i + 1]
                    est = abs(end // w - back // w) + abs(end % w - back % w) - 1
                    if best is None or est < best[0]:
                        best = (est, pid, i, (rot, fwd))
                if best is not None and best[0] == 0:
                    break
        leg = bfs_path(walk[-1], nbrs_t, entry)
        if leg is None and best is None:
            left = sum(len(p[1]) for p in remaining.values())
            raise PlanningError(f"{left} region cells cannot be reached from {start}")
        if best is not None and (leg is None or best[0] < max(len(leg) - 1, 0)):
            _, pid, i, (rot, fwd) = best
            order = _order(*remaining[pid], rot, fwd)
            # A transit may already have crossed the piece's far end; then it rejoins there.
            back_leg = bfs_path(order[-1], nbrs_t, {walk[i + 1]: 0}) or []
            walk[i + 1 : i + 1] = order[:-1] if order[-1] == walk[i + 1] else order + back_leg[:-1]
            is_cycle, seq = remaining.pop(pid)
            for v in seq if is_cycle else (seq[0], seq[-1]):
                entry.pop(v, None)
            continue
        assert leg is not None
        walk.extend(leg[:-1])
        at = leg[-1] if leg else walk.pop()
        pid = entry[at]
        is_cycle, seq = remaining.pop(pid)
        for v in seq if is_cycle else (seq[0], seq[-1]):
            entry.pop(v, None)
        if is_cycle:
            i = seq.index(at)
            order = seq[i:] + seq[:i]
        else:
            order = seq if seq[0] == at else seq[::-1]
        walk.extend(order)
    return [divmod(i, w) for i in walk]
