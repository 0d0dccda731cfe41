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

from collections.abc import Sequence
from dataclasses import dataclass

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


def _runs(
    points: F64Array, offsets: I64Array, lengths: I64Array, width: float, max_run: int, which: I64Array | None = None
) -> I64Array:
    """For every thinned point (or those in ``which``), how many points ahead (1..max_run) its run may
    reach within ``width``."""
    m = len(points)
    contour = np.repeat(np.arange(len(lengths)), lengths)
    pos = np.arange(m) - offsets[contour]
    if which is not None:
        contour, pos = contour[which], pos[which]
    clen = lengths[contour]
    k = np.arange(max_run + 1)
    J = offsets[contour][:, None] + (pos[:, None] + k[None, :]) % clen[:, None]
    P = points[J]  # (m, W+1, 2)
    rel = P - P[:, :1, :]
    chord = rel[:, 1:, :]  # (m, W, 2): chord to each candidate end
    length = np.hypot(chord[..., 0], chord[..., 1])
    safe = np.where(length > 1e-9, length, 1.0)
    ux, uy = chord[..., 0] / safe, chord[..., 1] / safe
    # perp[s, w, k]: signed distance of point k of the run to chord w; along: position on the chord.
    perp = ux[:, :, None] * rel[:, None, :, 1] - uy[:, :, None] * rel[:, None, :, 0]
    along = ux[:, :, None] * rel[:, None, :, 0] + uy[:, :, None] * rel[:, None, :, 1]
    inside = k[None, None, :] <= (k[1:])[None, :, None]
    perp = np.where(inside, perp, 0.0)
    over = np.where(inside, np.maximum(np.maximum(-along, along - length[:, :, None]), 0.0), 0.0)
    thick = perp.max(axis=2) - perp.min(axis=2)
    far2 = (perp * perp + over * over).max(axis=2)
    ok = (thick <= width) & (far2 <= width * width) & (length > 1e-9)
    ok &= k[None, 1:] < clen[:, None]
    ok[:, 0] = True
    return np.asarray(np.logical_and.accumulate(ok, axis=1).sum(axis=1), np.int64)


def _thin_indices(borders: Sequence[I32Array], delta: float) -> list[I64Array]:
    """Per border, ascending indices of its ``approxPolyDP`` points (always including the start, 0)."""
    lengths = np.array([len(b) for b in borders], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    allpts = np.concatenate(borders).astype(np.int64)
    span = int(allpts.max()) + 2
    bid = np.repeat(np.arange(len(borders)), lengths)
    keys = (bid * span + allpts[:, 1]) * span + allpts[:, 0]
    thin = [cv2.approxPolyDP(b.reshape(-1, 1, 2), delta, True).reshape(-1, 2) for b in borders]
    tbid = np.repeat(np.arange(len(borders)), [len(t) for t in thin])
    tpts = np.concatenate(thin).astype(np.int64)
    tkeys = (tbid * span + tpts[:, 1]) * span + tpts[:, 0]
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    glob = order[np.minimum(np.searchsorted(sk, tkeys), len(sk) - 1)]
    local = glob - offsets[tbid]
    dup = sk[1:] == sk[:-1]
    if dup.any():
        # A pixel visited twice (a one-pixel-wide part): walk those chains to keep the visiting order.
        for k in np.unique(bid[order[1:][dup]]).tolist():
            chain = keys[offsets[k] : offsets[k] + lengths[k]]
            found, j = [], 0
            for key in tkeys[tbid == k].tolist():
                while chain[j] != key:
                    j = (j + 1) % len(chain)
                found.append(j)
            local[tbid == k] = found
    combined = np.unique(
        np.concatenate([tbid * (lengths.max() + 1) + local, np.arange(len(borders)) * (lengths.max() + 1)])
    )
    cb = combined // (lengths.max() + 1)
    cl = combined % (lengths.max() + 1)
    cuts = np.searchsorted(cb, np.arange(1, len(borders)))
    return [np.asarray(p, np.int64) for p in np.split(cl, cuts)]


def polygonize_borders(
    borders: Sequence[I32Array], eps: float = 4.0, *, delta: float = 0.7, max_run: int = 10
) -> list[PolygonalBorder]:
    """Wide-hull polygons of width ``eps`` (px) for every border of a frame, vectorised over all of them."""
    _check_eps(eps)
    if not 0 < delta < eps:
        raise VisionError(f"thinning tolerance delta must be in (0, eps), got {delta}")
    if not borders:
        return []
    borders = [np.asarray(b, np.int32).reshape(-1, 2) for b in borders]
    thin_idx = _thin_indices(borders, delta)
    lengths = np.array([len(t) for t in thin_idx], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    points = np.concatenate([b[t] for b, t in zip(borders, thin_idx, strict=True)]).astype(np.float64)
    # Runs rarely span more than a few thinned points: test short runs for all points, and the full
    # length only for the points whose short test saturated (the same answer, far smaller arrays).
    short = min(max_run, 6)
    reach_arr = _runs(points, offsets, lengths, eps - delta, short)
    if max_run > short:
        sat = np.nonzero(reach_arr == short)[0]
        if len(sat):
            reach_arr[sat] = _runs(points, offsets, lengths, eps - delta, max_run, sat)
    reach = reach_arr.tolist()
    chosen_idx = []
    for t, off, n in zip(thin_idx, offsets.tolist(), lengths.tolist(), strict=True):
        chosen = [0]
        s = 0
        while True:
            s += reach[off + s]
            if s >= n:
                break
            chosen.append(s)
        chosen_idx.append(t[chosen])
    refined = refine_vertices_many(borders, chosen_idx, eps)
    return [
        PolygonalBorder(b, i, b[i].astype(np.float64), r) for b, i, r in zip(borders, chosen_idx, refined, strict=True)
    ]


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
    nb = np.array([len(b) for b in borders], np.int64)
    nv = np.array([len(i) for i in indices], np.int64)
    # Each border twice in a row, so an edge that wraps past the start is one contiguous run.
    doubled = np.concatenate([x for b in borders for x in (b, b)]).astype(np.float64)
    doff = np.concatenate([[0], np.cumsum(2 * nb)[:-1]])
    # Prefix sums of x, y, x², xy, y² in one pass: any run's line fit is then a difference of two rows.
    c = np.empty((len(doubled) + 1, 5))
    c[0] = 0.0
    c[1:, :2] = doubled
    np.multiply(doubled[:, :1], doubled, out=c[1:, 2:4])
    np.multiply(doubled[:, 1], doubled[:, 1], out=c[1:, 4])
    np.cumsum(c, axis=0, out=c)
    owner = np.repeat(np.arange(len(borders)), nv)
    voff = np.concatenate([[0], np.cumsum(nv)[:-1]])
    idx = np.concatenate(indices).astype(np.int64)
    local = np.arange(len(idx)) - voff[owner]
    nxt = voff[owner] + (local + 1) % nv[owner]
    prv = voff[owner] + (local - 1) % nv[owner]
    n = nb[owner]
    start = idx
    end = idx[nxt]
    end = np.where(end <= start, end + n, end)
    span = end - start
    trim = np.maximum(1, span // 5)
    a, b = doff[owner] + start + trim, doff[owner] + end - trim + 1
    cnt = (b - a).astype(np.float64)
    fit_ok = (cnt >= 4) & (nv[owner] >= 3)
    s = (c[np.maximum(b, a)] - c[a]) / np.where(fit_ok, cnt, 1.0)[:, None]
    mx, my = s[:, 0], s[:, 1]
    angle = 0.5 * np.arctan2(2 * (s[:, 3] - mx * my), (s[:, 2] - mx * mx) - (s[:, 4] - my * my))
    dx, dy = np.cos(angle), np.sin(angle)
    # Edge k runs from vertex k to k+1; vertex k is where edge k-1 meets edge k.
    pdx, pdy, pmx, pmy = dx[prv], dy[prv], mx[prv], my[prv]
    det = dx * pdy - pdx * dy
    det_safe = np.where(np.abs(det) > 1e-9, det, 1.0)
    t = ((my - pmy) * dx - (mx - pmx) * dy) / det_safe
    ix, iy = pmx + t * pdx, pmy + t * pdy
    gidx = np.concatenate([np.asarray(b, np.float64)[i] for b, i in zip(borders, indices, strict=True)])
    good = fit_ok & fit_ok[prv] & (np.abs(det) > np.sin(np.deg2rad(15.0)))
    good &= np.hypot(ix - gidx[:, 0], iy - gidx[:, 1]) <= 2 * eps
    refined = gidx.copy()
    refined[good, 0] = ix[good]
    refined[good, 1] = iy[good]
    return np.split(refined, np.cumsum(nv)[:-1])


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
