"""Voronoi seeds for robots that start crowded together: spread on a ring around the crowd, none inside it.

An additively weighted Voronoi split (:mod:`region_split`) cannot balance seeds that sit close together:
once two offsets differ by about the seeds' distance, the whole region behind one seed flips to the
other at once (every cell reached through a seed ties), and a seed boxed in by its neighbours (the robot
in the corner of a cluster) gets only what it can eat out of theirs, which pushes their regions away
from where the robots stand (long transits). Here robots whose starts are closer than ``spacing`` form a
crowd; its seeds are drawn by farthest-point sampling from the cells about ``R`` steps (octile, through
the mask) from the crowd's centre, with ``R`` large enough for the crowd to fit around the ring at that
spacing. Every seed then has a wedge of its own, the wedges meet near the crowd, so each robot's region
starts close to where it stands. Robots that start apart keep their own cell as seed.

Units: cells of whichever grid the caller passes (cells, or 2×2 blocks).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from sarmesh.ncc.geodesic_distance import distances_from
from sarmesh.ncc.grid_geometry import Cell

_RING_HALF_WIDTH = 0.75  # steps either side of R that count as on the ring
_MAX_GROWTH = 2.0  # most the ring radius grows, in multiples of the spacing
_MAX_PERMUTED = 6  # crowds up to this size try every seed-to-robot assignment


def crowds(starts: Sequence[Cell], spacing: float) -> list[list[int]]:
    """Robot indices grouped by chains of starts closer than ``spacing`` (Euclidean), in first-index order."""
    k = len(starts)
    parent = list(range(k))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i, j in itertools.combinations(range(k), 2):
        if math.dist(starts[i], starts[j]) < spacing:
            parent[find(j)] = find(i)
    groups: dict[int, list[int]] = {}
    for i in range(k):
        groups.setdefault(find(i), []).append(i)
    return list(groups.values())


def ring_seeds(starts: Sequence[Cell], masks: Sequence[npt.NDArray[np.bool_]], spacing: float) -> list[Cell | None]:
    """A seed per robot: its start if it starts apart from the others, else a cell on its crowd's ring.

    ``masks[i]`` is robot i's traversable grid; a crowd whose members' masks differ, or whose ring has fewer
    cells than members, gets None for every member (the caller falls back to its own spreading).
    """
    out: list[Cell | None] = [None] * len(starts)
    for group in crowds(starts, spacing):
        if len(group) == 1:
            out[group[0]] = starts[group[0]]
            continue
        mask = masks[group[0]]
        if any(masks[i] is not mask and not np.array_equal(masks[i], mask) for i in group[1:]):
            continue
        picked = _ring(starts, group, mask, spacing)
        if picked is None:
            continue
        for i, cell in zip(group, _assign(starts, group, picked), strict=True):
            out[i] = cell
    return out


def _ring(starts: Sequence[Cell], group: list[int], mask: npt.NDArray[np.bool_], spacing: float) -> list[Cell] | None:
    """``len(group)`` cells about R steps from the crowd's centre, spread by farthest-point sampling; R grows
    (up to ``_MAX_GROWTH`` × spacing) until the samples are ``spacing`` apart (obstacles can cut the ring short)."""
    m = len(group)
    cy = sum(starts[i][0] for i in group) / m
    cx = sum(starts[i][1] for i in group) / m
    centre = min((starts[i] for i in group), key=lambda s: math.dist(s, (cy, cx)))
    if not mask[centre]:
        return None
    # A quarter circle (a crowd in a corner) must still hold the crowd at this spacing.
    radius = max(spacing, 2.0 * (m - 1) * spacing / math.pi)
    h, w = mask.shape
    reach = math.ceil(radius + _MAX_GROWTH * spacing + 2)
    r0, r1 = max(0, centre[0] - reach), min(h, centre[0] + reach + 1)
    c0, c1 = max(0, centre[1] - reach), min(w, centre[1] + reach + 1)
    d = distances_from(mask[r0:r1, c0:c1], [(centre[0] - r0, centre[1] - c0)])[0]
    best: tuple[float, list[Cell]] | None = None
    for grow in range(math.ceil(_MAX_GROWTH * spacing) + 1):
        rr, cc = np.nonzero(np.abs(d - (radius + grow)) <= _RING_HALF_WIDTH)
        if len(rr) < m:
            continue
        pts = np.stack([rr + r0, cc + c0], axis=1).astype(np.float64)
        # From the ring cell farthest from the ring's mean (an end of the arc, if it is one), then spread.
        first = int(np.argmax(((pts - pts.mean(axis=0)) ** 2).sum(axis=1)))
        chosen = [first]
        gap = np.sqrt(((pts - pts[first]) ** 2).sum(axis=1))
        least = math.inf
        while len(chosen) < m:
            nxt = int(np.argmax(gap))
            least = min(least, float(gap[nxt]))
            chosen.append(nxt)
            gap = np.minimum(gap, np.sqrt(((pts - pts[nxt]) ** 2).sum(axis=1)))
        cells = [(int(pts[j, 0]), int(pts[j, 1])) for j in chosen]
        if best is None or least > best[0]:
            best = (least, cells)
        if least >= spacing:
            break
    return None if best is None else best[1]


def _assign(starts: Sequence[Cell], group: list[int], cells: list[Cell]) -> list[Cell]:
    """``cells`` reordered to ``group``: the assignment with the shortest longest (then total) start distance."""
    if len(group) <= _MAX_PERMUTED:
        best = min(
            itertools.permutations(cells),
            key=lambda p: (
                max(math.dist(starts[i], c) for i, c in zip(group, p, strict=True)),
                sum(math.dist(starts[i], c) for i, c in zip(group, p, strict=True)),
            ),
        )
        return list(best)
    left = list(cells)
    out = []
    for i in group:
        c = min(left, key=lambda q: math.dist(starts[i], q))
        left.remove(c)
        out.append(c)
    return out
