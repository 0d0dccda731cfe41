"""Homologous vertices of two matched objects, from their aligned curvature patterns.

The paper's rule: walking the vertices of the first pattern, a vertex (λ₁ᵢ, κ₁ᵢ) pairs with a vertex of
the second pattern lying within ±``tol_arc`` in λ and ±``tol_turn`` in κ (its example: 5 %,
(0.200, 1.000) accepts 0.150 < λ < 0.250 and 0.950 < κ < 1.050). Before comparing, the second
pattern is moved by the start shift and turn offset that the turning distance found, so the two
patterns start at the same object point. Each vertex is used at most once; when several qualify,
the closest (in tolerance units) wins.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from sarmesh.vision._types import F64Array
from sarmesh.vision.turning_function import TWO_PI, TurningFunction


def pair_vertices(
    a: TurningFunction,
    b: TurningFunction,
    shift: float,
    offset: float,
    *,
    tol_arc: float = 0.05,
    tol_turn: float = 0.05,
) -> npt.NDArray[np.int64]:
    """Index pairs (K, 2) ``(i in a, j in b)`` of homologous vertices, ordered along ``a``."""
    # b's vertex at λ sits at λ + shift on a, with κ raised by 2π·shift + offset (see turning_function).
    lb = b.lam + shift
    kb = b.kappa + TWO_PI * shift + offset
    # a repeated one period either side, so windows straddling λ = 0 or 1 still compare.
    reps = np.array([-1.0, 0.0, 1.0])
    la = (a.lam[None, :] + reps[:, None]).reshape(-1)
    ka = (a.kappa[None, :] + TWO_PI * reps[:, None]).reshape(-1)
    ia = np.tile(np.arange(len(a.lam)), 3)
    dl = np.abs(la[:, None] - lb[None, :]) / tol_arc
    dk = np.abs(ka[:, None] - kb[None, :]) / tol_turn
    ok = (dl < 1.0) & (dk < 1.0)
    if not ok.any():
        return np.zeros((0, 2), np.int64)
    r, c = np.nonzero(ok)
    score = dl[r, c] ** 2 + dk[r, c] ** 2
    used_a: set[int] = set()
    used_b: set[int] = set()
    pairs = []
    for k in np.argsort(score, kind="stable").tolist():
        i, j = int(ia[r[k]]), int(c[k])
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        pairs.append((i, j))
    pairs.sort()
    return np.asarray(pairs, np.int64).reshape(-1, 2)


def pair_vertices_many(
    a: Sequence[TurningFunction],
    b: Sequence[TurningFunction],
    shifts: Sequence[float] | F64Array,
    offsets: Sequence[float] | F64Array,
    *,
    tol_arc: float = 0.05,
    tol_turn: float = 0.05,
) -> list[npt.NDArray[np.int64]]:
    """:func:`pair_vertices` for the pattern pairs (a[k], b[k]) at once (the same pairs, one numpy pass).

    Candidates of all objects are tested on padded arrays; only the greedy choice among the few that
    pass the tolerance runs in Python.
    """
    K = len(a)
    if K == 0:
        return []
    na = np.array([len(p.lam) for p in a])
    nb = np.array([len(p.lam) for p in b])
    va, vb = int(na.max()), int(nb.max())
    la = np.full((K, va), np.nan)
    ka = np.full((K, va), np.nan)
    lb = np.full((K, vb), np.nan)
    kb = np.full((K, vb), np.nan)
    for k in range(K):
        la[k, : na[k]] = a[k].lam
        ka[k, : na[k]] = a[k].kappa
        lb[k, : nb[k]] = b[k].lam
        kb[k, : nb[k]] = b[k].kappa
    sh = np.asarray(shifts, np.float64)[:, None]
    lb += sh
    kb += TWO_PI * sh
    kb += np.asarray(offsets, np.float64)[:, None]
    reps = np.array([-1.0, 0.0, 1.0])[None, :, None]
    la3 = (la[:, None, :] + reps).reshape(K, -1)  # (K, 3 va), one period either side
    ka3 = (ka[:, None, :] + TWO_PI * reps).reshape(K, -1)
    dl = np.abs(la3[:, :, None] - lb[:, None, :]) / tol_arc
    dk = np.abs(ka3[:, :, None] - kb[:, None, :]) / tol_turn
    with np.errstate(invalid="ignore"):
        ok = (dl < 1.0) & (dk < 1.0)
    kk, r, c = np.nonzero(ok)
    score = dl[kk, r, c] ** 2 + dk[kk, r, c] ** 2
    order = np.lexsort((score, kk))
    ia = (r % va)[order].tolist()
    jb = c[order].tolist()
    owner = kk[order].tolist()
    used_a: set[tuple[int, int]] = set()
    used_b: set[tuple[int, int]] = set()
    found: list[list[tuple[int, int]]] = [[] for _ in range(K)]
    for k, i, j in zip(owner, ia, jb, strict=True):
        if (k, i) in used_a or (k, j) in used_b:
            continue
        used_a.add((k, i))
        used_b.add((k, j))
        found[k].append((i, j))
    return [np.asarray(sorted(f), np.int64).reshape(-1, 2) for f in found]
