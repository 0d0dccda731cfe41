"""Target cell counts per robot: the min-makespan split of cells among robots with eligibility and caps.

Each robot i covers ``rate[i]`` cells per second (speed × sweep width / cell area) and at most ``cap[i]``
cells on one battery (endurance × rate). Cells fall into classes by which robots can reach and search
them (platform masks, connected pieces). Two linear programs: first the most cells the fleet can take at
all (caps may leave some over), then the smallest time T with each robot's load ≤ rate·T — so a robot's
share is ∝ its rate wherever eligibility allows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import linprog

from sarmesh.errors import PlanningError


@dataclass(frozen=True)
class ShareSolution:
    """Fractional targets: ``load[class][robot]`` cells, ``targets`` per robot, ``time_s`` the makespan bound."""

    targets: tuple[float, ...]
    load: tuple[tuple[float, ...], ...]
    time_s: float
    unassigned: float


def solve_shares(
    class_sizes: Sequence[int],
    eligible: Sequence[Sequence[bool]],
    rates: Sequence[float],
    caps: Sequence[float],
) -> ShareSolution:
    """Split ``class_sizes[c]`` cells over robots with ``eligible[c][i]``, loads ≤ ``caps[i]``, min max load/rate."""
    n_c, n_r = len(class_sizes), len(rates)
    if n_r == 0:
        raise PlanningError("no robot to plan for")
    if any(not (r > 0.0) for r in rates):
        raise PlanningError(f"robot coverage rates must be positive, got {list(rates)}")
    if n_c == 1 and all(eligible[0]) and all(c is None or not math.isfinite(c) for c in caps):
        total = float(class_sizes[0])
        share = tuple(total * r / sum(rates) for r in rates)
        return ShareSolution(targets=share, load=(share,), time_s=total / sum(rates), unassigned=0.0)
    pairs = [(c, i) for c in range(n_c) for i in range(n_r) if eligible[c][i]]
    if not pairs:
        raise PlanningError("no robot can reach and search any of the cells")
    nv = len(pairs)
    cap = np.array([np.inf if c is None else float(c) for c in caps])
    # Stage 1: most cells the fleet can take.
    a_class = np.zeros((n_c, nv))
    a_robot = np.zeros((n_r, nv))
    for v, (c, i) in enumerate(pairs):
        a_class[c, v] = 1.0
        a_robot[i, v] = 1.0
    finite = np.isfinite(cap)
    total_eligible = float(sum(class_sizes[c] for c in {c for c, _ in pairs}))
    if finite.any():
        a_ub = np.vstack([a_class, a_robot[finite]])
        b_ub = np.concatenate([np.asarray(class_sizes, dtype=float), cap[finite]])
        res = linprog(-np.ones(nv), A_ub=a_ub, b_ub=b_ub, bounds=(0, None), method="highs")
        if res.status != 0:
            raise PlanningError(f"share solver failed: {res.message}")
        best = float(-res.fun)
    else:
        best = total_eligible
    # Stage 2, progressive filling: min T with load_i ≤ rate_i·T; robots that cannot go below rate_i·T are
    # fixed there and the rest re-balanced, so a robot off the critical path still gets a proportional share.
    rate = np.asarray(rates, dtype=float)
    fixed: dict[int, float] = {}
    res = None
    first_t = None
    for _ in range(n_r):
        res = _min_time(a_class, a_robot, class_sizes, rate, cap, finite, best, fixed)
        t = float(res.x[-1])
        if first_t is None:
            first_t = t
        free = [i for i in range(n_r) if i not in fixed]
        newly = []
        for i in free:
            limit = min(rate[i] * t, cap[i])
            if _min_load(a_class, a_robot, class_sizes, rate, cap, finite, best, fixed, t, i) >= limit - 1e-6 * max(
                limit, 1
            ):
                newly.append(i)
        if not newly:
            newly = free
        for i in newly:
            fixed[i] = float(a_robot[i] @ res.x[:-1])
        if len(fixed) == n_r:
            break
    assert res is not None and first_t is not None
    x = res.x[:-1]
    load = [[0.0] * n_r for _ in range(n_c)]
    for v, (c, i) in enumerate(pairs):
        load[c][i] = float(x[v])
    targets = tuple(float(sum(load[c][i] for c in range(n_c))) for i in range(n_r))
    return ShareSolution(
        targets=targets,
        load=tuple(tuple(row) for row in load),
        time_s=first_t,
        unassigned=float(sum(class_sizes)) - best,
    )


def _stage2_rows(
    a_class: npt.NDArray[np.float64],
    a_robot: npt.NDArray[np.float64],
    class_sizes: Sequence[int],
    rate: npt.NDArray[np.float64],
    cap: npt.NDArray[np.float64],
    finite: npt.NDArray[np.bool_],
    best: float,
    fixed: dict[int, float],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    n_c, nv = a_class.shape
    n_r = a_robot.shape[0]
    free = [i for i in range(n_r) if i not in fixed]
    rows: list[npt.NDArray[np.float64]] = [np.hstack([a_class, np.zeros((n_c, 1))])]
    rhs: list[npt.NDArray[np.float64]] = [np.asarray(class_sizes, dtype=float)]
    if free:
        rows.append(np.hstack([a_robot[free], -rate[free][:, None]]))
        rhs.append(np.zeros(len(free)))
    capped = [i for i in free if finite[i]]
    if capped:
        rows.append(np.hstack([a_robot[capped], np.zeros((len(capped), 1))]))
        rhs.append(cap[capped])
    eq_rows = [np.hstack([np.ones((1, nv)), np.zeros((1, 1))])]
    eq_rhs = [best * (1.0 - 1e-12)]
    for i, load in fixed.items():
        # Fixed loads may shrink a hair (numerics) but never grow.
        rows.append(np.hstack([a_robot[i : i + 1], np.zeros((1, 1))]))
        rhs.append(np.array([load * (1.0 + 1e-9) + 1e-9]))
    return np.vstack(rows), np.concatenate(rhs), np.vstack(eq_rows), np.asarray(eq_rhs)


def _min_time(
    a_class: npt.NDArray[np.float64],
    a_robot: npt.NDArray[np.float64],
    class_sizes: Sequence[int],
    rate: npt.NDArray[np.float64],
    cap: npt.NDArray[np.float64],
    finite: npt.NDArray[np.bool_],
    best: float,
    fixed: dict[int, float],
) -> Any:
    a_ub, b_ub, a_eq, b_eq = _stage2_rows(a_class, a_robot, class_sizes, rate, cap, finite, best, fixed)
    cost = np.zeros(a_ub.shape[1])
    cost[-1] = 1.0
    res = linprog(cost, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq, bounds=(0, None), method="highs")
    if res.status != 0:
        raise PlanningError(f"share solver failed: {res.message}")
    return res


def _min_load(
    a_class: npt.NDArray[np.float64],
    a_robot: npt.NDArray[np.float64],
    class_sizes: Sequence[int],
    rate: npt.NDArray[np.float64],
    cap: npt.NDArray[np.float64],
    finite: npt.NDArray[np.bool_],
    best: float,
    fixed: dict[int, float],
    t: float,
    i: int,
) -> float:
    a_ub, b_ub, a_eq, b_eq = _stage2_rows(a_class, a_robot, class_sizes, rate, cap, finite, best, fixed)
    cost = np.concatenate([a_robot[i], [0.0]])
    bounds = [(0, None)] * (a_ub.shape[1] - 1) + [(t, t * (1.0 + 1e-9) + 1e-9)]
    res = linprog(cost, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method="highs")
    if res.status != 0:
        return np.inf
    return float(res.fun)


def round_targets(targets: Sequence[float]) -> list[int]:
    """Integer targets with the same (rounded) sum, by largest remainder."""
    total = round(sum(targets))
    floors = [int(np.floor(t + 1e-9)) for t in targets]
    rest = total - sum(floors)
    order = sorted(range(len(targets)), key=lambda i: floors[i] - targets[i])
    for i in order[: max(rest, 0)]:
        floors[i] += 1
    return floors
