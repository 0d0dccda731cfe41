"""Geometry values in the mission frame: local ENU metres (x east, y north, z up), yaw CCW from east."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, model_validator

from sarmesh.schemas.base import Value

Point2 = tuple[float, float]
Point3 = tuple[float, float, float]
Cell = tuple[Annotated[int, Field(ge=0)], Annotated[int, Field(ge=0)]]


class Pose(Value):
    """Position (m) and attitude (rad) in the mission frame."""

    x_m: float
    y_m: float
    z_m: float
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float


class Twist(Value):
    """Velocity in the mission frame (m/s) and yaw rate (rad/s, CCW positive)."""

    vx_mps: float
    vy_mps: float
    vz_mps: float = 0.0
    yaw_rate_radps: float


class GridSpec(Value):
    """A row-major grid: cell (0, 0) has its corner at the origin; row grows north, column east."""

    origin_x_m: float
    origin_y_m: float
    cell_size_m: Annotated[float, Field(gt=0.0, le=1000.0)]
    width: Annotated[int, Field(ge=1, le=100_000)]
    height: Annotated[int, Field(ge=1, le=100_000)]

    def cell_center(self, row: int, col: int) -> Point2:
        """Mission-frame centre (m) of a cell."""
        return (
            self.origin_x_m + (col + 0.5) * self.cell_size_m,
            self.origin_y_m + (row + 0.5) * self.cell_size_m,
        )

    def cell_of(self, x_m: float, y_m: float) -> tuple[int, int] | None:
        """The (row, col) holding a mission-frame point, or None outside the grid."""
        col = int((x_m - self.origin_x_m) // self.cell_size_m)
        row = int((y_m - self.origin_y_m) // self.cell_size_m)
        if 0 <= row < self.height and 0 <= col < self.width:
            return row, col
        return None


class Polygon(Value):
    """A simple polygon in the mission frame, vertices in order (m). Closing vertex not repeated."""

    vertices_m: Annotated[tuple[Point2, ...], Field(min_length=3, max_length=10_000)]

    @model_validator(mode="after")
    def _has_area(self) -> Polygon:
        pts = self.vertices_m
        twice_area = sum(
            pts[i][0] * pts[(i + 1) % len(pts)][1] - pts[(i + 1) % len(pts)][0] * pts[i][1] for i in range(len(pts))
        )
        if abs(twice_area) < 1e-9:
            raise ValueError("polygon has zero area")
        return self
