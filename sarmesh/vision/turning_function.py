"""The curvature-evolution pattern κ(λ) of a polygon (Arkin et al.'s turning function) and its distance.

κ(λ) is the cumulative turning (exterior) angle against normalised arc length λ ∈ [0, 1): 0 along
the first edge, stepping by each vertex's turn, reaching 2π at the end of a simple closed curve. It is
invariant to translation, rotation and scale by construction. Its periodic part p(λ) = κ(λ) − 2πλ
repeats with period 1, which turns a change of start point into a cyclic shift of p plus a constant.

**Distance (method).** The paper's d = ∫(κ₁ − κ₂)² dλ, minimised over the start shift t and a constant
offset c (Arkin's rotation term), on p sampled as exact bin averages over ``n_samples`` bins:

    D(t) = min_c ∫ (p₁(λ + t) − p₂(λ) − c)² dλ = E[p₁²] + E[p₂²] − 2·corr(t) − (E[p₁] − E[p₂])²

with the circular cross-correlation corr(t) for every bin shift from one FFT; the best shift is refined
below a bin by a parabola through the three lowest values. Cost O(N log N) per pair, and all pairs of
two object sets are scored in one batched FFT.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from sarmesh.errors import VisionError
from sarmesh.vision._types import F64Array

TWO_PI = 2.0 * np.pi
N_SAMPLES = 128


@dataclass(frozen=True)
class TurningFunction:
    """Vertices of the pattern (λᵢ, κᵢ) and the sampled periodic part ``samples`` (length N).

    ``lam[i]`` is the normalised arc length at vertex i (``lam[0] = 0``); ``kappa[i]`` the cumulative
    turn just after vertex i, counting vertex 0's turn last (so ``kappa[0] = 0`` and the curve closes
    at 2π). ``perimeter`` is in the polygon's units (px).
    """

    lam: F64Array
    kappa: F64Array
    samples: F64Array
    perimeter: float
    vertex_ids: npt.NDArray[np.int64]


def turning_function(vertices: F64Array, n_samples: int = N_SAMPLES) -> TurningFunction:
    """The pattern of a closed polygon given by its vertices (V, 2), V >= 3, any orientation.

    Orientation is normalised so the total turn is +2π (either traversal gives the same pattern for a
    mirror-free pair of views). Raises :class:`VisionError` for degenerate polygons.
    """
    v = np.asarray(vertices, np.float64).reshape(-1, 2)
    if len(v) < 3 or not np.isfinite(v).all():
        raise VisionError(f"a turning function needs >= 3 finite vertices, got {len(v)}")
    edges = np.roll(v, -1, axis=0) - v
    length = np.hypot(edges[:, 0], edges[:, 1])
    keep = length > 1e-9
    if keep.sum() < 3:
        raise VisionError("polygon is degenerate (fewer than 3 non-zero edges)")
    ids = keep.nonzero()[0].astype(np.int64)
    if not keep.all():
        v = v[keep]
        edges = np.roll(v, -1, axis=0) - v
        length = np.hypot(edges[:, 0], edges[:, 1])
    heading = np.arctan2(edges[:, 1], edges[:, 0])
    # turn[i]: change of heading at vertex i (from edge i-1 to edge i), wrapped to (-π, π].
    turn = np.angle(np.exp(1j * (heading - np.roll(heading, 1))))
    total = turn.sum()
    if abs(abs(total) - TWO_PI) > 1e-6:
        raise VisionError(f"polygon is not simple (total turn {total:.3f} rad)")
    if total < 0:
        turn = -turn
    perimeter = float(length.sum())
    lam = np.concatenate([[0.0], length[:-1].cumsum()]) / perimeter
    kappa = np.concatenate([[0.0], turn[1:].cumsum()])
    return TurningFunction(lam, kappa, _bin_average(lam, kappa, n_samples), perimeter, ids)


def _bin_average(lam: F64Array, kappa: F64Array, n: int) -> F64Array:
    """Exact bin averages of the periodic part κ(λ) − 2πλ over n equal bins of [0, 1)."""
    knots = np.concatenate([lam, [1.0]])
    integral = np.concatenate([[0.0], np.cumsum(kappa * np.diff(knots))])
    edges = np.linspace(0.0, 1.0, n + 1)
    at_edges = np.interp(edges, knots, integral)
    centres = (np.arange(n) + 0.5) / n
    return np.asarray(np.diff(at_edges) * n - TWO_PI * centres, np.float64)


@dataclass(frozen=True)
class TurningMatch:
    """Distances (n, m) between two pattern sets, with the start ``shift`` (fraction of perimeter) and
    the turn ``offset`` (rad) that realise each: p_a(λ + shift) ≈ p_b(λ) + offset."""

    distance: F64Array
    shift: F64Array
    offset: F64Array


def _stack(patterns: Sequence[TurningFunction] | F64Array) -> F64Array:
    if isinstance(patterns, np.ndarray):
        return np.atleast_2d(patterns)
    if not patterns:
        return np.zeros((0, N_SAMPLES))
    return np.stack([p.samples for p in patterns])


def turning_distances(a: Sequence[TurningFunction] | F64Array, b: Sequence[TurningFunction] | F64Array) -> TurningMatch:
    """Minimised distance between every pattern of ``a`` and every pattern of ``b`` (one batched FFT)."""
    A, B = _stack(a), _stack(b)
    if A.shape[1] != B.shape[1]:
        raise VisionError(f"patterns sampled differently: {A.shape[1]} vs {B.shape[1]} bins")
    n = A.shape[1]
    if len(A) == 0 or len(B) == 0:
        empty = np.zeros((len(A), len(B)))
        return TurningMatch(empty, empty.copy(), empty.copy())
    fa, fb = np.fft.rfft(A, axis=1), np.fft.rfft(B, axis=1)
    corr = np.fft.irfft(fa[:, None, :] * np.conj(fb[None, :, :]), n=n, axis=2) / n  # corr[i, j, s]
    ma, mb = A.mean(1), B.mean(1)
    base = (A**2).mean(1)[:, None] + (B**2).mean(1)[None, :] - (ma[:, None] - mb[None, :]) ** 2
    d = base[:, :, None] - 2.0 * corr
    s = d.argmin(axis=2)
    ii, jj = np.indices(s.shape)
    d0 = d[ii, jj, s]
    dm, dp = d[ii, jj, (s - 1) % n], d[ii, jj, (s + 1) % n]
    curv = dm - 2 * d0 + dp
    frac = np.where(curv > 1e-12, 0.5 * (dm - dp) / np.where(curv > 1e-12, curv, 1.0), 0.0)
    frac = np.clip(frac, -0.5, 0.5)
    dist = np.maximum(d0 - 0.25 * (dm - dp) * frac, 0.0)
    shift = ((s + frac) / n) % 1.0
    shift = np.where(shift >= 1.0, 0.0, shift)
    return TurningMatch(dist, shift, ma[:, None] - mb[None, :])


def turning_distance(a: TurningFunction, b: TurningFunction) -> float:
    """Minimised distance between two patterns (rad², 0 for similar shapes)."""
    return float(turning_distances([a], [b]).distance[0, 0])


def turning_functions(polygons: Sequence[F64Array], n_samples: int = N_SAMPLES) -> list[TurningFunction | None]:
    """:func:`turning_function` for many polygons in one vectorised pass; None where a polygon is unusable."""
    if not polygons:
        return []
    polys = [np.asarray(p, np.float64).reshape(-1, 2) for p in polygons]
    counts = np.fromiter((len(p) for p in polys), np.int64, len(polys))
    return turning_functions_flat(np.concatenate(polys), counts, n_samples)


def turning_functions_flat(
    V: F64Array, counts: npt.NDArray[np.int64], n_samples: int = N_SAMPLES
) -> list[TurningFunction | None]:
    """:func:`turning_functions` for polygons given concatenated: vertices ``V`` (sum(counts), 2)."""
    out: list[TurningFunction | None] = [None] * len(counts)
    if len(counts) == 0:
        return out
    ok_poly = counts >= 3
    if not ok_poly.any():
        return out
    # Polygons with fewer than three vertices are left out of the batch (and stay None).
    if not ok_poly.all():
        keep = ok_poly.repeat(counts)
        for k, r in zip(
            ok_poly.nonzero()[0].tolist(), turning_functions_flat(V[keep], counts[ok_poly], n_samples), strict=True
        ):
            out[k] = r
        return out
    ft = turning_flat(V, counts, n_samples)
    ids = np.arange(int(counts.max()), dtype=np.int64)
    bounds = np.concatenate([[0], counts.cumsum()]).tolist()
    per = ft.perimeter.tolist()
    for k, good in enumerate(ft.good.tolist()):
        s, e = bounds[k], bounds[k + 1]
        if good:
            out[k] = TurningFunction(ft.lam[s:e], ft.kappa[s:e], ft.samples[k], per[k], ids[: e - s])
        else:
            try:
                out[k] = turning_function(V[s:e], n_samples)
            except VisionError:
                out[k] = None
    return out


@dataclass(frozen=True)
class FlatTurning:
    """Patterns of polygons given concatenated: ``lam`` and ``kappa`` (V,) per vertex, the sampled
    periodic parts ``samples`` (P, N), ``perimeter`` (P,) and ``good`` (P,): False where a polygon has
    a zero-length edge or is not simple (its values there are meaningless; see :func:`turning_function`)."""

    lam: F64Array
    kappa: F64Array
    samples: F64Array
    perimeter: F64Array
    good: npt.NDArray[np.bool_]


def turning_flat(V: F64Array, counts: npt.NDArray[np.int64], n_samples: int = N_SAMPLES) -> FlatTurning:
    """The patterns of polygons given concatenated (vertices ``V`` (sum(counts), 2), every count >= 3)
    in one vectorised pass, as flat arrays."""
    if len(counts) == 0 or counts.min() < 3:
        raise VisionError("turning_flat needs at least one polygon, each of >= 3 vertices")
    p = len(counts)
    ends_v = counts.cumsum()
    starts = ends_v - counts
    owner = np.arange(p).repeat(counts)
    nxt = np.arange(1, len(V) + 1)
    nxt[ends_v - 1] = starts
    edges = V[nxt] - V
    ex, ey = edges[:, 0], edges[:, 1]
    length = np.hypot(ex, ey)
    heading = np.arctan2(ey, ex)
    # turn[i]: change of heading at vertex i (from edge i-1 to edge i), wrapped to [-π, π).
    turn = np.empty_like(heading)
    turn[1:] = heading[1:] - heading[:-1]
    turn[starts] = heading[starts] - heading[ends_v - 1]
    turn += np.pi
    turn %= TWO_PI
    turn -= np.pi
    rows3 = np.empty((3, len(length)))
    rows3[0] = length
    rows3[1] = turn
    rows3[2] = ~(length > 1e-9)
    sums = np.add.reduceat(rows3, starts, axis=1)
    perimeter, total = sums[0], sums[1]
    good = (sums[2] == 0) & (np.abs(np.abs(total) - TWO_PI) < 1e-6)  # NaN counts as degenerate
    turn *= np.sign(total)[owner]
    cum = length.cumsum()
    cum -= length  # arc length before each vertex, global
    lam = (cum - cum[starts][owner]) / np.where(perimeter > 0, perimeter, 1.0)[owner]
    turn[starts] = 0.0
    ck = turn.cumsum()
    kappa = ck - ck[starts][owner]
    # Bin averages for all polygons at once: polygon k lives on [k, k+1) of one global axis, and the
    # integral of κ keeps running across polygons so the knots stay continuous.
    knot_x = np.empty(len(V) + p)
    knot_k = np.empty(len(V) + p)
    pos = np.arange(len(V)) + owner
    knot_x[pos] = owner + lam
    knot_k[pos] = kappa
    ends = ends_v + np.arange(p)
    knot_x[ends] = np.arange(1.0, p + 1.0)
    knot_k[ends] = 0.0
    widths = knot_x[1:] - knot_x[:-1]  # the last knot's width never enters the integral
    integral = np.empty(len(knot_x))
    integral[0] = 0.0
    widths *= knot_k[:-1]
    widths.cumsum(out=integral[1:])
    grid = (np.arange(p)[:, None] + _unit_grid(n_samples)[None, :]).reshape(-1)
    at = np.interp(grid, knot_x, integral).reshape(p, n_samples + 1)
    samples = at[:, 1:] - at[:, :-1]
    samples *= n_samples
    samples -= _ramp(n_samples)
    return FlatTurning(lam, kappa, samples, perimeter, good)


_GRIDS: dict[int, tuple[F64Array, F64Array]] = {}


def _grids(n: int) -> tuple[F64Array, F64Array]:
    got = _GRIDS.get(n)
    if got is None:
        got = (np.linspace(0.0, 1.0, n + 1), TWO_PI * (np.arange(n) + 0.5) / n)
        _GRIDS[n] = got
    return got


def _unit_grid(n: int) -> F64Array:
    """Bin edges 0, 1/n, ..., 1."""
    return _grids(n)[0]


def _ramp(n: int) -> F64Array:
    """2π times the bin centres: the mean of 2πλ over each bin."""
    return _grids(n)[1]


def _v_floor(d0: F64Array, dm: F64Array, dp: F64Array) -> F64Array:
    """The lowest value D(t) can reach within half a bin of a sampled minimum d0 between its neighbours
    dm and dp, if D is V-shaped there (as it is for step-like patterns, whose D(t) is piecewise linear):
    d0 − |dm − dp| / 2. A sharp minimum falling between two bins is sampled up to half a bin's slope
    too high, and comparing its sampled value against the best would drop it (a star's true start
    shift was lost that way)."""
    return np.asarray(d0 - 0.5 * np.abs(dm - dp), np.float64)


def shift_candidates(
    a: TurningFunction, b: TurningFunction, *, slack: float = 0.05, max_candidates: int = 8
) -> list[tuple[float, float, float]]:
    """Local minima ``(distance, shift, offset)`` of D(t) within ``slack`` (+ 50 %) of the best, best first.

    A shape with rotational symmetry (square, hexagon, star) has several equally good start shifts;
    only geometry (the epipolar constraint) can tell which one is right, so the caller gets them all.
    """
    n = len(a.samples)
    fa, fb = np.fft.rfft(a.samples), np.fft.rfft(b.samples)
    corr = np.fft.irfft(fa * np.conj(fb), n=n) / n
    ma, mb = a.samples.mean(), b.samples.mean()
    d = (a.samples**2).mean() + (b.samples**2).mean() - (ma - mb) ** 2 - 2.0 * corr
    left, right = np.roll(d, 1), np.roll(d, -1)
    minima = np.nonzero((d <= left) & (d < right))[0]
    if len(minima) == 0:
        minima = np.array([int(d.argmin())])
    best = float(d[minima].min())
    low = _v_floor(d[minima], left[minima], right[minima])
    minima = minima[low <= best + slack + 0.5 * best]
    minima = minima[np.argsort(d[minima])][:max_candidates]
    out = []
    for s in minima.tolist():
        dm, d0, dp = d[(s - 1) % n], d[s], d[(s + 1) % n]
        curv = dm - 2 * d0 + dp
        frac = float(np.clip(0.5 * (dm - dp) / curv, -0.5, 0.5)) if curv > 1e-12 else 0.0
        out.append((max(float(d0 - 0.25 * (dm - dp) * frac), 0.0), ((s + frac) / n) % 1.0, float(ma - mb)))
    return out


def distance_curves(
    A: F64Array,
    B: F64Array,
    fa: npt.NDArray[np.complex128] | None = None,
    fb: npt.NDArray[np.complex128] | None = None,
) -> F64Array:
    """D(t) at every bin shift for the sample rows (A[k], B[k]): (K, N), one batched FFT (see module doc).

    ``fa``/``fb`` are the rows' ``np.fft.rfft`` if the caller has them already."""
    return distance_curves_offsets(A, B, fa, fb)[0]


def distance_curves_offsets(
    A: F64Array,
    B: F64Array,
    fa: npt.NDArray[np.complex128] | None = None,
    fb: npt.NDArray[np.complex128] | None = None,
) -> tuple[F64Array, F64Array]:
    """:func:`distance_curves`, and each pair's turn offset mean(A[k]) - mean(B[k]) (rad) (K,)."""
    n = A.shape[1]
    if fa is None:
        fa = np.fft.rfft(A, axis=1)
    if fb is None:
        fb = np.fft.rfft(B, axis=1)
    corr = np.fft.irfft(fa * np.conj(fb), n=n, axis=1)
    # Row means as sum / n: what ndarray.mean computes, without its Python-level wrapper.
    offset = np.add.reduce(A, 1) / n
    offset -= np.add.reduce(B, 1) / n
    base = np.add.reduce(A * A, 1) / n + np.add.reduce(B * B, 1) / n - offset**2
    corr *= -2.0 / n
    corr += base[:, None]
    return np.asarray(corr, np.float64), offset


def curve_minima(d: F64Array) -> tuple[F64Array, F64Array]:
    """Distance and start shift at the global minimum of each D(t) row, refined below a bin by a parabola
    (the values :func:`turning_distances` reports)."""
    n = d.shape[1]
    rows = np.arange(len(d))
    s = d.argmin(axis=1)
    d0, dm, dp = d[rows, s], d[rows, (s - 1) % n], d[rows, (s + 1) % n]
    curv = dm - 2 * d0 + dp
    frac = np.where(curv > 1e-12, 0.5 * (dm - dp) / np.where(curv > 1e-12, curv, 1.0), 0.0)
    frac = np.clip(frac, -0.5, 0.5)
    dist = np.maximum(d0 - 0.25 * (dm - dp) * frac, 0.0)
    shift = ((s + frac) / n) % 1.0
    return dist, np.where(shift >= 1.0, 0.0, shift)


def shift_candidates_many(
    a: Sequence[TurningFunction], b: Sequence[TurningFunction], *, slack: float = 0.05, max_candidates: int = 8
) -> tuple[npt.NDArray[np.int64], F64Array, F64Array]:
    """:func:`shift_candidates` for pattern pairs (a[k], b[k]) at once: (pair index, shift, offset) arrays."""
    A, B = _stack(a), _stack(b)
    return candidates_from_curves(
        distance_curves(A, B), A.mean(1) - B.mean(1), slack=slack, max_candidates=max_candidates
    )


def candidates_from_curves(
    d: F64Array, offsets: F64Array, *, slack: float = 0.05, max_candidates: int = 8
) -> tuple[npt.NDArray[np.int64], F64Array, F64Array]:
    """:func:`shift_candidates_many` from precomputed D(t) rows ``d`` (K, N) and turn ``offsets`` (K,)."""
    c = curve_candidates(d, slack=slack, max_candidates=max_candidates)
    return c.pair, c.shift, np.asarray(offsets, np.float64)[c.pair]


@dataclass(frozen=True)
class CurveCandidates:
    """Local minima of D(t) rows near each row's best (see :func:`shift_candidates`), ordered by row then
    shift: ``pair`` (C,) the row, ``shift`` and ``distance`` (C,) refined below a bin by a parabola, and
    ``best`` (K,) the position of each row's global minimum (the :func:`curve_minima` values)."""

    pair: npt.NDArray[np.int64]
    shift: F64Array
    distance: F64Array
    best: npt.NDArray[np.int64]


def curve_candidates(d: F64Array, *, slack: float = 0.05, max_candidates: int = 8) -> CurveCandidates:
    """The start-shift candidates of every D(t) row ``d`` (K, N) and its global minimum, in one pass."""
    n = d.shape[1]
    k_rows = len(d)
    arg = d.argmin(axis=1)
    ring = np.empty((k_rows, n + 2))
    ring[:, 1:-1] = d
    ring[:, 0] = d[:, -1]
    ring[:, -1] = d[:, 0]  # each row with its wrap-around neighbours
    before, after = ring[:, :-2], ring[:, 2:]
    is_min = d <= before
    is_min &= d < after
    best = np.minimum.reduce(np.where(is_min, d, np.inf), axis=1)
    is_min &= _v_floor(d, before, after) <= (best + slack + 0.5 * best)[:, None]
    # Keep each pair's global minimum even on a perfectly flat curve.
    rows = np.arange(k_rows)
    is_min[rows, arg] = True
    k, s = is_min.nonzero()
    if len(k) > k_rows and np.bincount(k).max() > max_candidates:
        # At most max_candidates per pair, the lowest first: rank the few minima within each pair.
        by_d = np.lexsort((d[k, s], k))
        rank = np.arange(len(by_d)) - k[by_d].searchsorted(k[by_d])
        keep = np.sort(by_d[rank < max_candidates])
        k, s = k[keep], s[keep]
    # Each minimum and its two neighbours from the wrapped rows: ring[k, s + 1] is d[k, s].
    flat = ring.reshape(-1)
    at = k * (n + 2) + s
    dm = flat[at]
    d0 = flat[at + 1]
    dp = flat[at + 2]
    curv = dm - 2 * d0 + dp
    frac = np.where(curv > 1e-12, 0.5 * (dm - dp) / np.where(curv > 1e-12, curv, 1.0), 0.0)
    np.maximum(frac, -0.5, out=frac)
    np.minimum(frac, 0.5, out=frac)
    dist = np.maximum(d0 - 0.25 * (dm - dp) * frac, 0.0)
    shift = ((s + frac) / n) % 1.0
    shift = np.where(shift >= 1.0, 0.0, shift)
    first = at.searchsorted(rows * (n + 2) + arg)
    return CurveCandidates(k.astype(np.int64), shift, dist, first.astype(np.int64))
