"""Simple-polygon tests: signed area, self-intersection of a ring, ring-inside-ring.

Rings are sequences of ``(x, y)`` vertices, open (the first vertex is not repeated at the end).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

Ring = Sequence[tuple[float, float]]


def signed_area(ring: Ring) -> float:
    """Shoelace area of ``ring`` in its units squared; positive when counter-clockwise."""
    pts = np.asarray(ring, dtype=np.float64)
    x, y = pts[:, 0], pts[:, 1]
    return float(0.5 * (np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _orient(
    a: npt.NDArray[np.float64], b: npt.NDArray[np.float64], c: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    return np.asarray(
        (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])
    )


def _segments_cross(
    p1: npt.NDArray[np.float64],
    p2: npt.NDArray[np.float64],
    q1: npt.NDArray[np.float64],
    q2: npt.NDArray[np.float64],
) -> npt.NDArray[np.bool_]:
    """Element-wise: does segment p1p2 touch segment q1q2 (proper crossing, touching or overlap)?"""
    d1 = _orient(q1, q2, p1)
    d2 = _orient(q1, q2, p2)
    d3 = _orient(p1, p2, q1)
    d4 = _orient(p1, p2, q2)
    proper = (d1 * d2 < 0) & (d3 * d4 < 0)

    def on_seg(
        a: npt.NDArray[np.float64], b: npt.NDArray[np.float64], c: npt.NDArray[np.float64]
    ) -> npt.NDArray[np.bool_]:
        return np.asarray(
            (np.minimum(a[..., 0], b[..., 0]) <= c[..., 0])
            & (c[..., 0] <= np.maximum(a[..., 0], b[..., 0]))
            & (np.minimum(a[..., 1], b[..., 1]) <= c[..., 1])
            & (c[..., 1] <= np.maximum(a[..., 1], b[..., 1]))
        )

    touch = (
        ((d1 == 0) & on_seg(q1, q2, p1))
        | ((d2 == 0) & on_seg(q1, q2, p2))
        | ((d3 == 0) & on_seg(p1, p2, q1))
        | ((d4 == 0) & on_seg(p1, p2, q2))
    )
    return np.asarray(proper | touch)


def self_intersection(ring: Ring) -> tuple[int, int] | None:
    """Indices ``(i, j)`` of two non-adjacent edges of ``ring`` that touch, or None if the ring is simple.

    Edge ``i`` runs from vertex ``i`` to vertex ``i+1`` (wrapping). Repeated consecutive vertices count as
    a defect too (edge ``i`` of zero length is reported as ``(i, i)``). O(n²) in the number of vertices.
    """
    pts = np.asarray(ring, dtype=np.float64)
    n = len(pts)
    a = pts
    b = np.roll(pts, -1, axis=0)
    zero = np.nonzero(np.all(a == b, axis=1))[0]
    if len(zero):
        return (int(zero[0]), int(zero[0]))
    if n < 4:
        return None
    i, j = np.triu_indices(n, k=2)
    keep = ~((i == 0) & (j == n - 1))  # first and last edges share vertex 0
    i, j = i[keep], j[keep]
    hit = _segments_cross(a[i], b[i], a[j], b[j])
    if np.any(hit):
        k = int(np.argmax(hit))
        return (int(i[k]), int(j[k]))
    return None


def rings_cross(ring_a: Ring, ring_b: Ring) -> bool:
    """Whether any edge of ``ring_a`` touches any edge of ``ring_b``."""
    a = np.asarray(ring_a, dtype=np.float64)
    b = np.asarray(ring_b, dtype=np.float64)
    a1, a2 = a[:, None, :], np.roll(a, -1, axis=0)[:, None, :]
    b1, b2 = b[None, :, :], np.roll(b, -1, axis=0)[None, :, :]
    a1, a2, b1, b2 = np.broadcast_arrays(a1, a2, b1, b2)
    return bool(np.any(_segments_cross(a1, a2, b1, b2)))


def point_in_ring(x: npt.NDArray[np.float64], y: npt.NDArray[np.float64], ring: Ring) -> npt.NDArray[np.bool_]:
    """Even-odd point-in-polygon test of the points ``(x, y)`` (any shape) against ``ring``."""
    pts = np.asarray(ring, dtype=np.float64)
    inside = np.zeros(np.broadcast(x, y).shape, dtype=bool)
    x0s, y0s = pts[:, 0], pts[:, 1]
    x1s, y1s = np.roll(x0s, -1), np.roll(y0s, -1)
    for x0, y0, x1, y1 in zip(x0s, y0s, x1s, y1s, strict=True):
        if y0 == y1:
            continue
        crosses = (y0 > y) != (y1 > y)
        x_at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < x_at)
    return inside
