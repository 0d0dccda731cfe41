"""The 2D pose value used throughout the control block."""

from __future__ import annotations

import math
from dataclasses import dataclass

Point = tuple[float, float]


def wrap_angle(angle_rad: float) -> float:
    """``angle_rad`` wrapped to [-π, π)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class Pose2D:
    """Position (m) and heading (rad, CCW from x/east) in the mission frame."""

    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0

    @property
    def xy(self) -> Point:
        return (self.x_m, self.y_m)

    def distance_to(self, point: Point) -> float:
        return math.hypot(point[0] - self.x_m, point[1] - self.y_m)

    def to_local(self, point: Point) -> Point:
        """``point`` in this pose's body frame (x forward, y left)."""
        dx, dy = point[0] - self.x_m, point[1] - self.y_m
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return (c * dx + s * dy, -s * dx + c * dy)
