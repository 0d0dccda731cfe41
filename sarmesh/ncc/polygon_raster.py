"""Rasterise mission-frame polygons onto the grid: a cell belongs to a polygon when its centre does."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import numpy.typing as npt

from sarmesh.ncc.geojson_area import AreaPolygon
from sarmesh.ncc.grid_geometry import GridGeometry
from sarmesh.ncc.polygon_validity import point_in_ring


def rasterize(polygons: Iterable[AreaPolygon], grid: GridGeometry) -> npt.NDArray[np.bool_]:
    """Boolean ``grid.shape`` mask of the cells whose centre lies inside any of ``polygons`` (holes excluded)."""
    cols = grid.origin_x_m + (np.arange(grid.width) + 0.5) * grid.cell_size_m
    rows = grid.origin_y_m + (np.arange(grid.height) + 0.5) * grid.cell_size_m
    x, y = np.meshgrid(cols, rows)
    mask = np.zeros(grid.shape, dtype=bool)
    for poly in polygons:
        inside = point_in_ring(x, y, poly.exterior)
        for hole in poly.holes:
            inside &= ~point_in_ring(x, y, hole)
        mask |= inside
    return mask


def bounding_grid(polygons: Iterable[AreaPolygon], cell_size_m: float) -> GridGeometry:
    """The smallest grid of ``cell_size_m`` cells, aligned to multiples of the cell size, covering ``polygons``."""
    pts = np.array([p for poly in polygons for p in poly.exterior], dtype=np.float64)
    x0 = np.floor(pts[:, 0].min() / cell_size_m) * cell_size_m
    y0 = np.floor(pts[:, 1].min() / cell_size_m) * cell_size_m
    width = int(np.ceil((pts[:, 0].max() - x0) / cell_size_m)) or 1
    height = int(np.ceil((pts[:, 1].max() - y0) / cell_size_m)) or 1
    return GridGeometry(float(x0), float(y0), cell_size_m, width, height)
