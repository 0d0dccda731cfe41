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
from dataclasses import dataclass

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
    r, c = ok.nonzero()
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
    """:func:`pair_vertices` for the pattern pairs (a[k], b[k]) at once (the same pairs, one numpy pass)."""
    K = len(a)
    if K == 0:
        return []
    owner, ia, jb = pair_vertices_flat(
        np.concatenate([p.lam for p in a]), np.concatenate([p.kappa for p in a]),
        np.array([len(p.lam) for p in a], np.int64),
        np.concatenate([p.lam for p in b]), np.concatenate([p.kappa for p in b]),
        np.array([len(p.lam) for p in b], np.int64),
        shifts, offsets, tol_arc=tol_arc, tol_turn=tol_turn,
    )  # fmt: skip
    cuts = owner.searchsorted(np.arange(K + 1)).tolist()
    pairs = np.stack([ia, jb], 1)
    return [pairs[cuts[k] : cuts[k + 1]] for k in range(K)]


def pair_vertices_flat(
    lam_a: F64Array,
    kappa_a: F64Array,
    count_a: npt.NDArray[np.int64],
    lam_b: F64Array,
    kappa_b: F64Array,
    count_b: npt.NDArray[np.int64],
    shifts: Sequence[float] | F64Array,
    offsets: Sequence[float] | F64Array,
    *,
    tol_arc: float = 0.05,
    tol_turn: float = 0.05,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """:func:`pair_vertices_many` on the patterns' vertices concatenated (``count_*`` per pattern):
    (pair k, vertex i of a[k], vertex j of b[k]) arrays ordered by k, then i.

    Candidates of all pairs are tested on padded arrays; only the greedy choice among the few that
    pass the tolerance runs in Python.
    """
    cands = vertex_candidates_flat(
        lam_a, kappa_a, count_a, lam_b, kappa_b, count_b, shifts, offsets, tol_arc=tol_arc, tol_turn=tol_turn
    )
    pick = assign_greedy(cands)
    return cands.pair[pick], cands.ia[pick], cands.jb[pick]


@dataclass(frozen=True)
class VertexCandidates:
    """Vertex combinations (C,) that pass both tolerance windows, ordered by pattern pair then vertex:
    the pair k, vertex i of a[k], vertex j of b[k], and ``score`` = (Δλ/tol_arc)² + (Δκ/tol_turn)²
    (< 2). ``rank`` orders ties as the three-period layout of :func:`pair_vertices` does."""

    pair: npt.NDArray[np.int64]
    ia: npt.NDArray[np.int64]
    jb: npt.NDArray[np.int64]
    score: F64Array
    rank: npt.NDArray[np.int64]
    width_a: int
    width_b: int

    def __len__(self) -> int:
        return len(self.pair)


def vertex_candidates_flat(
    lam_a: F64Array,
    kappa_a: F64Array,
    count_a: npt.NDArray[np.int64],
    lam_b: F64Array,
    kappa_b: F64Array,
    count_b: npt.NDArray[np.int64],
    shifts: Sequence[float] | F64Array,
    offsets: Sequence[float] | F64Array,
    *,
    tol_arc: float = 0.05,
    tol_turn: float = 0.05,
) -> VertexCandidates:
    """Every vertex combination of the pattern pairs (a[k], b[k]) (given concatenated, as in
    :func:`pair_vertices_flat`) lying within the tolerance of each other once b[k] is moved by
    ``shifts[k]`` and ``offsets[k]``; one numpy pass on padded arrays."""
    K = len(count_a)
    e64 = np.zeros(0, np.int64)
    if K == 0:
        return VertexCandidates(e64, e64, e64, np.zeros(0), e64, 0, 0)
    na, nb = np.asarray(count_a, np.int64), np.asarray(count_b, np.int64)
    va, vb = int(na.max()), int(nb.max())

    def layout(
        counts: npt.NDArray[np.int64], width: int, size: int
    ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
        # Where each padded cell reads from, and which cells lie past their pattern's end (NaN).
        start = np.zeros(K, np.int64)
        counts[:-1].cumsum(out=start[1:])
        col = np.arange(width)
        at = np.minimum(start[:, None] + col[None, :], size - 1)
        return at, col[None, :] >= counts[:, None]

    at_a, pad_a = layout(na, va, len(lam_a))
    at_b, pad_b = layout(nb, vb, len(lam_b))
    la, ka = lam_a[at_a], kappa_a[at_a]
    la[pad_a] = np.nan
    ka[pad_a] = np.nan
    sh = np.asarray(shifts, np.float64)[:, None]
    lb, kb = lam_b[at_b], kappa_b[at_b]
    lb[pad_b] = np.nan
    kb[pad_b] = np.nan
    lb += sh
    kb += TWO_PI * sh
    kb += np.asarray(offsets, np.float64)[:, None]
    # Compare a one period either side too (windows straddling λ = 0 or 1): with tol_arc < 1/2 only the
    # period nearest in λ can pass, so pick it per combination instead of testing all three.
    gap = lb[:, None, :] - la[:, :, None]  # (K, va, vb)
    with np.errstate(invalid="ignore"):
        rep = np.rint(gap)
        np.maximum(rep, -1.0, out=rep)
        np.minimum(rep, 1.0, out=rep)
        dl = np.abs(gap - rep) / tol_arc
        dk = np.abs(ka[:, :, None] + TWO_PI * rep - kb[:, None, :]) / tol_turn
        ok = (dl < 1.0) & (dk < 1.0)
    # Positions in the flat (K, va, vb) layout: 1-D gathers, and the three indices by arithmetic.
    at = ok.reshape(-1).nonzero()[0]
    kk, rest = np.divmod(at, max(va * vb, 1))
    ii, c = np.divmod(rest, max(vb, 1))
    dl_at, dk_at = dl.reshape(-1)[at], dk.reshape(-1)[at]
    score = dl_at * dl_at + dk_at * dk_at
    rank = (rep.reshape(-1)[at].astype(np.int64) + 1) * va + ii
    return VertexCandidates(kk, ii, c, score, rank, va, vb)


def assign_greedy(cands: VertexCandidates, extra: F64Array | None = None) -> npt.NDArray[np.int64]:
    """Positions into ``cands`` of the one-to-one pairing that takes, pattern pair by pattern pair, the
    lowest ``score + extra`` first (each vertex used at most once), ordered by pair then vertex of a.

    ``extra`` (C,) adds a caller's cost (e.g. geometric) to each candidate; +inf rules one out."""
    score = cands.score if extra is None else cands.score + extra
    kk, ii, c = cands.pair, cands.ia, cands.jb
    ikey = kk * cands.width_a + ii
    jkey = kk * cands.width_b + c
    live = np.isfinite(score).nonzero()[0]
    if len(live) == 0:
        return np.zeros(0, np.int64)
    if np.bincount(ikey[live]).max() == 1 and np.bincount(jkey[live]).max() == 1:
        # No vertex is wanted twice (the usual case): greedy takes every candidate, already ordered
        # by pair then vertex of a.
        return np.asarray(live, np.int64)
    # Best first; ties in the order of the three-period layout (period, then vertex of a, then of b).
    order = np.lexsort((c, cands.rank, score, kk))
    if extra is not None:
        order = order[np.isfinite(score[order])]
    used_a: set[int] = set()
    used_b: set[int] = set()
    found: list[int] = []
    for n, ka_, kb_ in zip(order.tolist(), ikey[order].tolist(), jkey[order].tolist(), strict=True):
        if ka_ in used_a or kb_ in used_b:
            continue
        used_a.add(ka_)
        used_b.add(kb_)
        found.append(n)
    pick = np.asarray(found, np.int64)
    return np.asarray(pick[np.lexsort((ii[pick], kk[pick]))], np.int64)
