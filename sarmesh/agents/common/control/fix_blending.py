"""Blending absolute fixes (GPS, a surveyed marker, the NCC's map match) into dead reckoning.

A scalar Kalman filter per axis: the dead-reckoning variance grows with distance travelled and
angle turned; a fix with standard deviation σ pulls the estimate by the usual gain
``K = P / (P + σ²)``. Cheap, and honest about what wheel odometry knows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sarmesh.agents.common.control.odometry import DifferentialOdometry
from sarmesh.agents.common.control.pose import Pose2D, wrap_angle


@dataclass(frozen=True)
class DriftModel:
    """How fast dead reckoning degrades: σ grows by these amounts per metre / per radian."""

    position_std_per_m: float = 0.05
    yaw_std_per_m: float = 0.01
    yaw_std_per_rad: float = 0.02


class BlendedLocalizer:
    """Wheel odometry plus optional absolute fixes; :attr:`pose` is the best estimate."""

    def __init__(
        self, odometry: DifferentialOdometry, drift: DriftModel | None = None, initial_std_m: float = 0.0
    ) -> None:
        self.odometry = odometry
        self.drift = drift or DriftModel()
        self.position_var_m2 = initial_std_m**2
        self.yaw_var_rad2 = 0.0
        self._distance = odometry.distance_m
        self._turned = odometry.turned_rad
        self.fixes = 0

    @property
    def pose(self) -> Pose2D:
        return self.odometry.pose

    @property
    def position_std_m(self) -> float:
        return math.sqrt(self.position_var_m2)

    def update(self, left_m: float, right_m: float, yaw_rad: float | None = None) -> Pose2D:
        pose = self.odometry.update(left_m, right_m, yaw_rad)
        dd = self.odometry.distance_m - self._distance
        dt = self.odometry.turned_rad - self._turned
        self._distance, self._turned = self.odometry.distance_m, self.odometry.turned_rad
        d = self.drift
        self.position_var_m2 += (d.position_std_per_m * dd) ** 2
        self.yaw_var_rad2 += (d.yaw_std_per_m * dd) ** 2 + (d.yaw_std_per_rad * dt) ** 2
        return pose

    def fix(
        self, x_m: float, y_m: float, std_m: float, yaw_rad: float | None = None, yaw_std_rad: float = 0.1
    ) -> Pose2D:
        """Blend an absolute position (and optionally heading) fix with its standard deviations."""
        if not (math.isfinite(x_m) and math.isfinite(y_m) and std_m > 0.0):
            raise ValueError(f"unusable fix ({x_m!r}, {y_m!r}) ± {std_m!r} m")
        p = self.pose
        k = self.position_var_m2 / (self.position_var_m2 + std_m**2)
        x = p.x_m + k * (x_m - p.x_m)
        y = p.y_m + k * (y_m - p.y_m)
        self.position_var_m2 *= 1.0 - k
        yaw = p.yaw_rad
        if yaw_rad is not None and math.isfinite(yaw_rad) and yaw_std_rad > 0.0:
            ky = self.yaw_var_rad2 / (self.yaw_var_rad2 + yaw_std_rad**2)
            yaw = wrap_angle(yaw + ky * wrap_angle(yaw_rad - yaw))
            self.yaw_var_rad2 *= 1.0 - ky
        self.fixes += 1
        pose = Pose2D(x, y, yaw)
        self.odometry.set_pose(pose)
        return pose
