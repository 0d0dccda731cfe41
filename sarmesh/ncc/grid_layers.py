"""Map layers on the wire: MapLayerSnapshot / MapLayerDelta from (and back to) the NCC's numpy layers.

Layers are row-major ``grid.shape`` arrays; row 0 is the southernmost row and the grid origin is the
south-west corner of cell (0, 0) (see :mod:`sarmesh.ncc.grid_geometry`). Value conventions:

- ``occupancy`` (int8): nav_msgs/OccupancyGrid, −1 unknown, 0 free … 100 occupied.
- ``search``, ``traversable_ground``, ``traversable_air``, ``coverage`` (uint8): 1 yes, 0 no.
- ``assignment`` (int32): index of the owning robot in the plan's robots sorted by id, −1 none.

Versions: a snapshot's ``version`` is what a delta's ``base_version`` refers to. A client applies a delta
only on top of exactly its ``base_version`` and re-queries the snapshot on a gap (:func:`apply_delta`).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal

import numpy as np
import numpy.typing as npt

from sarmesh.errors import ProtocolError
from sarmesh.ncc.grid_geometry import Cell, GridGeometry
from sarmesh.schemas.geometry import GridSpec
from sarmesh.schemas.ncc import MapLayerDelta, MapLayerSnapshot

Dtype = Literal["int8", "uint8", "int32", "float32"]
_NUMPY: dict[Dtype, type[np.generic]] = {"int8": np.int8, "uint8": np.uint8, "int32": np.int32, "float32": np.float32}
_WIRE_ORDER: Literal["<"] = "<"  # little-endian on the wire, whatever the host


def grid_spec(grid: GridGeometry) -> GridSpec:
    """The wire form of the mission grid."""
    return GridSpec(
        origin_x_m=grid.origin_x_m,
        origin_y_m=grid.origin_y_m,
        cell_size_m=grid.cell_size_m,
        width=grid.width,
        height=grid.height,
    )


def snapshot(
    layer: str, version: int, stamp_ms: int, grid: GridGeometry, values: npt.NDArray[np.generic], dtype: Dtype
) -> MapLayerSnapshot:
    """A whole layer as a snapshot; ``values`` must have ``grid.shape``."""
    if values.shape != grid.shape:
        raise ProtocolError(f"layer {layer}: array shape {values.shape} differs from grid {grid.shape}")
    wire = np.ascontiguousarray(values, dtype=np.dtype(_NUMPY[dtype]).newbyteorder(_WIRE_ORDER))
    return MapLayerSnapshot(
        layer=layer, version=version, stamp_ms=stamp_ms, grid=grid_spec(grid), dtype=dtype, data=wire.tobytes()
    )


def snapshot_array(snap: MapLayerSnapshot) -> npt.NDArray[np.generic]:
    """The ``(height, width)`` array a snapshot carries (a writable copy, host byte order)."""
    dt = np.dtype(_NUMPY[snap.dtype]).newbyteorder(_WIRE_ORDER)
    flat = np.frombuffer(snap.data, dtype=dt)
    return flat.reshape(snap.grid.height, snap.grid.width).astype(_NUMPY[snap.dtype])


def delta(
    layer: str, base_version: int, version: int, stamp_ms: int, cells: Iterable[tuple[Cell, float]]
) -> MapLayerDelta:
    """Changed cells ``((row, col), value)`` taking a layer from ``base_version`` to ``version``."""
    return MapLayerDelta(
        layer=layer,
        version=version,
        base_version=base_version,
        stamp_ms=stamp_ms,
        cells=tuple((int(r), int(c), float(v)) for (r, c), v in cells),
    )


def changed_cells(before: npt.NDArray[np.generic], after: npt.NDArray[np.generic]) -> list[tuple[Cell, float]]:
    """Cells whose value differs between two same-shaped layers, with the new value."""
    if before.shape != after.shape:
        raise ProtocolError(f"cannot diff layers of shapes {before.shape} and {after.shape}")
    rows, cols = np.nonzero(before != after)
    return [((int(r), int(c)), float(after[r, c])) for r, c in zip(rows, cols, strict=True)]


def apply_delta(values: npt.NDArray[np.generic], version: int, d: MapLayerDelta) -> int:
    """Apply ``d`` in place on a layer held at ``version``; returns the new version.

    A delta at or below ``version`` is already included (returned unchanged); one whose ``base_version`` is
    not ``version`` leaves a gap and raises :class:`ProtocolError` (re-query the snapshot then).
    """
    if d.version <= version:
        return version
    if d.base_version != version:
        raise ProtocolError(f"layer {d.layer}: delta {d.base_version}->{d.version} does not apply on {version}")
    h, w = values.shape
    bad = [(r, c) for r, c, _ in d.cells if r >= h or c >= w]
    if bad:
        raise ProtocolError(f"layer {d.layer}: delta cells outside the {h}x{w} grid: {bad[:3]}")
    for r, c, v in d.cells:
        values[r, c] = v
    return d.version
