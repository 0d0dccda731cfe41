"""Pure pursuit in closed loop against the RMP simulator's kinematic model (through real frames)."""

from __future__ import annotations

import math

import pytest

from sarmesh.agents.common.control.boustrophedon import boustrophedon_polygon
from sarmesh.agents.common.control.coverage import coverage_fraction
from sarmesh.agents.common.control.pose import Pose2D
from sarmesh.agents.common.control.pure_pursuit import PurePursuit, PursuitLimits
from sarmesh.errors import PlanningError
from tests.agents.common.control.closed_loop import run_closed_loop


def pursue(pp: PurePursuit):  # type: ignore[no-untyped-def]
    def controller(pose: Pose2D, dt: float) -> tuple[float, float, bool]:
        cmd = pp.step(pose, dt)
        return cmd.linear_mps, cmd.angular_radps, cmd.done

    return controller


@pytest.mark.parametrize("goal", [(3.0, 2.0), (-2.0, -1.0), (0.0, 4.0), (0.3, -0.2)])
def test_goto_within_a_decimetre(goal: tuple[float, float]) -> None:
    limits = PursuitLimits(max_speed_mps=0.8, max_angular_radps=1.0)
    run = run_closed_loop(pursue(PurePursuit([goal], limits)), t_max_s=60.0)
    assert run.finished
    assert math.dist(run.truth, goal) <= 0.1
    assert math.dist(run.estimate.xy, run.truth) < 0.02
    assert all(abs(v) <= 0.8 + 1e-9 and abs(w) <= 1.0 + 1e-9 for v, w in run.commands)


def test_goto_with_wheel_only_heading() -> None:
    run = run_closed_loop(pursue(PurePursuit([(2.0, 1.5)])), t_max_s=60.0, use_base_yaw=False)
    assert run.finished and math.dist(run.truth, (2.0, 1.5)) <= 0.1


def test_coverage_path_driven_covers_98_percent_of_a_free_rectangle() -> None:
    rect = [(0.0, 0.0), (8.0, 0.0), (8.0, 5.0), (0.0, 5.0)]
    path = boustrophedon_polygon(rect, 1.0, start=(0.0, 0.0))
    run = run_closed_loop(pursue(PurePursuit(path)), t_max_s=200.0)
    assert run.finished
    assert coverage_fraction(run.track, 1.0, rect) >= 0.98


def test_acceleration_limit_respected() -> None:
    limits = PursuitLimits(max_accel_mps2=0.5)
    pp = PurePursuit([(10.0, 0.0)], limits)
    speeds = [pp.step(Pose2D(0.0, 0.0, 0.0), 0.02).linear_mps for _ in range(10)]
    assert all(b - a <= 0.5 * 0.02 + 1e-9 for a, b in zip([0.0, *speeds], speeds, strict=False))


def test_turns_in_place_toward_a_goal_behind() -> None:
    pp = PurePursuit([(-3.0, 0.1)])
    cmd = pp.step(Pose2D(0.0, 0.0, 0.0), 0.02)
    assert cmd.linear_mps == 0.0 and cmd.angular_radps > 0.0


def test_bad_paths_rejected() -> None:
    with pytest.raises(PlanningError):
        PurePursuit([])
    with pytest.raises(PlanningError, match="finite"):
        PurePursuit([(math.nan, 0.0)])
    with pytest.raises(ValueError, match="limits"):
        PursuitLimits(max_speed_mps=-1.0)
