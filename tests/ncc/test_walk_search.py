"""Walk shortening (2-opt / Or-opt / iterated local search on the visiting order) and tree partitions."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import ndimage

from sarmesh.ncc.cover_walk import cover_walk
from sarmesh.ncc.geodesic_distance import step_distances
from sarmesh.ncc.grid_geometry import Cell
from sarmesh.ncc.orphan_proximity_split import split_orphans_by_proximity
from sarmesh.ncc.path_cover_walk import grid_neighbours
from sarmesh.ncc.remaining_split import split_remaining
from sarmesh.ncc.tree_partition import tree_partition
from sarmesh.ncc.walk_tour_search import shorten_walk
from tests.ncc import maps

FOUR = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)


def assert_walk(path: list[Cell] | tuple[Cell, ...], start: Cell, region: np.ndarray, trav: np.ndarray) -> None:
    assert path[0] == start
    for a, b in itertools.pairwise(path):
        assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1, f"jump {a}->{b}"
        assert trav[b]
    seen = set(path)
    missing = [c for c in map(tuple, np.argwhere(region).tolist()) if c not in seen]
    assert not missing, f"{len(missing)} region cells not visited"


def as_cell(rc: np.ndarray) -> Cell:
    return (int(rc[0]), int(rc[1]))


def first_cell(mask: np.ndarray) -> Cell:
    return as_cell(np.argwhere(mask)[0])


def largest_piece(free: np.ndarray) -> np.ndarray:
    labels, _ = ndimage.label(free, structure=FOUR)
    counts = np.bincount(labels.ravel())
    counts[0] = 0
    return np.asarray(labels == counts.argmax())


def raster_walk(h: int, w: int) -> list[Cell]:
    """Every row left to right, walking back along the row below between rows: many revisits."""
    out: list[Cell] = []
    for r in range(h):
        if r:
            out.extend((r - 1, c) for c in range(w - 2, -1, -1))
        out.extend((r, c) for c in range(w))
    return out


def test_raster_order_becomes_a_revisit_free_sweep() -> None:
    free = np.ones((6, 7), dtype=bool)
    walk = raster_walk(6, 7)
    out = shorten_walk(walk, free, free, grid_neighbours(free))
    assert_walk(out, (0, 0), free, free)
    assert len(out) == 42 < len(walk)


@pytest.mark.parametrize("seed", range(4))
def test_shortened_walks_are_valid_and_shorter_on_single_cell_obstacles(seed: int) -> None:
    trav = maps.salt(30, 0.17, seed) == 0
    region = largest_piece(trav)
    start = first_cell(region)
    nbrs = grid_neighbours(trav)
    walk = cover_walk(region, trav, start, nbrs)
    out = shorten_walk(walk, region, trav, nbrs)
    assert_walk(out, start, region, trav)
    assert len(out) < len(walk)


@pytest.mark.parametrize("seed", range(3))
def test_pinned_end_is_kept(seed: int) -> None:
    trav = maps.salt(24, 0.15, seed) == 0
    region = largest_piece(trav)
    cells = np.argwhere(region)
    start, end = as_cell(cells[0]), as_cell(cells[-1])
    nbrs = grid_neighbours(trav)
    walk = cover_walk(region, trav, start, nbrs)
    # Walk on to `end` by single steps along a BFS path so the input ends there.
    dist = step_distances(trav, [end])[0]
    cur = walk[-1]
    while cur != end:
        r, c = cur
        cur = min(
            ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)),
            key=lambda rc: dist[rc] if 0 <= rc[0] < 24 and 0 <= rc[1] < 24 else np.inf,
        )
        walk.append(cur)
    out = shorten_walk(walk, region, trav, nbrs, pin_end=True)
    assert_walk(out, start, region, trav)
    assert out[-1] == end
    assert len(out) <= len(walk)


def window_sizes(owner: np.ndarray, k: int) -> list[int]:
    return [int((owner == i).sum()) for i in range(k)]


@pytest.mark.parametrize("seed", [0, 2, 4])  # mazes where a connected split within 2 % exists
def test_tree_partition_gives_connected_parts_in_their_windows(seed: int) -> None:
    free = maps.maze(31, seed) == 0
    starts = [(1, 1), (29, 29), (1, 29)]
    t = int(free.sum()) / 3
    windows = [(int(np.ceil(0.98 * t)), int(np.floor(1.02 * t)))] * 3
    owner = tree_partition(free, starts, windows, step_distances(free, starts))
    assert owner is not None
    assert np.array_equal(owner >= 0, free)
    for i, (lo, hi) in enumerate(windows):
        part = owner == i
        assert lo <= int(part.sum()) <= hi
        assert ndimage.label(part, structure=FOUR)[1] == 1


def test_tree_partition_reports_impossible_windows() -> None:
    # A plus sign: centre and four arms of two cells. Any cut splits off one or two arm cells, so two
    # parts of 4..5 cells each cannot be connected.
    free = np.zeros((5, 5), dtype=bool)
    free[2, :] = True
    free[:, 2] = True
    starts = [(2, 0), (2, 4)]
    assert tree_partition(free, starts, [(4, 5), (4, 5)], step_distances(free, starts)) is None
    owner = tree_partition(free, starts, [(2, 2), (7, 7)], step_distances(free, starts))
    assert owner is not None and window_sizes(owner, 2) == [2, 7]


@pytest.mark.parametrize("rates", [(1.0, 1.0), (3.0, 1.0)])
def test_orphans_go_to_the_nearer_survivor_and_times_balance(rates: tuple[float, float]) -> None:
    free = np.ones((20, 30), dtype=bool)
    own = [np.zeros_like(free), np.zeros_like(free)]
    own[0][:, :10] = True  # survivor 0 still has the left third, survivor 1 the right third
    own[1][:, 20:] = True
    starts: list[Cell] = [(0, 0), (0, 29)]
    nbrs = grid_neighbours(free)
    split = split_orphans_by_proximity(
        free, own, starts, rates, free, lambda reg, s: cover_walk(reg, free, s, nbrs), None
    )
    assert split is not None
    assert np.array_equal(split.owner >= 0, free)
    for i in range(2):
        assert (split.owner[own[i]] == i).all(), "a survivor lost its own cells"
        assert_walk(split.paths[i], starts[i], split.owner == i, free)
    # Middle third is orphaned: the faster robot takes more of it, and the split is a clean front.
    mid = split.owner[:, 10:20]
    share0 = float((mid == 0).mean())
    assert share0 > 0.5 if rates[0] > rates[1] else abs(share0 - 0.5) < 0.15
    times = [len(p) / r for p, r in zip(split.paths, rates, strict=True)]
    # Bound: the whole area at the fleet's rate, or a survivor's own leftovers at its rate (kept by design).
    bound = max(600 / sum(rates), *(int(o.sum()) / r for o, r in zip(own, rates, strict=True)))
    assert max(times) <= 1.1 * bound


def snake(rows: range, cols: int) -> list[Cell]:
    """Boustrophedon over ``rows`` × ``cols``: a revisit-free walk."""
    out: list[Cell] = []
    for j, r in enumerate(rows):
        out.extend((r, c) for c in (range(cols) if j % 2 == 0 else range(cols - 1, -1, -1)))
    return out


def test_remaining_split_cuts_a_lost_robots_walk() -> None:
    # Survivors keep the top and bottom bands; the lost robot's planned snake over the middle band is the
    # orphan walk, and its cut hands each survivor the half next to it.
    free = np.ones((12, 10), dtype=bool)
    own = [np.zeros_like(free), np.zeros_like(free)]
    own[0][:3] = True
    own[1][9:] = True
    starts: list[Cell] = [(0, 0), (11, 0)]
    nbrs = grid_neighbours(free)

    def walk(reg: np.ndarray, s: Cell) -> list[Cell]:
        return cover_walk(reg, free, s, nbrs)

    lost = snake(range(3, 9), 10)
    with_order = split_remaining(free, own, starts, (1.0, 1.0), free, walk, None, orphan_orders=[lost])
    fresh = split_remaining(free, own, starts, (1.0, 1.0), free, walk, None)
    assert with_order is not None and fresh is not None
    assert np.array_equal(with_order.owner >= 0, free)
    for i in range(2):
        assert (with_order.owner[own[i]] == i).all(), "a survivor lost its own cells"
        assert_walk(with_order.paths[i], starts[i], with_order.owner == i, free)
    assert max(len(p) for p in with_order.paths) <= max(len(p) for p in fresh.paths)
    # An order that misses orphaned cells is ignored rather than trusted.
    partial = split_remaining(free, own, starts, (1.0, 1.0), free, walk, None, orphan_orders=[lost[:20]])
    assert partial is not None and np.array_equal(partial.owner >= 0, free)
