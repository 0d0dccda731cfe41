"""Coverage planner against the lower bound: 50×50 maps with 17 % obstacles, 3 robots; timing; drop-out.

Makespan = the slowest robot's time to walk its planned path, where a path is every cell visited in order
(start cell, revisits and transit included) and time = cells ÷ rate, rate = speed × sweep ÷ cell² (cells/s).
Lower bound = free reachable cells ÷ Σ rates (each cell visited once, perfectly balanced). On maps of
single-cell obstacles ("cells") no walk can reach that bound: a second bound, walk_lb, adds the revisits
forced by the map, (path pieces of a maximum 2-matching − robots) ÷ Σ rates.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np
from scipy import ndimage

from sarmesh.ncc.coverage_planner import CoveragePlan, PlannerRobot, plan_coverage
from sarmesh.ncc.mission import MissionDefinition, mission_from_grid
from sarmesh.ncc.path_cover_walk import _two_matching
from sarmesh.ncc.service import NccOptions

SEEDS = range(5)
DROPOUT_SEEDS = range(10)  # the first len(SEEDS) give the headline figures, all of them the wider check
REPLAN_BUDGET_S = NccOptions().replan_budget_s  # what the NCC gives a re-plan
TIGHT_BUDGET_S = 0.3  # the re-plan target, as a budget


def blocks(n: int, density: float, seed: int) -> np.ndarray:
    c = np.random.default_rng(seed).random((n // 2, n // 2)) < density
    return np.where(np.kron(c, np.ones((2, 2), dtype=bool)), 100, 0).astype(np.int8)


def cells(n: int, density: float, seed: int) -> np.ndarray:
    return np.where(np.random.default_rng(seed).random((n, n)) < density, 100, 0).astype(np.int8)


def fleet(n: int, kind: str) -> list[PlannerRobot]:
    if kind == "clustered":
        starts, speeds = [(0, 0), (0, 1), (1, 0)], [1.0, 1.0, 1.0]
    else:
        starts = [(1, 1), (n - 2, n - 2), (1, n - 2)]
        speeds = [3.0, 1.0, 1.0] if kind == "mixed" else [1.0, 1.0, 1.0]
    return [PlannerRobot(f"r{i}", "ground", s, v, 1.0) for i, (s, v) in enumerate(zip(starts, speeds, strict=True))]


def walk_lower_bound(mission: MissionDefinition, plan_reachable: np.ndarray, robots: int, rate_sum: float) -> float:
    labels, n = ndimage.label(plan_reachable)
    pieces = 0
    for lab in range(1, n + 1):
        region = labels == lab
        links = _two_matching(region, -1)
        edges = sum(len(v) for v in links) // 2
        pieces += int(region.sum()) - edges
    return (int(plan_reachable.sum()) + max(pieces - robots, 0)) / rate_sum


def scenario_table() -> None:
    print("makespan vs lower bound (5 seeds each; worst and mean ratio)")
    print(f"{'map':<7} {'fleet':<10} {'mean':>7} {'worst':>7} {'walk_lb worst':>13} {'plan ms':>8}   target <= 1.02")
    for mapname, maker in (("blocks", blocks), ("cells", cells)):
        for kind in ("spread", "clustered", "mixed"):
            ratios, walk_ratios, times = [], [], []
            for seed in SEEDS:
                mission = mission_from_grid("b", maker(50, 0.17, seed), 1.0)
                robots = fleet(50, kind)
                plan = plan_coverage(mission, robots)
                ratios.append(plan.makespan_s / plan.lower_bound_s)
                times.append(plan.planning_s * 1000)
                if mapname == "cells":
                    reach = plan.owner >= 0
                    wl = walk_lower_bound(mission, reach, len(robots), sum(r.rate(1.0) for r in robots))
                    walk_ratios.append(plan.makespan_s / wl)
            wl_txt = f"{max(walk_ratios):>13.4f}" if walk_ratios else f"{'(= bound)':>13}"
            print(
                f"{mapname:<7} {kind:<10} {statistics.mean(ratios):>7.4f} {max(ratios):>7.4f} {wl_txt} "
                f"{statistics.median(times):>8.1f}"
            )


def equal_share_baseline() -> None:
    """Mixed fleet with shares ignoring speed (what a speed-blind splitter does), same map and walk."""
    ours, blind = [], []
    for seed in SEEDS:
        mission = mission_from_grid("b", blocks(50, 0.17, seed), 1.0)
        robots = fleet(50, "mixed")
        plan = plan_coverage(mission, robots)
        ours.append(plan.makespan_s / plan.lower_bound_s)
        # Speed-blind: plan as if equal, then time each walk at the real speeds.
        eq = plan_coverage(mission, [PlannerRobot(r.robot_id, r.platform, r.cell, 1.0, 1.0) for r in robots])
        t = max(len(rp.path) / r.rate(1.0) for rp, r in zip(eq.robots, robots, strict=True))
        blind.append(t / plan.lower_bound_s)
    print(
        f"mixed fleet (3x faster robot): speed-weighted shares {statistics.mean(ours):.4f} x bound, "
        f"speed-blind equal shares {statistics.mean(blind):.4f} x bound (baseline, same run)"
    )


def timing() -> None:
    for n, k in ((50, 3), (200, 8)):
        ts = []
        for seed in range(3):
            mission = mission_from_grid("t", blocks(n, 0.17, seed), 1.0)
            starts = [(int(v) for v in np.random.default_rng(seed + 100 * i).integers(0, n, 2)) for i in range(k)]
            robots = [PlannerRobot(f"r{i}", "ground", tuple(s), 1.0, 1.0) for i, s in enumerate(starts)]  # type: ignore[arg-type]
            t0 = time.perf_counter()
            plan_coverage(mission, robots)
            ts.append(time.perf_counter() - t0)
        budget = 0.05 if n == 50 else 1.0
        med = statistics.median(ts)
        print(
            f"planner time {n}x{n}, {k} robots: median {med * 1000:.0f} ms (max {max(ts) * 1000:.0f} ms), "
            f"ratio to budget {budget * 1000:.0f} ms = {med / budget:.2f}"
        )
    # Crowded starts are the planner's slow case (Voronoi seeds that close cannot balance): 8 robots within a
    # 3 x 3 patch, in a corner and in the middle, half of them twice as fast.
    ts = []
    for seed in range(2):
        mission = mission_from_grid("t", blocks(200, 0.17, seed), 1.0)
        at = (0, 0) if seed == 0 else (100, 100)
        robots = [PlannerRobot(f"r{i}", "ground", (at[0] + i // 3, at[1] + i % 3), 1.0 + i % 2, 1.0) for i in range(8)]
        t0 = time.perf_counter()
        plan_coverage(mission, robots)
        ts.append(time.perf_counter() - t0)
    print(
        f"planner time 200x200, 8 robots starting crowded: max {max(ts) * 1000:.0f} ms, "
        f"ratio to budget 1000 ms = {max(ts):.2f}"
    )


def half_way(
    maker: Callable[[int, float, int], np.ndarray], seed: int, n: int = 50, k: int = 3
) -> tuple[MissionDefinition, CoveragePlan, np.ndarray, list[PlannerRobot]]:
    """A n×n mission planned for k robots (3: the spread fleet; more: random starts), what they covered
    half way, and the survivors of r1."""
    mission = mission_from_grid("b", maker(n, 0.17, seed), 1.0)
    if k == 3:
        robots = fleet(n, "spread")
    else:
        cells_at = [tuple(int(v) for v in np.random.default_rng(seed + 100 * i).integers(0, n, 2)) for i in range(k)]
        robots = [PlannerRobot(f"r{i}", "ground", (c[0], c[1]), 1.0, 1.0) for i, c in enumerate(cells_at)]
    plan = plan_coverage(mission, robots)
    half = plan.makespan_s / 2.0
    covered = np.zeros(mission.grid.shape, dtype=bool)
    pos = {}
    for rp in plan.robots:
        steps = min(len(rp.path), max(1, int(half * rp.rate_cells_per_s)))
        for c in rp.path[:steps]:
            covered[c] = True
        pos[rp.robot_id] = rp.path[steps - 1]
    survivors = [
        PlannerRobot(r.robot_id, r.platform, pos[r.robot_id], r.speed_mps, r.sweep_width_m)
        for r in robots
        if r.robot_id != "r1"
    ]
    return mission, plan, covered, survivors


def dropout() -> None:
    print(
        f"drop-out half-way (r1 lost): survivors' makespan for the rest vs new lower bound; re-plans with the "
        f"NCC's default budget of {REPLAN_BUDGET_S} s"
    )
    rows = []
    for seed in DROPOUT_SEEDS:
        mission, plan, covered, survivors = half_way(blocks, seed)
        t0 = time.perf_counter()
        re = plan_coverage(mission, survivors, covered=covered, previous=plan, budget_s=REPLAN_BUDGET_S)
        dt = time.perf_counter() - t0
        # Baseline 1: the whole orphan remainder goes to the survivor nearest to it, others keep their rest.
        half = plan.makespan_s / 2.0
        lost_rest = [c for c in plan.robot("r1").cells if not covered[c]]
        keep = {rp.robot_id: sum(1 for c in rp.path[int(half * rp.rate_cells_per_s) :]) for rp in plan.robots}
        orphan = max(keep["r0"], keep["r2"]) + len(lost_rest)
        # Baseline 2: full re-plan that ignores what is covered.
        full = plan_coverage(mission, survivors)
        wl = walk_lower_bound(mission, re.owner >= 0, len(survivors), sum(r.rate(1.0) for r in survivors))
        rows.append(
            (
                re.makespan_s / re.lower_bound_s,
                dt,
                orphan / re.lower_bound_s,
                full.makespan_s / re.lower_bound_s,
                re.makespan_s / wl,
            )
        )
    wide = rows
    rows = rows[: len(SEEDS)]
    print(
        f"  ours: mean {statistics.mean(r[0] for r in rows):.4f}, worst {max(r[0] for r in rows):.4f} x new bound "
        f"(target <= 1.05; vs walk_lb worst {max(r[4] for r in rows):.4f}); "
        f"re-plan median {statistics.median(r[1] for r in rows) * 1000:.0f} ms (target <= 300 ms, "
        f"ratio {statistics.median(r[1] for r in rows) / 0.3:.2f})"
    )
    print(
        f"  ours over {len(wide)} seeds: mean {statistics.mean(r[0] for r in wide):.4f}, "
        f"worst {max(r[0] for r in wide):.4f} x new bound (seed {max(range(len(wide)), key=lambda i: wide[i][0])}); "
        f"re-plan median {statistics.median(r[1] for r in wide) * 1000:.0f} ms, "
        f"worst {max(r[1] for r in wide) * 1000:.0f} ms"
    )
    print(
        f"  baselines (same run): orphan area to one survivor {statistics.mean(r[2] for r in rows):.3f} x, "
        f"full re-plan ignoring coverage {statistics.mean(r[3] for r in rows):.3f} x new bound"
    )


def budget_effect() -> None:
    """The same drop-out without a budget (the baseline), with the NCC's default and with a tight 0.3 s one."""
    budgets = (None, REPLAN_BUDGET_S, TIGHT_BUDGET_S)
    print(
        f"re-plan budgets none (baseline) / {REPLAN_BUDGET_S:g} s (NCC default) / {TIGHT_BUDGET_S:g} s, "
        "drop-out half way:"
    )
    cases = (("blocks", blocks, SEEDS, 50, 3), ("cells", cells, SEEDS, 50, 3), ("200x200x8", blocks, range(2), 200, 8))
    for name, maker, seeds, n, k in cases:
        out: dict[float | None, list[tuple[float, float]]] = {b: [] for b in budgets}
        for seed in seeds:
            mission, plan, covered, survivors = half_way(maker, seed, n, k)
            for budget in budgets:
                t0 = time.perf_counter()
                re = plan_coverage(mission, survivors, covered=covered, previous=plan, budget_s=budget)
                out[budget].append((time.perf_counter() - t0, re.makespan_s / re.lower_bound_s))
        base_t = statistics.median(t for t, _ in out[None])
        cols = []
        for budget in budgets:
            ts, rs = [t for t, _ in out[budget]], [r for _, r in out[budget]]
            cols.append(
                f"{statistics.mean(rs):.4f} / {max(rs):.4f} x, {statistics.median(ts) * 1000:.0f} ms "
                f"(max {max(ts) * 1000:.0f}, ratio {statistics.median(ts) / base_t:.2f})"
            )
        print(f"  {name:<9} ({len(seeds)} seeds): " + " | ".join(cols))


def maze_shares() -> None:
    """3 robots on 31×31 perfect mazes: worst share error vs the best any connected split can do."""
    from tests.ncc.maps import maze
    from tests.ncc.test_coverage_planner import best_three_way_tree_split

    rows = []
    for seed in range(10):
        occ = maze(31, seed)
        mission = mission_from_grid("m", occ, 1.0)
        robots = [PlannerRobot(f"r{i}", "ground", s, 1.0, 1.0) for i, s in enumerate([(1, 1), (29, 29), (1, 29)])]
        plan = plan_coverage(mission, robots)
        err = max(abs(len(r.cells) - r.target_cells) / r.target_cells for r in plan.robots)
        rows.append((err, best_three_way_tree_split(occ == 0)))
    within = sum(1 for e, b in rows if e <= 0.02)
    possible = sum(1 for _, b in rows if b <= 0.02)
    print(
        f"maze shares (10 perfect mazes 31x31, 3 robots): worst share error within 2 % on {within}/10 "
        f"(a connected split within 2 % exists on {possible}/10); worst excess over the best connected split "
        f"{max(e - b for e, b in rows) * 100:.2f} percentage points"
    )


def main() -> None:
    print(
        "makespan = slowest robot's walk (every visited cell: revisits and transit included) / its rate; "
        "lower bound = free reachable cells / sum of rates"
    )
    scenario_table()
    equal_share_baseline()
    timing()
    dropout()
    budget_effect()
    maze_shares()


if __name__ == "__main__":
    main()
