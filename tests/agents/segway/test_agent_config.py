"""Segway agent configuration that needs no link: start pose, obstacle map geometry."""

from __future__ import annotations

import math

import pytest

from sarmesh.agents.common.runtime import AgentConfig
from sarmesh.agents.segway.agent import SegwayAgent
from sarmesh.errors import ConfigError


def agent(section: dict[str, object]) -> SegwayAgent:
    robot = {"id": "seg-a", "type": "segway", "backend": "sim://"}
    cfg = AgentConfig.model_validate({"robot": robot, "agent": section})
    return SegwayAgent.from_config(cfg)


def test_start_pose_is_configurable_and_is_home() -> None:
    a = agent({"start_x_m": 5.0, "start_y_m": -2.0, "start_yaw_rad": 1.5})
    p = a.pose()
    assert (p.x_m, p.y_m, p.yaw_rad) == (5.0, -2.0, 1.5)
    assert (a.home.x_m, a.home.y_m) == (5.0, -2.0)


def test_obstacle_map_inflation_is_radius_plus_margin_planned_with_clearance() -> None:
    a = agent({"robot_radius_m": 0.4, "obstacle_margin_m": 0.15, "planning_clearance_m": 0.1})
    assert math.isclose(a.obstacles.inflation_m, 0.55) and a.obstacles.clearance_m == 0.1


@pytest.mark.parametrize("section", [{"start_yaw_rad": 4.0}, {"obstacle_sources": "some"}, {"occupancy_layer": "Bad"}])
def test_bad_new_keys_are_config_errors(section: dict[str, object]) -> None:
    with pytest.raises(ConfigError, match=r"segway \[agent\]"):
        agent(section)
