"""Re-split after a loss by proximity: orphaned cells go to the survivor whose remaining work is nearest.

Each survivor keeps what is left of its own region. Every orphaned cell (a lost robot's leftovers) is given
to the survivor at the smallest geodesic distance from that survivor's remaining cells or its current
cell, plus a per-survivor offset; the offsets are tuned (:func:`region_split.tune_voronoi`) so that own
cells plus orphans, ÷ rate, come out equal — remaining *time* is balanced, and orphans join the survivor
whose leftovers they border, so walks need few transits over covered ground. Correction rounds then shift
the targets by the revisits each walk actually has; the final walks get the caller's polish.

Units: cells and seconds.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt
from scipy import ndimage
from scipy.sparse.csgraph import dijkstra

from sarmesh.ncc.coverage_shares import round_targets
from sarmesh.ncc.geodesic_distance import step_graph
from sarmesh.ncc.grid_geometry import Cell
from sarmesh.ncc.region_split import tune_voronoi
from sarmesh.ncc.remaining_split import RemainingSplit

_TIE_WEIGHT = 0.05  # straight-line term breaking ties between step counts
_ROUNDS = 2  # sizing rounds, each re-sized by the revisits of the best round's walks (halved after an overshoot)
Walker = Callable[[npt.NDArray[np.bool_], Cell], list[Cell]]
Polisher = Callable[[list[Cell], npt.NDArray[np.bool_]], list[Cell]]


def _steps_from_sets(
    traversable: npt.NDArray[np.bool_], sources: Sequence[npt.NDArray[np.bool_]]
) -> npt.NDArray[np.float64]:
    """k × H × W 4-connected steps from the nearest cell of each source set (inf where unreachable)."""
    h, w = traversable.shape
    graph = step_graph(traversable)
    out = np.full((len(sources), h, w), np.inf)
    for i, src in enumerate(sources):
        cells = np.flatnonzero(src & traversable)
        if len(cells):
            d = dijkstra(graph, directed=True, unweighted=True, indices=cells, min_only=True)
            out[i] = np.asarray(d, dtype=np.float64).reshape(h, w)
    out[:, ~traversable] = np.inf
    return out


def split_orphans_by_proximity(
    cover: npt.NDArray[np.bool_],
    own: Sequence[npt.NDArray[np.bool_]],
    starts: Sequence[Cell],
    rates: Sequence[float],
    traversable: npt.NDArray[np.bool_],
    walk: Walker,
    polish: Polisher | None = None,
) -> RemainingSplit | None:
    """Survivors keep ``own[i]`` (∩ cover) and share the rest of ``cover``; None if some cell is unreachable."""
    k = len(starts)
    mine = np.zeros(cover.shape, dtype=bool)
    kept = []
    for i in range(k):
        region = own[i] & cover & ~mine
        mine |= region
        kept.append(region)
    pool = cover & ~mine
    if not pool.any():
        return None  # nothing orphaned: the keep-own split already is this split
    sources = []
    for i in range(k):
        src = kept[i].copy()
        src[starts[i]] = True
        sources.append(src)
    dist = _steps_from_sets(traversable, sources)
    # Step counts tie on whole bands of cells, so orphan counts could only jump; a small straight-line term
    # (1-Lipschitz, like the steps) lets the offsets hit their targets.
    for i in range(k):
        dist[i] += _TIE_WEIGHT * ndimage.distance_transform_edt(~sources[i])
    if not np.isfinite(dist[:, pool]).any(axis=0).all():
        return None
    rate = np.asarray(rates, dtype=np.float64)
    own_n = np.array([int(m.sum()) for m in kept], dtype=np.float64)
    n_pool = int(pool.sum())

    def targets_for(extra: npt.NDArray[np.float64]) -> list[int]:
        """Orphan counts giving equal (own + orphans + extra) ÷ rate, clamped at zero, summing to the pool."""
        t = (own_n.sum() + n_pool + extra.sum()) / rate.sum()
        want = np.maximum(rate * t - own_n - extra, 0.0)
        return round_targets((want * (n_pool / max(want.sum(), 1e-9))).tolist())

    def build(targets: list[int]) -> tuple[npt.NDArray[np.int32], list[list[Cell]]] | None:
        vor = tune_voronoi(dist, pool, targets)
        owner = np.full(cover.shape, -1, dtype=np.int32)
        for i in range(k):
            owner[kept[i]] = i
        take = pool & (vor.owner >= 0)
        if int(take.sum()) != n_pool:
            return None
        owner[take] = vor.owner[take]
        paths = [walk(owner == i, starts[i]) if (owner == i).any() else [starts[i]] for i in range(k)]
        return owner, paths

    best: tuple[float, npt.NDArray[np.int32], list[list[Cell]], npt.NDArray[np.float64]] | None = None
    extra = np.zeros(k)
    tried: set[tuple[int, ...]] = set()
    for _ in range(_ROUNDS):
        targets = targets_for(extra)
        if tuple(targets) in tried:
            break
        tried.add(tuple(targets))
        built = build(targets)
        if built is None:
            break
        owner, paths = built
        span = max(len(p) / rt for p, rt in zip(paths, rates, strict=True))
        # The revisits each walk actually has (transits, ragged leftovers) size the next round.
        seen = np.array([len(p) - int((owner == i).sum()) for i, p in enumerate(paths)], dtype=np.float64)
        if best is None or span < best[0]:
            best = (span, owner, paths, extra)
            extra = seen
        else:
            # Overshot: revisits moved with the cut. Halfway between the best round's sizing and this one's.
            extra = 0.5 * (best[3] + extra)
    if best is None:
        return None
    _, owner, paths, _ = best
    if polish is not None:
        paths = [polish(p, owner == i) if (owner == i).any() else p for i, p in enumerate(paths)]
    return RemainingSplit(owner=owner, paths=tuple(tuple(p) for p in paths))
