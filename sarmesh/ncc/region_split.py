"""Split a grid among robots: an additively weighted geodesic Voronoi diagram, offsets tuned to target sizes.

Every cell goes to ``argmin_i d_i(cell) + a_i`` where ``d_i`` is the geodesic distance from robot i's seed
through the cells robot i may traverse. With additive offsets, a cell's predecessor on its owner's
shortest path has the same owner, so each territory is connected and contains its seed (DARP's
multiplicative weights lack this, one reason it fails to converge). The offsets ``a`` are tuned by Newton
steps on the boundary-band Laplacian, then exact per-robot moves (:func:`tune_voronoi`) — sizes count only
the cells to cover, territories also hold transit cells. Octile distances tie on whole wedges, so callers
add a small straight-line term first (:func:`tie_broken`). Diagonal steps and near-ties can leave
4-connected slivers; :func:`repair_connectivity` hands them to a 4-adjacent territory. Exact sizes come
afterwards from :mod:`sarmesh.ncc.region_balance`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from sarmesh.ncc.grid_geometry import Cell

IntGrid = npt.NDArray[np.int32]
_FOUR = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)
_TIE_WEIGHT = 0.05  # Euclidean term added to geodesic distances to break octile ties
_BAND = 1.0  # key units: cells this close to flipping count as the shared boundary
_MAX_STEP = 20.0  # key units: largest offset change of one Newton step
_SWEEPS = 3  # exact per-robot sweeps after the Newton steps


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


def tie_broken(
    dist: npt.NDArray[np.float64], seeds: Sequence[Cell], weight: float = _TIE_WEIGHT
) -> npt.NDArray[np.float64]:
    """``dist`` plus ``weight`` × the straight-line distance from each seed: octile distances tie on whole
    wedges (every cell reached through another seed is equally far from both), which makes territory sizes
    jump as offsets change; the small Euclidean term makes them change smoothly. A cell whose margin exceeds
    2 × ``weight`` per step still has its shortest-path predecessor in its territory."""
    k, h, w = dist.shape
    yy, xx = np.mgrid[0:h, 0:w]
    out = dist.copy()
    for i, (r, c) in enumerate(seeds[:k]):
        out[i] += weight * np.hypot(yy - r, xx - c)
    return out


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
    cell counts for. Newton steps first: sizes change with offsets through the territories' shared
    boundaries (d size_i / d a_j = weight of the band where i and j are within one unit, a graph
    Laplacian), so solving that k × k system moves all offsets at once, where a per-robot step needs many
    rounds to pass a surplus along a chain of neighbours. Then up to ``_SWEEPS`` sweeps of exact per-robot
    moves (each offset set so that its own territory hits its target, the others fixed). Returns the best
    split seen (worst relative size error).
    """
    k = dist.shape[0]
    t = np.asarray(targets, dtype=np.float64)
    a = np.zeros(k) if offsets is None else np.array(offsets, dtype=np.float64)
    reach = cover & np.isfinite(dist).any(axis=0)
    d = dist[:, reach]
    n = d.shape[1]
    wc = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)[reach]
    cols = np.arange(n)
    iterations = 0
    best: tuple[float, npt.NDArray[np.float64]] | None = None

    def measure(a: npt.NDArray[np.float64]) -> tuple[float, npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        keys = d + a[:, None]
        own = np.argmin(keys, axis=0)
        sizes = np.bincount(own, weights=wc, minlength=k)
        err = sizes - t
        return float(np.max(np.abs(err) / np.maximum(t, 1.0))), err, keys

    scale, last = 1.0, math.inf
    for _ in range(max_iter):
        iterations += 1
        score, err, keys = measure(a)
        if best is None or score < best[0]:
            best = (score, a.copy())
        if score <= tolerance or k == 1 or n == 0:
            break
        # Step control: an overshoot (worse than the last step) halves the step, progress lets it grow back.
        scale = 0.5 * scale if score > last else min(1.0, 1.5 * scale)
        last = score
        two = np.argpartition(keys, 1, axis=0)[:2]
        k0, k1 = keys[two[0], cols], keys[two[1], cols]
        first = np.where(k0 <= k1, two[0], two[1])
        second = np.where(k0 <= k1, two[1], two[0])
        with np.errstate(invalid="ignore"):
            band = np.isfinite(k1) & np.isfinite(k0) & (np.abs(k1 - k0) < _BAND)
        shared = np.zeros((k, k))
        np.add.at(shared, (first[band], second[band]), wc[band] / _BAND)
        shared += shared.T
        lap = np.diag(shared.sum(axis=1)) - shared
        # A territory with no band (walled in, or empty) still gets a small step of its own.
        lap += np.eye(k) * max(1e-3 * float(shared.sum(axis=1).max()), 1e-3)
        step = np.linalg.solve(lap, err)
        a += scale * np.clip(step - step.mean(), -_MAX_STEP, _MAX_STEP)
    assert best is not None
    if best[0] > tolerance and k > 1 and n > 0:
        a = best[1].copy()
        for _ in range(_SWEEPS):
            score, err, keys = measure(a)
            for i in np.argsort(-np.abs(err)).tolist():
                _exact_offset(d, keys, a, i, t[i], wc)
            score, _, _ = measure(a)
            if score < best[0]:
                best = (score, a.copy())
            if score <= tolerance:
                break
    a = best[1]
    owner, _ = _assign(dist + a[:, None, None])
    return VoronoiSplit(owner=owner, offsets=a, iterations=iterations)


def _exact_offset(
    d: npt.NDArray[np.float64],
    keys: npt.NDArray[np.float64],
    a: npt.NDArray[np.float64],
    i: int,
    target: float,
    wc: npt.NDArray[np.float64],
) -> None:
    """Set ``a[i]`` (and row i of ``keys``) so that territory i, the other offsets fixed, is nearest ``target``."""
    row = keys[i].copy()
    keys[i] = np.inf
    others = keys.min(axis=0)
    keys[i] = row
    with np.errstate(invalid="ignore"):
        # Cell goes to i exactly when a[i] < flip.
        flip = others - d[i]
    flip[np.isnan(flip)] = -np.inf
    sure = float(wc[np.isposinf(flip)].sum())
    fin = np.isfinite(flip)
    if not fin.any():
        return
    order = np.argsort(-flip[fin], kind="stable")
    f = flip[fin][order]
    cum = np.cumsum(wc[fin][order])
    # Offsets can only fall between distinct flip values: candidate counts end at each drop.
    ends = np.concatenate(([0], np.flatnonzero(f[:-1] > f[1:]) + 1, [len(f)]))
    taken = np.where(ends > 0, cum[np.maximum(ends - 1, 0)], 0.0) + sure
    j = int(ends[int(np.argmin(np.abs(taken - target)))])
    if j == 0:
        a[i] = float(f[0]) + 1.0
    elif j == len(f):
        a[i] = float(f[-1]) - 1.0
    else:
        a[i] = 0.5 * float(f[j - 1] + f[j])
    keys[i] = d[i] + a[i]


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
