"""Outline a set of grid cells as polygons: exterior rings counter-clockwise, holes clockwise.

Boundary edges of the cell set are chained into rings with the set on the left; where two cells touch
only at a corner the walk turns left, so such cells give separate rings meeting at one point (valid
simple-feature polygons). Vertices are grid vertices ``(row, col)``; collinear ones are dropped.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from sarmesh.ncc.polygon_validity import point_in_ring, signed_area

Vertex = tuple[int, int]
Polygon = tuple[list[Vertex], list[list[Vertex]]]


def outline(mask: npt.NDArray[np.bool_]) -> list[Polygon]:
    """Polygons ``(exterior, holes)`` in grid-vertex coordinates covering exactly the True cells."""
    h, w = mask.shape
    m = np.zeros((h + 2, w + 2), dtype=bool)
    m[1:-1, 1:-1] = mask
    out_edges: dict[Vertex, list[Vertex]] = {}

    def add(a: Vertex, b: Vertex) -> None:
        out_edges.setdefault(a, []).append(b)

    rr, cc = np.nonzero(mask)
    for r, c in zip(rr.tolist(), cc.tolist(), strict=True):
        if not m[r, c + 1]:  # south neighbour empty: bottom edge west→east
            add((r, c), (r, c + 1))
        if not m[r + 1, c + 2]:  # east
            add((r, c + 1), (r + 1, c + 1))
        if not m[r + 2, c + 1]:  # north
            add((r + 1, c + 1), (r + 1, c))
        if not m[r + 1, c]:  # west
            add((r + 1, c), (r, c))
    rings: list[list[Vertex]] = []
    while out_edges:
        start = next(iter(out_edges))
        ring = [start]
        prev = start
        cur = out_edges[start].pop()
        if not out_edges[start]:
            del out_edges[start]
        while cur != start:
            ring.append(cur)
            options = out_edges[cur]
            d = (cur[0] - prev[0], cur[1] - prev[1])
            left = (cur[0] + d[1], cur[1] - d[0])
            nxt = left if left in options else options[0]
            options.remove(nxt)
            if not options:
                del out_edges[cur]
            prev, cur = cur, nxt
        rings.append(_simplify(ring))
    outers = [r for r in rings if _area(r) > 0]
    holes = [r for r in rings if _area(r) < 0]
    polys: list[Polygon] = [(r, []) for r in outers]
    for hole in holes:
        # A cell just inside the hole's boundary (left of its first edge) lies in the cell set.
        (r0, c0), (r1, c1) = hole[0], hole[1]
        d = (np.sign(r1 - r0), np.sign(c1 - c0))
        px = c0 + 0.5 * d[1] - 0.5 * d[0]
        py = r0 + 0.5 * d[0] + 0.5 * d[1]
        best, best_area = -1, np.inf
        for i, (ext, _) in enumerate(polys):
            ring_xy = [(float(c), float(r)) for r, c in ext]
            if bool(point_in_ring(np.array(px), np.array(py), ring_xy)) and _area(ext) < best_area:
                best, best_area = i, _area(ext)
        if best >= 0:
            polys[best][1].append(hole)
    return polys


def _area(ring: list[Vertex]) -> float:
    return signed_area([(float(c), float(r)) for r, c in ring])


def _simplify(ring: list[Vertex]) -> list[Vertex]:
    n = len(ring)
    out = []
    for i in range(n):
        a, b, c = ring[i - 1], ring[i], ring[(i + 1) % n]
        if (b[0] - a[0]) * (c[1] - b[1]) != (b[1] - a[1]) * (c[0] - b[0]):
            out.append(b)
    return out
