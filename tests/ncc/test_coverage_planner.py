from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy import ndimage

from sarmesh.errors import PlanningError
from sarmesh.ncc.coverage_planner import CoveragePlan, PlannerRobot, plan_coverage
from sarmesh.ncc.crowd_seeds import ring_seeds
from sarmesh.ncc.geodesic_distance import distances_from
from sarmesh.ncc.grid_geometry import Cell
from sarmesh.ncc.mission import MissionDefinition, mission_from_grid
from sarmesh.ncc.region_balance import balance_regions
from sarmesh.ncc.region_split import tie_broken, tune_voronoi
from tests.ncc import maps

FOUR = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)


def check_plan(plan: CoveragePlan, mission: MissionDefinition, share_tol: float = 0.02) -> None:
    """Every reachable cell exactly once, regions 4-connected, shares near targets, walks valid."""
    cover = mission.coverable()
    unreachable = np.zeros(cover.shape, dtype=bool)
    for c in plan.unreachable:
        unreachable[c] = True
    assigned = plan.owner >= 0
    # Exactly once: owner is one label per cell, so check coverage of the reachable set and nothing else.
    assert not (assigned & ~cover).any(), "a non-searchable cell was assigned"
    left = np.zeros(cover.shape, dtype=bool)
    for c in plan.left_over:
        left[c] = True
    assert np.array_equal(assigned | unreachable | left, cover), "a searchable cell is neither assigned nor reported"
    assert not (assigned & unreachable).any()
    for i, rp in enumerate(plan.robots):
        region = plan.owner == i
        assert len(rp.cells) == int(region.sum())
        if region.any():
            _, n = ndimage.label(region, structure=FOUR)
            assert n == 1, f"{rp.robot_id}: region in {n} pieces"
        assert abs(len(rp.cells) - rp.target_cells) <= max(share_tol * rp.target_cells, 1.0), (
            rp.robot_id,
            len(rp.cells),
            rp.target_cells,
        )
        trav = mission.traversable("ground")
        assert rp.path[0] == rp.start
        for a, b in zip(rp.path, rp.path[1:], strict=False):
            assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1, f"{rp.robot_id}: jump {a}->{b}"
            assert trav[b]
        assert set(rp.cells) <= set(rp.path), f"{rp.robot_id}: walk misses region cells"


def ground(n: int, starts: list[tuple[int, int]], speeds: list[float] | None = None) -> list[PlannerRobot]:
    speeds = speeds or [1.0] * len(starts)
    return [PlannerRobot(f"r{i}", "ground", s, v, 1.0) for i, (s, v) in enumerate(zip(starts, speeds, strict=True))]


SPREAD = [(1, 1), (28, 28), (1, 28)]
CLUSTER = [(0, 0), (0, 1), (1, 0)]


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("kind", ["blocks", "salt"])
@pytest.mark.parametrize("starts", [SPREAD, CLUSTER], ids=["spread", "clustered"])
def test_random_maps(seed: int, kind: str, starts: list[tuple[int, int]]) -> None:
    occ = maps.blocks(30, 0.17, seed) if kind == "blocks" else maps.salt(30, 0.17, seed)
    mission = mission_from_grid("t", occ, 1.0)
    check_plan(plan_coverage(mission, ground(30, starts)), mission)


@pytest.mark.parametrize("seed", range(3))
def test_mixed_fleet_shares_follow_speed(seed: int) -> None:
    mission = mission_from_grid("t", maps.blocks(30, 0.17, seed), 1.0)
    plan = plan_coverage(mission, ground(30, SPREAD, [3.0, 1.0, 1.0]))
    check_plan(plan, mission)
    sizes = [len(r.cells) for r in plan.robots]
    assert abs(sizes[0] / sum(sizes) - 0.6) < 0.02


def best_three_way_tree_split(free: np.ndarray) -> float:
    """Smallest worst |size − n/3| ÷ (n/3) over all splits of a tree-shaped free space into 3 connected parts.

    In a tree every split into 3 connected parts removes exactly 2 edges, so trying every pair is exhaustive.
    """
    cells: list[Cell] = [(int(r), int(c)) for r, c in np.argwhere(free).tolist()]
    nbrs = {c: [(c[0] + dr, c[1] + dc) for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))] for c in cells}
    edges = sum(1 for c in cells for d in nbrs[c] if d in nbrs) // 2
    assert edges == len(cells) - 1, "not a tree"
    # Iterative DFS from cells[0]: entry/exit times and subtree sizes.
    tin: dict[Cell, int] = {}
    tout: dict[Cell, int] = {}
    size: dict[Cell, int] = {}
    clock = 0
    stack: list[tuple[Cell, Cell | None, bool]] = [(cells[0], None, False)]
    while stack:
        c, parent, done = stack.pop()
        if done:
            tout[c] = clock
            size[c] = 1 + sum(size[d] for d in nbrs[c] if d in nbrs and d != parent)
            continue
        tin[c] = clock
        clock += 1
        stack.append((c, parent, True))
        stack.extend((d, c, False) for d in nbrs[c] if d in nbrs and d != parent)
    others = cells[1:]  # cutting the edge above a non-root cell splits off its subtree
    s = np.array([size[c] for c in others], dtype=np.float64)
    a = np.array([tin[c] for c in others])
    b = np.array([tout[c] for c in others])
    n = float(len(cells))
    anc = (a[:, None] <= a[None, :]) & (a[None, :] < b[:, None]) & ~np.eye(len(others), dtype=bool)
    disjoint = ~anc & ~anc.T & ~np.eye(len(others), dtype=bool)
    t = n / 3.0
    nested = np.maximum(np.maximum(abs(s[None, :] - t), abs(s[:, None] - s[None, :] - t)), abs(n - s[:, None] - t))
    apart = np.maximum(np.maximum(abs(s[:, None] - t), abs(s[None, :] - t)), abs(n - s[:, None] - s[None, :] - t))
    worst = np.minimum(np.where(anc, nested, np.inf).min(), np.where(disjoint, apart, np.inf).min())
    return float(worst / t)


@pytest.mark.parametrize("seed", range(6))
def test_maze(seed: int) -> None:
    occ = maps.maze(31, seed)
    mission = mission_from_grid("t", occ, 1.0)
    plan = plan_coverage(mission, ground(31, [(1, 1), (29, 29), (1, 29)]))
    # Shares within 2 % of target wherever some connected split gets there; on mazes where none does (a
    # perfect maze is a tree: a split is a choice of cut edges), within one percentage point of the best one.
    best = best_three_way_tree_split(occ == 0)
    check_plan(plan, mission, share_tol=max(0.02, best + 0.01))


@pytest.mark.parametrize("seed", range(3))
def test_partly_blocked_blocks_are_kept(seed: int) -> None:
    mission = mission_from_grid("t", maps.partly_blocked(30, seed), 1.0)
    plan = plan_coverage(mission, ground(30, SPREAD))
    check_plan(plan, mission)
    assert not plan.unreachable and not plan.left_over  # nothing dropped, unlike DARP


def test_disconnected_pieces_each_get_their_robots() -> None:
    mission = mission_from_grid("t", maps.split_in_pieces(30), 1.0)
    robots = ground(30, [(0, 0), (29, 3), (0, 15), (29, 25)])
    plan = plan_coverage(mission, robots)
    check_plan(plan, mission)
    # Left piece (cols 0..9) has two robots, middle and right one each: shares follow what each can reach.
    assert {len(r.cells) for r in plan.robots[:2]} == {150}
    assert len(plan.robots[2].cells) == 30 * 9
    assert len(plan.robots[3].cells) == 30 * 9


def test_piece_without_robot_is_reported_unreachable() -> None:
    mission = mission_from_grid("t", maps.split_in_pieces(30), 1.0)
    plan = plan_coverage(mission, ground(30, [(0, 0), (29, 3)]))
    check_plan(plan, mission)
    assert len(plan.unreachable) == 2 * 30 * 9
    assert any("unreachable" in n for n in plan.notes)


def test_start_on_blocked_cell_snaps_to_nearest_free() -> None:
    occ = np.zeros((20, 20), dtype=np.int8)
    occ[0:3, 0:3] = 100
    mission = mission_from_grid("t", occ, 1.0)
    plan = plan_coverage(mission, ground(20, [(0, 0), (19, 19)]))
    check_plan(plan, mission)
    assert plan.robots[0].start in {(3, 0), (0, 3), (3, 3), (2, 3), (3, 2)}


def test_platform_masks_rubble_goes_to_drone() -> None:
    occ = maps.blocks(30, 0.1, 1)
    rubble = np.zeros(occ.shape, dtype=bool)
    rubble[10:20, 10:20] = True
    mission = mission_from_grid("t", occ, 1.0, ground_blocked=rubble)
    robots = [*ground(30, [(0, 0), (29, 29)]), PlannerRobot("uav", "air", (0, 29), 2.0, 1.0)]
    plan = plan_coverage(mission, robots)
    cover = mission.coverable()
    assert np.all(plan.owner[rubble & cover] == 2), "ground robots must not get rubble cells"
    assert np.array_equal(plan.owner >= 0, cover)


def test_endurance_caps_leave_cells_over() -> None:
    mission = mission_from_grid("t", np.zeros((20, 20), dtype=np.int8), 1.0)
    robots = [
        PlannerRobot("a", "ground", (0, 0), 1.0, 1.0, endurance_s=100.0),
        PlannerRobot("b", "ground", (19, 19), 1.0, 1.0),
    ]
    plan = plan_coverage(mission, robots)
    assert len(plan.robots[0].cells) <= 100
    assert len(plan.robots[0].cells) + len(plan.robots[1].cells) == 400
    robots = [PlannerRobot("a", "ground", (0, 0), 1.0, 1.0, endurance_s=100.0)]
    plan = plan_coverage(mission, robots)
    assert len(plan.robots[0].cells) == 100
    assert len(plan.left_over) == 300
    region = plan.owner == 0
    assert ndimage.label(region, structure=FOUR)[1] == 1


def test_replan_after_loss_splits_only_uncovered_area() -> None:
    mission = mission_from_grid("t", maps.blocks(30, 0.17, 3), 1.0)
    plan = plan_coverage(mission, ground(30, SPREAD))
    covered = np.zeros(mission.grid.shape, dtype=bool)
    positions = []
    for rp in plan.robots:
        half = rp.path[: len(rp.path) // 2]
        for c in half:
            covered[c] = True
        positions.append(half[-1])
    survivors = [PlannerRobot(f"r{i}", "ground", positions[i], 1.0, 1.0) for i in (0, 2)]
    replan = plan_coverage(mission, survivors, covered=covered)
    assert not (replan.owner[covered] >= 0).any(), "covered cells must not be re-assigned"
    remaining = mission.coverable() & ~covered
    assert not ((replan.owner >= 0) & ~remaining).any()
    assert int((replan.owner >= 0).sum()) + len(replan.unreachable) == int(remaining.sum())
    for i, rp in enumerate(replan.robots):
        assert rp.path[0] == positions[(0, 2)[i]]
        assert abs(len(rp.cells) - rp.target_cells) <= max(0.02 * rp.target_cells, 1.0)


@pytest.mark.parametrize("budget_s", [None, 1e-9])
def test_join_gets_a_share_of_uncovered(budget_s: float | None) -> None:
    """A newcomer has no cells to keep: even with the budget spent, the fresh split is made and shared."""
    mission = mission_from_grid("t", maps.blocks(30, 0.17, 4), 1.0)
    before = plan_coverage(mission, ground(30, [(10, 0), (10, 29)]))
    covered = np.zeros(mission.grid.shape, dtype=bool)
    covered[:10] = True
    robots = [*ground(30, [(10, 0), (10, 29)]), PlannerRobot("new", "ground", (29, 15), 1.0, 1.0)]
    plan = plan_coverage(mission, robots, covered=covered, previous=before, budget_s=budget_s)
    remaining = int((mission.coverable() & ~covered).sum())
    assert abs(len(plan.robot("new").cells) - remaining / 3) <= 0.02 * remaining / 3 + 1
    assert int((plan.owner >= 0).sum()) + len(plan.unreachable) == remaining


def test_bad_fleets_are_rejected() -> None:
    mission = mission_from_grid("t", np.zeros((10, 10), dtype=np.int8), 1.0)
    with pytest.raises(PlanningError, match="no robot"):
        plan_coverage(mission, [])
    with pytest.raises(PlanningError, match="duplicate"):
        plan_coverage(mission, ground(10, [(0, 0), (9, 9)]) + ground(10, [(5, 5)]))
    with pytest.raises(PlanningError, match="speed_mps"):
        PlannerRobot("x", "ground", (0, 0), 0.0, 1.0)
    with pytest.raises(PlanningError, match="platform"):
        PlannerRobot("x", "boat", (0, 0), 1.0, 1.0)  # type: ignore[arg-type]
    rubble = np.ones((10, 10), dtype=bool)
    only_rubble = mission_from_grid("t", np.zeros((10, 10), dtype=np.int8), 1.0, ground_blocked=rubble)
    with pytest.raises(PlanningError, match="traversable|reach"):
        plan_coverage(only_rubble, ground(10, [(0, 0)]))
    with pytest.raises(PlanningError, match="nothing left"):
        plan_coverage(mission, ground(10, [(0, 0)]), covered=np.ones((10, 10), dtype=bool))


@pytest.mark.parametrize(
    ("seed", "kind", "budget_s"),
    [(0, "blocks", None), (1, "blocks", None), (2, "blocks", None), (0, "salt", None), (0, "salt", 1e-9)],
)
def test_replan_after_loss_keeping_own_cells(seed: int, kind: str, budget_s: float | None) -> None:
    """A budget that is already spent skips every search: the re-plan is still whole and valid."""
    mission = mission_from_grid("t", getattr(maps, kind)(30, 0.17, seed), 1.0)
    plan = plan_coverage(mission, ground(30, SPREAD))
    covered = np.zeros(mission.grid.shape, dtype=bool)
    positions = []
    for rp in plan.robots:
        half = rp.path[: len(rp.path) // 2]
        for c in half:
            covered[c] = True
        positions.append(half[-1])
    survivors = [PlannerRobot(f"r{i}", "ground", positions[i], 1.0, 1.0) for i in (0, 2)]
    full = plan_coverage(mission, survivors, covered=covered)
    replan = plan_coverage(mission, survivors, covered=covered, previous=plan, budget_s=budget_s)
    remaining = mission.coverable() & ~covered
    assert not ((replan.owner >= 0) & ~remaining).any(), "covered cells must not be re-assigned"
    assert int((replan.owner >= 0).sum()) + len(replan.unreachable) == int(remaining.sum())
    if budget_s is None:
        assert replan.makespan_s <= full.makespan_s  # the keep-own candidate is only taken when it is shorter
    else:
        searched = plan_coverage(mission, survivors, covered=covered, previous=plan)
        assert replan.makespan_s > searched.makespan_s, "the spent budget should have cut the walk search"
    trav = mission.traversable("ground")
    for i, rp in enumerate(replan.robots):
        assert rp.path[0] == positions[(0, 2)[i]]
        for a, b in zip(rp.path, rp.path[1:], strict=False):
            assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 and trav[b]
        assert set(rp.cells) <= set(rp.path)


def test_voronoi_offsets_balance_seeds_crowded_in_a_corner() -> None:
    # The corner seed is boxed in by the other two: octile ties make sizes jump unless broken.
    free = np.ones((30, 30), dtype=bool)
    seeds: list[Cell] = [(0, 0), (0, 3), (3, 0)]
    dist = tie_broken(distances_from(free, seeds), seeds)
    split = tune_voronoi(dist, free, [300, 300, 300])
    sizes = np.bincount(split.owner[free], minlength=3)
    assert np.abs(sizes - 300).max() <= 3, sizes


def test_crowded_starts_get_seeds_on_a_ring_around_them() -> None:
    free = np.ones((30, 30), dtype=bool)
    starts: list[Cell] = [(0, 0), (0, 1), (1, 0), (20, 20)]
    seeds = ring_seeds(starts, [free] * 4, 3.0)
    assert seeds[3] == (20, 20), "a robot starting apart keeps its own cell"
    ring = [s for s in seeds[:3] if s is not None]
    assert len(ring) == 3
    for a, b in itertools.combinations(ring, 2):
        assert math.dist(a, b) >= 3.0
    assert all(math.dist(s, (0, 0)) >= 3.0 for s in ring), "no seed left boxed in inside the crowd"


def test_balance_passes_through_a_territory_short_by_less_than_a_block() -> None:
    # One row of 2×2-block weights: territory 1 lacks half a block, territory 2 one and a half. The surplus of
    # territory 0 must travel through territory 1 (which cannot take a whole block itself).
    owner = np.array([[0, 0, 0, 0, 0, 1, 1, 2, 2]], dtype=np.int32)
    cover = np.ones(owner.shape, dtype=bool)
    weights = np.full(owner.shape, 4.0)
    seeds: list[Cell] = [(0, 0), (0, 6), (0, 8)]
    col = np.arange(9, dtype=np.float64)
    keys = np.stack([np.abs(col - s[1])[None, :] for s in seeds])
    out = balance_regions(owner, cover, keys, [12, 10, 14], seeds, weights=weights)
    sizes = [int(weights[out == i].sum()) for i in range(3)]
    assert sizes == [16, 8, 12]
    for i in range(3):
        assert ndimage.label(out == i, structure=FOUR)[1] == 1
