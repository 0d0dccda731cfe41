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
from sarmesh.ncc.walk_exchange import ExchangedWalks, exchange_walks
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


def test_no_search_past_the_deadline() -> None:
    free = np.ones((6, 7), dtype=bool)
    walk = raster_walk(6, 7)
    assert shorten_walk(walk, free, free, grid_neighbours(free), deadline=0.0) == walk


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


def walks_of(owner: np.ndarray, trav: np.ndarray, starts: list[Cell]) -> list[list[Cell]]:
    nb = grid_neighbours(trav)
    return [cover_walk(owner == i, trav, s, nb) for i, s in enumerate(starts)]


def assert_exchanged(ex: ExchangedWalks, owner: np.ndarray, trav: np.ndarray, starts: list[Cell]) -> None:
    assert ((ex.owner >= 0) == (owner >= 0)).all(), "the same cells are covered, each by exactly one walk"
    for i, path in enumerate(ex.paths):
        assert_walk(path, starts[i], ex.owner == i, trav)


def test_exchange_hands_far_cells_to_the_walk_that_ends_next_to_them() -> None:
    # Robot 0 holds the left third and a strip on robot 1's far side; robot 1 the middle. Robot 0 walks
    # across robot 1's region to reach its strip; cut elsewhere, robot 1 takes the strip next to its end.
    trav = np.ones((8, 24), dtype=bool)
    owner = np.full(trav.shape, 1, dtype=np.int32)
    owner[:, :8] = 0
    owner[:, 20:] = 0
    starts: list[Cell] = [(0, 0), (0, 8)]
    paths = walks_of(owner, trav, starts)
    before = max(len(p) for p in paths)
    nb = grid_neighbours(trav)
    ex = exchange_walks(paths, owner, [1.0, 1.0], trav, nb, lambda p, r: shorten_walk(p, r, trav, nb))
    assert_exchanged(ex, owner, trav, starts)
    after = max(len(p) for p in ex.paths)
    assert after < before
    assert after <= int((owner >= 0).sum()) // 2 + 12, (before, after)


def test_exchange_lets_a_walk_keep_cells_it_crosses() -> None:
    # Robot 1 owns a column robot 0 must cross to reach the rest of its own cells; robot 0 keeps it.
    trav = np.ones((4, 9), dtype=bool)
    trav[1:, 4] = False
    owner = np.zeros(trav.shape, dtype=np.int32)
    owner[0, 4] = 1
    owner[:, 5:] = 1
    owner[:, 7:] = 0
    owner[~trav] = -1
    starts: list[Cell] = [(3, 0), (3, 5)]
    paths = walks_of(owner, trav, starts)
    nb = grid_neighbours(trav)
    ex = exchange_walks(paths, owner, [1.0, 1.0], trav, nb)
    assert_exchanged(ex, owner, trav, starts)
    assert sum(len(p) for p in ex.paths) < sum(len(p) for p in paths)


@pytest.mark.parametrize("seed", range(4))
def test_exchange_never_lengthens_the_makespan(seed: int) -> None:
    rng = np.random.default_rng(seed)
    trav = largest_piece(maps.blocks(24, 0.17, seed) == 0)
    cells = np.argwhere(trav)
    starts = [as_cell(cells[j]) for j in rng.choice(len(cells), size=3, replace=False)]
    # Regions by nearest random centre (not connected walks: stripes of covered ground in between).
    centres = cells[rng.choice(len(cells), size=6, replace=False)]
    near = np.argmin(np.abs(cells[:, None, :] - centres[None, :, :]).sum(axis=2), axis=1) % 3
    owner = np.full(trav.shape, -1, dtype=np.int32)
    keep = rng.random(len(cells)) < 0.8
    owner[cells[keep, 0], cells[keep, 1]] = near[keep]
    for i, s in enumerate(starts):
        if owner[s] >= 0:
            owner[s] = i
    rates = [1.0, 2.0, 1.5]
    paths = walks_of(owner, trav, starts)
    nb = grid_neighbours(trav)
    ex = exchange_walks(paths, owner, rates, trav, nb, lambda p, r: shorten_walk(p, r, trav, nb, deep=False))
    assert_exchanged(ex, owner, trav, starts)
    span = max(len(p) / r for p, r in zip(paths, rates, strict=True))
    assert max(len(p) / r for p, r in zip(ex.paths, rates, strict=True)) <= span
