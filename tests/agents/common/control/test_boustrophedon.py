"""Coverage planning: a free rectangle (and rotated / non-convex / grid areas) is covered."""

from __future__ import annotations

import math

import pytest

from sarmesh.agents.common.control.boustrophedon import (
    Grid,
    best_sweep_direction,
    boustrophedon_cells,
    boustrophedon_polygon,
)
from sarmesh.agents.common.control.coverage import cells_covered, coverage_fraction, path_length
from sarmesh.errors import PlanningError


@pytest.mark.parametrize(("w", "h", "sweep"), [(10.0, 6.0, 1.0), (8.0, 5.0, 1.0), (20.0, 3.3, 1.5), (4.0, 4.0, 0.7)])
def test_free_rectangle_coverage(w: float, h: float, sweep: float) -> None:
    rect = [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)]
    path = boustrophedon_polygon(rect, sweep)
    assert coverage_fraction(path, sweep, rect) >= 0.98
    lanes = math.ceil(min(w, h) / sweep - 1e-9)
    assert len(path) == 2 * lanes  # one segment per lane, along the long side


def test_rotated_rectangle_uses_its_long_axis() -> None:
    a = math.radians(30.0)
    c, s = math.cos(a), math.sin(a)
    rect = [(c * x - s * y, s * x + c * y) for x, y in [(0, 0), (12, 0), (12, 4), (0, 4)]]
    assert math.remainder(best_sweep_direction(rect) - a, math.pi) == pytest.approx(0.0, abs=1e-9)
    path = boustrophedon_polygon(rect, 1.0)
    assert len(path) == 8
    assert coverage_fraction(path, 1.0, rect) >= 0.98


def test_non_convex_area() -> None:
    ell = [(0.0, 0.0), (10.0, 0.0), (10.0, 4.0), (4.0, 4.0), (4.0, 10.0), (0.0, 10.0)]
    path = boustrophedon_polygon(ell, 1.0)
    assert coverage_fraction(path, 1.0, ell) >= 0.97


def test_grid_cells_rectangle_and_cells_covered() -> None:
    grid = Grid(origin_x_m=-5.0, origin_y_m=2.0, cell_size_m=0.5, width=40, height=40)
    cells = [(r, c) for r in range(4, 16) for c in range(2, 22)]  # 6 m × 10 m
    path = boustrophedon_cells(grid, cells, 1.0)
    x0, y0 = -5.0 + 2 * 0.5, 2.0 + 4 * 0.5
    rect = [(x0, y0), (x0 + 10.0, y0), (x0 + 10.0, y0 + 6.0), (x0, y0 + 6.0)]
    assert coverage_fraction(path, 1.0, rect) >= 0.98
    assert set(cells_covered(grid, cells, path, 1.0)) == set(cells)
    assert path_length(path) > 60.0


def test_grid_cells_with_a_hole_skip_it() -> None:
    grid = Grid(0.0, 0.0, 1.0, 10, 10)
    cells = [(r, c) for r in range(10) for c in range(10) if not (r in (4, 5) and 3 <= c <= 6)]
    path = boustrophedon_cells(grid, cells, 2.0)
    covered = set(cells_covered(grid, cells, path, 2.0))
    assert len(covered) >= 0.98 * len(cells)


def test_start_point_chooses_the_nearest_lane_end() -> None:
    rect = [(0.0, 0.0), (10.0, 0.0), (10.0, 6.0), (0.0, 6.0)]
    path = boustrophedon_polygon(rect, 1.0, start=(10.0, 6.0))
    assert math.dist(path[0], (10.0, 6.0)) < 1.0


def test_bad_input() -> None:
    rect = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)]
    for width in (0.0, -1.0, math.nan):
        with pytest.raises(PlanningError, match="sweep width"):
            boustrophedon_polygon(rect, width)
    with pytest.raises(PlanningError, match="3 vertices"):
        boustrophedon_polygon([(0.0, 0.0), (1.0, 1.0)], 1.0)
    with pytest.raises(PlanningError, match="inside the grid"):
        boustrophedon_cells(Grid(0.0, 0.0, 1.0, 2, 2), [(5, 5)], 1.0)
