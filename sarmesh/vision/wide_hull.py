"""Polygonalization by wide convex hulls of width ε (the paper's border simplification).

Walking the closed border from its start pixel, a run of consecutive points grows while its convex
hull fits in a strip of width ``eps`` lying along the run's chord, and every point of the run is within
``eps`` of the chord segment; the run's ends become consecutive polygon vertices. So **every border
point lies within eps of the polygon** (the guarantee the tests check), and vertices are border pixels.

Two implementations:

* :func:`polygonize_exact` - the textbook form, one point at a time, the hull's minimal width by
  rotating calipers (pure Python + ``cv2.convexHull``; the reference);
* :func:`polygonize_borders` - the fast default for all borders of a frame at once. ``cv2.approxPolyDP``
  first thins each border to points within ``delta`` of it (lossy by at most ``delta``), then every
  possible run of thinned points is tested in one numpy pass with width ``eps - delta``, so the
  guarantee still holds for the original pixels. Measuring the strip across the chord is at least the
  hull's minimal width, so runs are never wider than the exact method allows (at most slightly shorter).

Each polygon also carries sub-pixel ``refined`` vertices: the intersection of total-least-squares
lines fitted to the border pixels of the two adjacent edges (corners that the greedy walk overshoots
by up to ~eps px are pulled back onto the true corner). Triangulation uses those.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from sarmesh.errors import VisionError
from sarmesh.vision._types import F64Array, I32Array

I64Array = npt.NDArray[np.int64]


@dataclass(frozen=True)
class PolygonalBorder:
    """A border pixel chain (N, 2) and its polygon: vertex indices into it, vertices and refined vertices."""

    border: I32Array
    vertex_index: I64Array
    vertices: F64Array
    refined: F64Array

    @property
    def n_vertices(self) -> int:
        """Number of polygon vertices."""
        return len(self.vertex_index)


def _check_eps(eps: float) -> None:
    if not eps > 0 or not np.isfinite(eps):
        raise VisionError(f"polygon width eps must be a positive number of pixels, got {eps}")


def _hull_width(points: F64Array) -> float:
    """Minimal width of the convex hull of ``points`` (rotating calipers over hull edges)."""
    hull = cv2.convexHull(points.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    if len(hull) < 3:
        return 0.0
    edges = np.roll(hull, -1, axis=0) - hull
    lengths = np.hypot(edges[:, 0], edges[:, 1])
    keep = lengths > 1e-12
    normals = np.stack([-edges[keep, 1], edges[keep, 0]], 1) / lengths[keep, None]
    proj = np.einsum("kc,jc->kj", normals, hull) - np.einsum("kc,kc->k", normals, hull[keep])[:, None]
    return float(np.abs(proj).max(axis=1).min())


def _segment_distance(points: F64Array, a: F64Array, b: F64Array) -> F64Array:
    ab = b - a
    length2 = float(ab @ ab)
    if length2 < 1e-18:
        return np.asarray(np.hypot(*(points - a).T), np.float64)
    t = np.clip((points - a) @ ab / length2, 0.0, 1.0)
    return np.asarray(np.hypot(*(points - a - t[:, None] * ab).T), np.float64)


def polygonize_exact(border: I32Array, eps: float = 4.0) -> PolygonalBorder:
    """Greedy wide-hull polygon of one closed border, exact hull width (slow reference)."""
    _check_eps(eps)
    pts = np.asarray(border, np.float64).reshape(-1, 2)
    n = len(pts)
    if n < 3:
        idx = np.arange(n, dtype=np.int64)
        return PolygonalBorder(np.asarray(border, np.int32).reshape(-1, 2), idx, pts.copy(), pts.copy())
    closed = np.vstack([pts, pts[:1]])
    vertices = [0]
    s = 0
    while s < n:
        e = s + 1
        while e + 1 <= n:
            run = closed[s : e + 2]
            if _hull_width(run) > eps or _segment_distance(run, run[0], run[-1]).max() > eps:
                break
            e += 1
        if e >= n:
            break
        vertices.append(e)
        s = e
    idx = np.asarray(vertices, np.int64)
    return _finish(np.asarray(border, np.int32).reshape(-1, 2), idx, eps)


#: Below this coordinate bound (px) every product of two run coordinates, and their sums and
#: differences, are integers below 2^24: exact in float32 (|cross| <= 2 * 2048² < 2^24).
_F32_EXACT_PX = 2048
#: float32 rounding of cross² + over² (three roundings of 2^-24) stays below this relative error.
_F32_MARGIN = 4e-7

_OUTSIDE: dict[int, npt.NDArray[np.bool_]] = {}


def _outside(max_run: int) -> npt.NDArray[np.bool_]:
    """(W+1, W, 1) mask: run point k lies beyond candidate end w (k > w + 1 in 1-based ends)."""
    got = _OUTSIDE.get(max_run)
    if got is None:
        k = np.arange(max_run + 1)
        got = (k[:, None] > k[None, 1:])[:, :, None]
        _OUTSIDE[max_run] = got
    return got


def _runs(
    px: npt.NDArray[np.floating[Any]],
    py: npt.NDArray[np.floating[Any]],
    offsets: I64Array,
    lengths: I64Array,
    width: float,
    max_run: int,
    which: I64Array | None = None,
) -> I64Array:
    """For every thinned point (x ``px``, y ``py``; or those in ``which``), how many points ahead
    (1..max_run) its run may reach within ``width``.

    Works in chord-scaled units (cross and dot products with the unnormalised chord), so a point is in
    the strip when ``|cross| <= width * L`` and within ``width`` of the chord segment when
    ``cross² + overshoot² <= width² L²``. Arrays are laid out (run point, chord end, start point): numpy
    reduces over a short leading axis many times faster than over a short trailing one. Integer pixel
    coordinates make cross, dot and L² exact in float32 (half the memory traffic of float64); only the
    squared distance is rounded, and it is compared with a margin that can only reject.
    """
    m = len(px)
    contour = np.arange(len(lengths)).repeat(lengths)
    pos = np.arange(m) - offsets[contour]
    if which is not None:
        contour, pos = contour[which], pos[which]
    clen = lengths[contour]
    k = np.arange(max_run + 1)[:, None]
    J = (pos + k) % clen
    J += offsets[contour]
    X, Y = px[J], py[J]  # (W+1, m)
    x = X - X[0]
    y = Y - Y[0]
    cx, cy = x[1:], y[1:]  # chord to each candidate end (W, m)
    L2 = cx * cx + cy * cy
    # Only points 0..w+1 belong to the run ending at candidate w: zero the others (0 is inside anyway).
    outside = _outside(max_run)
    cross = cx[None] * y[:, None]
    cross -= cy[None] * x[:, None]  # perp · L, (W+1, W, m)
    np.copyto(cross, 0.0, where=outside)
    dot = cx[None] * x[:, None]
    dot += cy[None] * y[:, None]  # along · L
    over = dot - L2[None]
    np.maximum(over, -dot, out=over)
    np.maximum(over, 0.0, out=over)  # overshoot · L
    np.copyto(over, 0.0, where=outside)
    thick = (cross.max(axis=0) - cross.min(axis=0)).astype(np.float64)
    cross *= cross
    over *= over
    cross += over
    far2 = cross.max(axis=0).astype(np.float64)
    L2d = L2.astype(np.float64)
    w2L2 = (width * width) * L2d
    margin = 1.0 - _F32_MARGIN if px.dtype == np.float32 else 1.0
    ok = (thick * thick <= w2L2) & (far2 <= (w2L2 * L2d) * margin) & (L2d > 1e-18)
    ok &= k[1:] < clen
    ok[0] = True
    return np.asarray(np.logical_and.accumulate(ok, axis=0).sum(axis=0), np.int64)


@dataclass(frozen=True)
class FlatBorders:
    """All borders of a batch in one array: points (N, 2) int32, per-border ``offsets`` and ``lengths``,
    and optionally ``layers`` (one small int per border: which image it comes from)."""

    points: I32Array
    offsets: I64Array
    lengths: I64Array
    layers: I64Array | None = None

    @staticmethod
    def of(borders: Sequence[I32Array], layers: I64Array | None = None) -> FlatBorders:
        """Concatenate ``borders`` (each (N, 2) or OpenCV's (N, 1, 2) int32)."""
        lengths = np.fromiter((len(b) for b in borders), np.int64, len(borders))
        offsets = np.zeros(len(borders), np.int64)
        lengths[:-1].cumsum(out=offsets[1:])
        points = np.concatenate(borders).reshape(-1, 2)
        return FlatBorders(np.asarray(points, np.int32), offsets, lengths, layers)


@dataclass(frozen=True)
class FlatPolygons:
    """The polygons of a :class:`FlatBorders` batch, concatenated in border order: ``index`` (V,) of each
    vertex into its border, ``owner`` (V,) its border, ``counts`` (B,) vertices per border, pixel
    ``vertices`` (V, 2) and sub-pixel ``refined`` vertices (V, 2)."""

    index: I64Array
    owner: I64Array
    counts: I64Array
    vertices: F64Array
    refined: F64Array


_scratch = threading.local()


def _index_buffer(size: int) -> npt.NDArray[np.int32]:
    """A per-thread flat int32 scratch image of at least ``size`` pixels, reused between frames (never
    cleared: callers read only pixels they have just written)."""
    buf: npt.NDArray[np.int32] | None = getattr(_scratch, "index", None)
    if buf is None or len(buf) < size:
        buf = np.empty(max(size, 2 * 640 * 480), np.int32)
        _scratch.index = buf
    return buf


def _thin_indices(borders: Sequence[I32Array], flat: FlatBorders, delta: float) -> tuple[I64Array, I64Array]:
    """The ``approxPolyDP`` points of every border as (border id, index into the border), sorted by
    border then index, each border's start (index 0) included.

    The thinned points are border pixels; an index image (pixel → its position in the batch) maps
    them back in one gather. A pixel claimed twice (a one-pixel-wide part visited twice, or borders
    of the two images crossing) is ambiguous there; only borders with a thinned point on such a pixel
    walk their chain to keep the visiting order.
    """
    nb = len(borders)
    pts = flat.points
    n = len(pts)
    xs, ys = pts[:, 0], pts[:, 1]
    width = int(xs.max()) + 1
    plane = (int(ys.max()) + 1) * width
    lin = ys.astype(np.intp) * width + xs
    layer_base = None
    size = plane
    if flat.layers is not None:
        # Borders of different images may cross: each image gets its own plane of the index image.
        layer_base = flat.layers * plane
        lin += layer_base.repeat(flat.lengths)
        size = plane * (int(flat.layers.max()) + 1)
    index = _index_buffer(size)
    gidx = np.arange(n, dtype=np.int32)
    index[lin] = gidx
    thin = [cv2.approxPolyDP(b, delta, True) for b in borders]
    tcount = np.fromiter((len(t) for t in thin), np.int64, nb)
    tpts: I32Array = np.asarray(np.concatenate(thin).reshape(-1, 2), np.int32)
    tbid = np.arange(nb, dtype=np.int64).repeat(tcount)
    tlin = tpts[:, 1].astype(np.intp) * width + tpts[:, 0]
    if layer_base is not None:
        tlin += layer_base[tbid]
    local = index[tlin] - flat.offsets[tbid]
    clash = index[lin] != gidx
    if clash.any():
        # Pixels written more than once: mark them, and fix the borders whose thinned points sit there.
        index[lin[clash]] = -1
        hit = index[tlin] == -1
        for t in hit.nonzero()[0].tolist():
            k = int(tbid[t])
            off, ln = int(flat.offsets[k]), int(flat.lengths[k])
            chain = pts[off : off + ln]
            occ = np.nonzero((chain[:, 0] == tpts[t, 0]) & (chain[:, 1] == tpts[t, 1]))[0]
            if len(occ) == 1:
                local[t] = occ[0]  # claimed by another border too (the two images' borders cross)
            else:
                _walk_chain(chain, tpts, tbid == k, local)  # visited twice: keep the visiting order
    stride = int(flat.lengths.max()) + 1
    keys = np.concatenate([tbid * stride + local, np.arange(nb, dtype=np.int64) * stride])
    keys.sort()
    first = np.empty(len(keys), np.bool_)
    first[0] = True
    np.not_equal(keys[1:], keys[:-1], out=first[1:])
    keys = keys[first]
    return keys // stride, keys % stride


def _walk_chain(chain: I32Array, tpts: I32Array, sel: npt.NDArray[np.bool_], local: I64Array) -> None:
    """Set ``local[sel]`` to the positions of the thinned points ``tpts[sel]`` along ``chain``, in order."""
    span = int(chain.max()) + 2
    keys = (chain[:, 1].astype(np.int64) * span + chain[:, 0]).tolist()
    rows = sel.nonzero()[0]
    found, j, ln = [], 0, len(keys)
    for key in (tpts[rows, 1].astype(np.int64) * span + tpts[rows, 0]).tolist():
        while keys[j] != key:
            j = (j + 1) % ln
        found.append(j)
    local[rows] = found


def polygonize_borders(
    borders: Sequence[I32Array],
    eps: float = 4.0,
    *,
    delta: float = 0.7,
    max_run: int = 10,
    layers: Sequence[int] | None = None,
) -> list[PolygonalBorder]:
    """Wide-hull polygons of width ``eps`` (px) for every border of a frame, vectorised over all of them.

    ``layers`` (one small int per border) says which image each border comes from when borders of
    several images are batched; it only speeds up finding the thinned points on the borders.
    """
    return polygonize_borders_flat(borders, eps, delta=delta, max_run=max_run, layers=layers)[0]


def polygonize_borders_flat(
    borders: Sequence[I32Array],
    eps: float = 4.0,
    *,
    delta: float = 0.7,
    max_run: int = 10,
    layers: Sequence[int] | None = None,
) -> tuple[list[PolygonalBorder], F64Array, I64Array]:
    """:func:`polygonize_borders`, plus all refined vertices concatenated (V, 2) and the count per polygon."""
    _check_eps(eps)
    if not borders:
        return [], np.zeros((0, 2)), np.zeros(0, np.int64)
    borders = [np.asarray(b, np.int32).reshape(-1, 2) for b in borders]
    layer_ids = None
    if layers is not None:
        layer_ids = np.asarray(layers, np.int64).reshape(-1)
        if len(layer_ids) != len(borders) or layer_ids.min() < 0:
            raise VisionError("layers must give one non-negative int per border")
    fp = polygonize_flat(FlatBorders.of(borders, layer_ids), borders, eps, delta=delta, max_run=max_run)
    out = []
    s = 0
    for b, e in zip(borders, fp.counts.cumsum().tolist(), strict=True):
        out.append(PolygonalBorder(b, fp.index[s:e], fp.vertices[s:e], fp.refined[s:e]))
        s = e
    return out, fp.refined, fp.counts


def polygonize_flat(
    flat: FlatBorders, borders: Sequence[I32Array], eps: float = 4.0, *, delta: float = 0.7, max_run: int = 10
) -> FlatPolygons:
    """Wide-hull polygons of every border of ``flat`` (``borders`` are the same chains, one array each,
    for OpenCV), as flat arrays: the allocation-light form the stereo pipeline carries along."""
    _check_eps(eps)
    if not 0 < delta < eps:
        raise VisionError(f"thinning tolerance delta must be in (0, eps), got {delta}")
    nb = len(borders)
    if nb == 0:
        e64 = np.zeros(0, np.int64)
        return FlatPolygons(e64, e64.copy(), e64.copy(), np.zeros((0, 2)), np.zeros((0, 2)))
    tb, tl = _thin_indices(borders, flat, delta)
    lengths = np.bincount(tb, minlength=nb)
    offsets = np.zeros(nb, np.int64)
    lengths[:-1].cumsum(out=offsets[1:])
    thinned = flat.points[flat.offsets[tb] + tl]
    exact32 = int(np.abs(thinned).max()) < _F32_EXACT_PX
    ft = np.float32 if exact32 else np.float64
    px, py = thinned[:, 0].astype(ft), thinned[:, 1].astype(ft)
    # Runs rarely span more than a few thinned points: test short runs for all points, and the full
    # length only for the points whose short test saturated (the same answer, far smaller arrays).
    short = min(max_run, 6)
    reach_arr = _runs(px, py, offsets, lengths, eps - delta, short)
    if max_run > short:
        sat = (reach_arr == short).nonzero()[0]
        if len(sat):
            reach_arr[sat] = _runs(px, py, offsets, lengths, eps - delta, max_run, sat)
    reach = reach_arr.tolist()
    chosen: list[int] = []
    counts: list[int] = []
    take = chosen.append
    for off, end in zip(offsets.tolist(), (offsets + lengths).tolist(), strict=True):
        s = off
        while s < end:
            take(s)
            s += reach[s]
        counts.append(len(chosen))
    vidx = tl[chosen]
    owner = tb[chosen]
    nv = np.asarray(counts, np.int64)
    nv[1:] -= nv[:-1].copy()
    vertices = flat.points[flat.offsets[owner] + vidx].astype(np.float64)
    refined = _refine_flat(flat, vidx, owner, nv, eps, vertices)
    return FlatPolygons(vidx, owner, nv, vertices, refined)


def polygonize(border: I32Array, eps: float = 4.0) -> PolygonalBorder:
    """Wide-hull polygon of one border (the fast path)."""
    return polygonize_borders([border], eps)[0]


def _finish(border: I32Array, idx: I64Array, eps: float) -> PolygonalBorder:
    vertices = border[idx].astype(np.float64)
    return PolygonalBorder(border, idx, vertices, refine_vertices_many([border], [idx], eps)[0])


def refine_vertices_many(borders: Sequence[I32Array], indices: Sequence[I64Array], eps: float) -> list[F64Array]:
    """Sub-pixel corners: intersections of lines fitted to the middle of each edge's border pixels.

    Vectorised over every vertex of every border. A vertex keeps its pixel position when an adjacent
    edge is too short to fit, the two lines are nearly parallel (< 15 deg), or the intersection lands
    more than ``2 eps`` away.
    """
    borders = [np.asarray(b, np.int32).reshape(-1, 2) for b in borders]
    nv = np.fromiter((len(i) for i in indices), np.int64, len(indices))
    idx = np.concatenate(indices).astype(np.int64)
    owner = np.repeat(np.arange(len(borders)), nv)
    refined = _refine_flat(FlatBorders.of(borders), idx, owner, nv, eps)
    return np.split(refined, nv.cumsum()[:-1])


def _refine_flat(
    flat: FlatBorders, idx: I64Array, owner: I64Array, nv: I64Array, eps: float, vertices: F64Array | None = None
) -> F64Array:
    """:func:`refine_vertices_many` on flat arrays: vertex ``idx`` (into its border) of border ``owner``,
    ``nv`` vertices per border, grouped by border in order (``vertices``: their pixels, if known).
    Returns refined vertices (V, 2)."""
    # Per-pixel x, y, x², xy, y² (a zero column last, so a run may end at the very end): each edge's
    # line fit needs their sums over a run of border pixels, all taken by one np.add.reduceat along
    # contiguous rows (reducing along the long axis: many times faster than over rows of five).
    n_pts = len(flat.points)
    f = np.empty((5, n_pts + 1))
    f[:, -1] = 0.0
    x, y = f[0, :-1], f[1, :-1]
    x[...] = flat.points[:, 0]
    y[...] = flat.points[:, 1]
    np.multiply(x, x, out=f[2, :-1])
    np.multiply(x, y, out=f[3, :-1])
    np.multiply(y, y, out=f[4, :-1])
    voff = np.zeros(len(nv), np.int64)
    nv[:-1].cumsum(out=voff[1:])
    vo = voff[owner]
    nvo = nv[owner]
    local = np.arange(len(idx)) - vo
    nxt = vo + (local + 1) % nvo
    prv = vo + (local - 1) % nvo
    n = flat.lengths[owner]
    boff = flat.offsets[owner]
    start = idx
    end = idx[nxt]
    end = np.where(end <= start, end + n, end)
    trim = np.maximum(1, (end - start) // 5)
    a, b = start + trim, end - trim + 1
    cnt = b - a
    fit_ok = (cnt >= 4) & (nvo >= 3)
    b = np.maximum(a, b)
    # Runs are local [a, b) with b <= 2n: shift those lying past the end back, split the ones that wrap
    # into [a, n) + [0, b - n). reduceat sums [i0, i1), [i1, i2), ...: the odd results are discarded.
    past = a >= n
    a = np.where(past, a - n, a)
    b = np.where(past, b - n, b)
    wrap = b > n
    cuts = np.empty((len(a), 4), np.int64)
    cuts[:, 0] = boff + a
    cuts[:, 1] = boff + np.minimum(b, n)
    cuts[:, 2] = boff
    cuts[:, 3] = boff + np.where(wrap, b - n, 0)
    sums = np.add.reduceat(f, cuts.reshape(-1), axis=1).reshape(5, -1, 4)
    s = sums[:, :, 0] + np.where(wrap, sums[:, :, 2], 0.0)
    s /= np.where(fit_ok, cnt, 1)
    mx, my = s[0], s[1]
    sxx, sxy, syy = s[2], s[3], s[4]
    angle = 0.5 * np.arctan2(2 * (sxy - mx * my), (sxx - mx * mx) - (syy - my * my))
    dx, dy = np.cos(angle), np.sin(angle)
    # Edge k runs from vertex k to k+1; vertex k is where edge k-1 meets edge k.
    pdx, pdy, pmx, pmy = dx[prv], dy[prv], mx[prv], my[prv]
    det = dx * pdy - pdx * dy
    det_safe = np.where(np.abs(det) > 1e-9, det, 1.0)
    t = ((my - pmy) * dx - (mx - pmx) * dy) / det_safe
    ix, iy = pmx + t * pdx, pmy + t * pdy
    gidx = np.asarray(flat.points[boff + idx], np.float64) if vertices is None else vertices.copy()
    good = fit_ok & fit_ok[prv] & (np.abs(det) > np.sin(np.deg2rad(15.0)))
    good &= (ix - gidx[:, 0]) ** 2 + (iy - gidx[:, 1]) ** 2 <= 4 * eps * eps
    refined: F64Array = gidx
    refined[good, 0] = ix[good]
    refined[good, 1] = iy[good]
    return refined


def max_border_distance(poly: PolygonalBorder) -> float:
    """Largest distance (px) from any border pixel to the closed polygon through ``poly.vertices``."""
    pts = poly.border.astype(np.float64)
    v = poly.vertices
    if len(v) == 1:
        return float(np.hypot(*(pts - v[0]).T).max())
    a, b = v, np.roll(v, -1, axis=0)
    ab = b - a
    l2 = np.maximum((ab**2).sum(1), 1e-18)
    t = np.clip(((pts[:, None, :] - a[None]) * ab[None]).sum(2) / l2[None], 0.0, 1.0)
    d = np.hypot(*(pts[:, None, :] - a[None] - t[..., None] * ab[None]).transpose(2, 0, 1))
    return float(d.min(axis=1).max())
