"""What the NCC publishes: coverage assignments and map layers."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from sarmesh.schemas.base import Id, Message, NonNegInt, StampMs
from sarmesh.schemas.geometry import Cell, GridSpec, Point2

LayerName = Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]{0,31}$")]


class CoverageAssignment(Message):
    """Published on ``ncc/assignments/<robot_id>``. A robot ignores any version lower than one it holds."""

    robot_id: Id
    plan_id: Id
    version: NonNegInt
    stamp_ms: StampMs
    grid: GridSpec
    cells: Annotated[tuple[Cell, ...], Field(max_length=1_000_000)]
    path_hint_m: Annotated[tuple[Point2, ...], Field(max_length=100_000)] = ()

    @model_validator(mode="after")
    def _cells_in_grid(self) -> CoverageAssignment:
        bad = [c for c in self.cells if c[0] >= self.grid.height or c[1] >= self.grid.width]
        if bad:
            raise ValueError(f"cells outside the {self.grid.height}x{self.grid.width} grid: {bad[:3]}")
        return self


class MapLayerSnapshot(Message):
    """A whole layer, row-major. ``occupancy`` uses int8 with −1 unknown and 0–100 (nav_msgs convention)."""

    layer: LayerName
    version: NonNegInt
    stamp_ms: StampMs
    grid: GridSpec
    dtype: Literal["int8", "uint8", "int32", "float32"]
    data: bytes

    @model_validator(mode="after")
    def _size_matches(self) -> MapLayerSnapshot:
        itemsize = {"int8": 1, "uint8": 1, "int32": 4, "float32": 4}[self.dtype]
        expected = self.grid.width * self.grid.height * itemsize
        if len(self.data) != expected:
            raise ValueError(f"layer data is {len(self.data)} bytes, grid needs {expected}")
        return self


class MapLayerDelta(Message):
    """Changed cells since ``base_version``; apply only on top of exactly that version."""

    layer: LayerName
    version: NonNegInt
    base_version: NonNegInt
    stamp_ms: StampMs
    cells: Annotated[tuple[tuple[NonNegInt, NonNegInt, float], ...], Field(max_length=1_000_000)]

    @model_validator(mode="after")
    def _moves_forward(self) -> MapLayerDelta:
        if self.version <= self.base_version:
            raise ValueError("delta version must be greater than its base_version")
        return self
