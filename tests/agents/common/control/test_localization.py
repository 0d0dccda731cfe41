"""Dead reckoning and absolute-fix blending."""

from __future__ import annotations

import math

import pytest

from sarmesh.agents.common.control.fix_blending import BlendedLocalizer, DriftModel
from sarmesh.agents.common.control.odometry import DifferentialOdometry
from sarmesh.agents.common.control.pose import Pose2D, wrap_angle


def test_straight_line() -> None:
    odo = DifferentialOdometry(0.5, Pose2D(1.0, 2.0, math.pi / 2))
    odo.update(10.0, 10.0)  # first reading only sets the reference
    pose = odo.update(12.0, 12.0)
    assert (pose.x_m, pose.y_m) == pytest.approx((1.0, 4.0))


def test_arc_from_wheels_only() -> None:
    # Radius 1 m quarter circle: left travels (1 - W/2)·π/2, right (1 + W/2)·π/2.
    w = 0.5
    odo = DifferentialOdometry(w)
    odo.update(0.0, 0.0)
    n = 200
    for k in range(1, n + 1):
        a = math.pi / 2 * k / n
        pose = odo.update((1 - w / 2) * a, (1 + w / 2) * a)
    assert (pose.x_m, pose.y_m, pose.yaw_rad) == pytest.approx((1.0, 1.0, math.pi / 2), abs=1e-4)


def test_base_yaw_overrides_wheel_heading() -> None:
    odo = DifferentialOdometry(0.5)
    odo.update(0.0, 0.0, 0.0)
    # Skid-steer spin: wheels disagree with the true turn, the base's gyro yaw is trusted.
    pose = odo.update(-0.1, 0.1, math.pi)
    assert pose.yaw_rad == pytest.approx(wrap_angle(math.pi))
    assert math.hypot(pose.x_m, pose.y_m) < 1e-12


def test_non_finite_input_rejected() -> None:
    odo = DifferentialOdometry(0.5)
    with pytest.raises(ValueError, match="finite"):
        odo.update(math.nan, 0.0)
    with pytest.raises(ValueError, match="track"):
        DifferentialOdometry(0.0)


def test_fix_blending_weights_by_uncertainty() -> None:
    loc = BlendedLocalizer(DifferentialOdometry(0.5), DriftModel(position_std_per_m=0.1))
    loc.update(0.0, 0.0)
    loc.update(10.0, 10.0)  # 10 m: σ = 1 m
    assert loc.position_std_m == pytest.approx(1.0)
    pose = loc.fix(10.0, 1.0, std_m=1.0)  # equal confidence → halfway
    assert (pose.x_m, pose.y_m) == pytest.approx((10.0, 0.5))
    assert loc.position_std_m == pytest.approx(math.sqrt(0.5))
    # Odometry continues from the blended pose.
    pose = loc.update(11.0, 11.0)
    assert (pose.x_m, pose.y_m) == pytest.approx((11.0, 0.5))
    with pytest.raises(ValueError, match="unusable fix"):
        loc.fix(math.inf, 0.0, 1.0)


def test_yaw_fix() -> None:
    loc = BlendedLocalizer(DifferentialOdometry(0.5))
    loc.update(0.0, 0.0)
    loc.update(-5.0, 5.0)  # spins on the spot; yaw uncertainty grows with the turn
    before = loc.pose.yaw_rad
    pose = loc.fix(0.0, 0.0, std_m=0.5, yaw_rad=0.0, yaw_std_rad=1e-3)
    assert abs(pose.yaw_rad) < abs(before)
