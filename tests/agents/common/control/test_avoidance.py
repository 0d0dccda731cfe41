"""Obstacles: blocked-path check, A* detours, and stop-and-re-plan in closed loop."""

from __future__ import annotations

import math

import pytest

from sarmesh.agents.common.control.avoidance import ObstacleMap, first_blocked, replan_around
from sarmesh.agents.common.control.boustrophedon import Grid
from sarmesh.agents.common.control.grid_astar import astar
from sarmesh.agents.common.control.navigator import Navigator, NavState
from sarmesh.agents.common.control.pose import Pose2D
from sarmesh.errors import PlanningError
from tests.agents.common.control.closed_loop import run_closed_loop


def wall(obstacles: ObstacleMap, x: float, y0: float, y1: float) -> None:
    n = int((y1 - y0) / 0.05)
    obstacles.add_points((x, y0 + k * 0.05) for k in range(n + 1))


def test_astar_goes_around_a_wall() -> None:
    blocked = {(r, 5) for r in range(0, 9)}
    path = astar(lambda c: c in blocked, (0, 0), (0, 10), ((0, 0), (12, 12)))
    assert path[0] == (0, 0) and path[-1] == (0, 10)
    assert not blocked & set(path)
    assert any(r >= 9 for r, _ in path)
    with pytest.raises(PlanningError, match="no obstacle-free path"):
        astar(lambda c: c in blocked, (0, 0), (0, 10), ((0, 0), (8, 12)))
    with pytest.raises(PlanningError, match="blocked"):
        astar(lambda c: c in blocked, (0, 0), (3, 5), ((0, 0), (12, 12)))


def test_first_blocked_and_replan() -> None:
    obstacles = ObstacleMap(inflation_m=0.4)
    wall(obstacles, 2.0, -1.0, 1.0)
    path = [(4.0, 0.0), (4.0, 3.0)]
    assert first_blocked(obstacles, (0.0, 0.0), path, 0, lookahead_m=1.0) is None
    assert first_blocked(obstacles, (0.0, 0.0), path, 0, lookahead_m=3.0) == 0
    new_path, dropped = replan_around(obstacles, (0.0, 0.0), path, 0)
    assert dropped == 0 and new_path[-2:] == path
    prev = (0.0, 0.0)
    for p in new_path:
        assert not obstacles.segment_blocked(prev, p)
        prev = p


def test_waypoints_inside_obstacles_are_dropped() -> None:
    obstacles = ObstacleMap(inflation_m=0.3)
    obstacles.add_point(2.0, 0.0)
    new_path, dropped = replan_around(obstacles, (0.0, 0.0), [(2.0, 0.0), (4.0, 0.0)], 0)
    assert dropped == 1 and new_path[-1] == (4.0, 0.0)
    with pytest.raises(PlanningError, match="inside an obstacle"):
        replan_around(obstacles, (0.0, 0.0), [(2.0, 0.0)], 0)


def test_map_cells_as_obstacles() -> None:
    obstacles = ObstacleMap(inflation_m=0.2, resolution_m=0.1)
    obstacles.add_cells(Grid(0.0, 0.0, 1.0, 10, 10), [(2, 3)])
    assert obstacles.is_blocked((3.5, 2.5))
    assert obstacles.is_blocked((3.1, 2.0))
    assert not obstacles.is_blocked((3.5, 3.5))
    with pytest.raises(ValueError, match="finite"):
        obstacles.add_point(math.nan, 0.0)


def test_navigator_stops_and_replans_around_a_new_obstacle() -> None:
    obstacles = ObstacleMap(inflation_m=0.5)
    nav = Navigator([(6.0, 0.0)], obstacles=obstacles, check_ahead_m=1.5)
    states: list[NavState] = []
    min_clearance = [math.inf]

    def controller(pose: Pose2D, dt: float) -> tuple[float, float, bool]:
        if pose.x_m > 1.0 and not obstacles.points:
            wall(obstacles, 3.0, -0.6, 0.6)  # vision reports an obstacle mid-drive
        for p in obstacles.points:
            min_clearance[0] = min(min_clearance[0], pose.distance_to(p))
        cmd = nav.step(pose, dt)
        states.append(cmd.state)
        return cmd.linear_mps, cmd.angular_radps, cmd.state in (NavState.ARRIVED, NavState.FAILED)

    run = run_closed_loop(controller, t_max_s=60.0)
    assert run.finished and states[-1] is NavState.ARRIVED
    assert NavState.REPLANNED in states and nav.replans >= 1
    assert math.dist(run.truth, (6.0, 0.0)) <= 0.1
    assert min_clearance[0] > 0.3


def test_navigator_fails_with_a_reason_when_boxed_in() -> None:
    ring = ObstacleMap(inflation_m=0.3)
    for k in range(60):
        a = 2 * math.pi * k / 60
        ring.add_point(1.0 * math.cos(a), 1.0 * math.sin(a))
    boxed = Navigator([(5.0, 0.0)], obstacles=ring, check_ahead_m=1.5)
    cmd = boxed.step(Pose2D(), 0.02)
    assert cmd.state is NavState.FAILED and "no way around" in cmd.message
    assert (cmd.linear_mps, cmd.angular_radps) == (0.0, 0.0)
    assert boxed.step(Pose2D(), 0.02).state is NavState.FAILED  # stays failed, never moves


def test_a_layer_is_replaced_whole_and_points_stay() -> None:
    obstacles = ObstacleMap(inflation_m=0.3, clearance_m=0.1)
    grid = Grid(0.0, 0.0, 1.0, 5, 5)
    obstacles.add_point(0.5, 4.5)
    obstacles.set_layer("occupancy", grid, [(2, 2)])
    assert obstacles.is_blocked((2.5, 2.5)) and obstacles.is_blocked((1.75, 2.5))
    assert not obstacles.is_blocked((1.65, 2.5)) and obstacles.plan_blocked((1.65, 2.5))
    v = obstacles.version
    obstacles.set_layer("occupancy", grid, [(2, 2)])
    assert obstacles.version == v  # unchanged layer: no new version, no re-check
    obstacles.set_layer("occupancy", grid, [(0, 4)])
    assert not obstacles.is_blocked((2.5, 2.5)) and obstacles.is_blocked((4.5, 0.5))
    assert obstacles.is_blocked((0.5, 4.5))  # detections are not part of the layer
