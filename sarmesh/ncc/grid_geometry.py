"""Where the mission grid sits in the mission frame (local ENU metres).

Row-major: cell ``(row, col)`` spans x in ``[origin_x + col*size, origin_x + (col+1)*size)`` and y in
``[origin_y + row*size, origin_y + (row+1)*size)``; row 0 is the southernmost row. The origin is the
south-west corner of cell (0, 0), as nav_msgs/OccupancyGrid's ``info.origin``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Container, Sequence
from dataclasses import dataclass

from sarmesh.errors import ConfigError

Cell = tuple[int, int]
"""A grid cell as ``(row, col)``."""


@dataclass(frozen=True)
class GridGeometry:
    """Placement of a ``height`` × ``width`` grid of square ``cell_size_m`` cells in the mission frame."""

    origin_x_m: float
    origin_y_m: float
    cell_size_m: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cell_size_m) and self.cell_size_m > 0.0):
            raise ConfigError(f"cell size must be a positive number of metres, got {self.cell_size_m!r}")
        if self.width < 1 or self.height < 1:
            raise ConfigError(f"grid must be at least 1x1 cells, got {self.width}x{self.height}")
        if self.width * self.height > 25_000_000:
            raise ConfigError(f"grid of {self.width}x{self.height} cells is too large; use a coarser cell size")
        if not (math.isfinite(self.origin_x_m) and math.isfinite(self.origin_y_m)):
            raise ConfigError("grid origin must be finite")

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``, the numpy shape of every layer."""
        return (self.height, self.width)

    def contains(self, cell: Cell) -> bool:
        """Whether ``cell`` lies on the grid."""
        return 0 <= cell[0] < self.height and 0 <= cell[1] < self.width

    def cell_of(self, x_m: float, y_m: float) -> Cell:
        """The cell containing mission-frame point ``(x_m, y_m)``; it may lie off the grid (check ``contains``)."""
        col = math.floor((x_m - self.origin_x_m) / self.cell_size_m)
        row = math.floor((y_m - self.origin_y_m) / self.cell_size_m)
        return (row, col)

    def centre_of(self, cell: Cell) -> tuple[float, float]:
        """Mission-frame ``(x_m, y_m)`` of the centre of ``cell``."""
        return (
            self.origin_x_m + (cell[1] + 0.5) * self.cell_size_m,
            self.origin_y_m + (cell[0] + 0.5) * self.cell_size_m,
        )

    def corner_of(self, row: int, col: int) -> tuple[float, float]:
        """Mission-frame ``(x_m, y_m)`` of grid vertex ``(row, col)`` (the south-west corner of that cell)."""
        return (self.origin_x_m + col * self.cell_size_m, self.origin_y_m + row * self.cell_size_m)


def bfs_path(src: int, nbrs: Sequence[Sequence[int]], targets: Container[int]) -> list[int] | None:
    """Flat cells after ``src`` up to and including the nearest cell of ``targets`` on a breadth-first
    (fewest-steps) path over the adjacency lists ``nbrs``; ``[]`` when ``src`` is a target, None when no
    target is reachable."""
    if src in targets:
        return []
    prev = {src: -1}
    q: deque[int] = deque([src])
    while q:
        x = q.popleft()
        for y in nbrs[x]:
            if y in prev:
                continue
            prev[y] = x
            if y in targets:
                out = [y]
                while prev[out[-1]] != src:
                    out.append(prev[out[-1]])
                out.reverse()
                return out
            q.append(y)
    return None
