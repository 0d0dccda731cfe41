"""Split a grid among robots: an additively weighted geodesic Voronoi diagram, offsets tuned to target sizes.

Every cell goes to ``argmin_i d_i(cell) + a_i`` where ``d_i`` is the geodesic distance from robot i's seed
through the cells robot i may traverse. With additive offsets, a cell's predecessor on its owner's
shortest path has the same owner, so each territory is connected and contains its seed (DARP's
multiplicative weights lack this, one reason it fails to converge). The offsets ``a`` are tuned by a
damped per-robot step of (size error ÷ boundary band) — sizes count only the cells to cover, territories
also hold transit cells. Diagonal steps can leave 4-connected slivers; :func:`repair_connectivity` hands
them to a 4-adjacent territory. Exact sizes come afterwards from :mod:`sarmesh.ncc.region_balance`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from sarmesh.ncc.grid_geometry import Cell

IntGrid = npt.NDArray[np.int32]
_FOUR = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)


@dataclass(frozen=True)
class VoronoiSplit:
    """Owner per cell (−1: nobody can reach it) and the tuned offsets (cells)."""

    owner: IntGrid
    offsets: npt.NDArray[np.float64]
    iterations: int


def _assign(keys: npt.NDArray[np.float64]) -> tuple[IntGrid, npt.NDArray[np.float64]]:
    """Owner per cell and the margin to the runner-up (inf when only one robot can reach the cell)."""
    owner = np.argmin(keys, axis=0).astype(np.int32)
    best = np.take_along_axis(keys, owner[None].astype(np.intp), axis=0)[0]
    owner[~np.isfinite(best)] = -1
    if keys.shape[0] > 1:
        two = np.partition(keys, 1, axis=0)
        with np.errstate(invalid="ignore"):
            margin = np.where(np.isfinite(two[1]), two[1] - two[0], np.inf)
    else:
        margin = np.full(best.shape, np.inf)
    return owner, margin


def tune_voronoi(
    dist: npt.NDArray[np.float64],
    cover: npt.NDArray[np.bool_],
    targets: Sequence[float],
    max_iter: int = 60,
    tolerance: float = 0.01,
    offsets: npt.NDArray[np.float64] | None = None,
    weights: npt.NDArray[np.float64] | None = None,
) -> VoronoiSplit:
    """Tune additive offsets until every territory holds ``targets[i]`` cover cells within ``tolerance``.

    ``dist`` is k × H × W (``inf`` = unreachable for that robot); ``weights`` (default 1) is what each cover
    cell counts for. Returns the best split seen.
    """
    k = dist.shape[0]
    t = np.asarray(targets, dtype=np.float64)
    a = np.zeros(k) if offsets is None else np.array(offsets, dtype=np.float64)
    best: tuple[float, IntGrid, npt.NDArray[np.float64], int] | None = None
    cover_flat = cover.ravel()
    wc = (np.ones(cover.shape) if weights is None else np.asarray(weights, dtype=np.float64)).ravel()[cover_flat]
    it = 0
    for it in range(1, max_iter + 1):
        owner, margin = _assign(dist + a[:, None, None])
        own = owner.ravel()[cover_flat]
        sizes = np.bincount(own[own >= 0], weights=wc[own >= 0], minlength=k)
        err = sizes - t
        score = float(np.max(np.abs(err) / np.maximum(t, 1.0)))
        if best is None or score < best[0]:
            best = (score, owner, a.copy(), it)
        if score <= tolerance or k == 1:
            break
        band = (margin.ravel()[cover_flat] < 1.0) & (own >= 0)
        width = np.bincount(own[band], weights=wc[band], minlength=k)
        step = 0.6 * err / np.maximum(width, 4.0)
        a += np.clip(step, -4.0, 4.0)
        a -= a.mean()
    assert best is not None
    return VoronoiSplit(owner=best[1], offsets=best[2], iterations=it)


def repair_connectivity(
    owner: IntGrid, dist: npt.NDArray[np.float64], offsets: npt.NDArray[np.float64], seeds: Sequence[Cell]
) -> IntGrid:
    """Make every territory 4-connected and holding its seed; stray pieces go to a 4-adjacent territory.

    Cells no territory can absorb (no 4-adjacent territory whose robot may traverse them) stay with their
    first owner, disconnected; callers find them with :func:`disconnected_cells`.
    """
    out = owner.copy()
    h, w = out.shape
    k = dist.shape[0]
    for i, s in enumerate(seeds):
        if np.isfinite(dist[i][s]):
            out[s] = i
    # Cells someone can reach but nobody owns (e.g. after mapping a coarse split to cells) are orphans too.
    lost = (out == -1) & np.isfinite(dist).any(axis=0)
    out[lost] = -2
    lr, lc = np.nonzero(lost)
    orphans: list[tuple[int, int]] = list(zip(lr.tolist(), lc.tolist(), strict=True))
    for i in range(k):
        labels, n = ndimage.label(out == i, structure=_FOUR)
        if n <= 1:
            continue
        keep = labels[seeds[i]]
        stray = (labels > 0) & (labels != keep)
        rr, cc = np.nonzero(stray)
        out[stray] = -2
        orphans.extend(zip(rr.tolist(), cc.tolist(), strict=True))
    if not orphans:
        return out
    keys = dist + offsets[:, None, None]
    queue: deque[tuple[int, int]] = deque(orphans)
    stalled = 0
    while queue and stalled <= len(queue):
        r, c = queue.popleft()
        if out[r, c] != -2:
            continue
        best_i, best_key = -1, np.inf
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            nr, nc = r + dr, c + dc
            if 0 <= nr < h and 0 <= nc < w:
                j = int(out[nr, nc])
                if j >= 0 and keys[j, r, c] < best_key:
                    best_i, best_key = j, float(keys[j, r, c])
        if best_i >= 0:
            out[r, c] = best_i
            stalled = 0
        else:
            queue.append((r, c))
            stalled += 1
    for r, c in queue:
        if out[r, c] == -2:
            out[r, c] = owner[r, c] if owner[r, c] >= 0 else int(np.argmin(keys[:, r, c]))
    return out


def disconnected_cells(owner: IntGrid, seeds: Sequence[Cell]) -> npt.NDArray[np.bool_]:
    """Cells whose territory piece does not hold that territory's seed."""
    bad = np.zeros(owner.shape, dtype=bool)
    for i, s in enumerate(seeds):
        labels, n = ndimage.label(owner == i, structure=_FOUR)
        if n > 1 or (n == 1 and labels[s] == 0):
            bad |= (labels > 0) & (labels != labels[s])
    return bad
