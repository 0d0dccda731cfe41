"""Parse MovingAI benchmark grid maps (``.map``: ``type octile``, ``height``, ``width``, ``map``, rows).

Terrain letters (movingai.com/benchmarks/formats.html): ``.`` and ``G`` passable, ``S`` swamp (passable),
``@`` and ``O`` out of bounds, ``T`` trees, ``W`` water. Trees and water stop ground robots but not air
robots, so they become ``ground_blocked`` free cells; ``@``/``O`` become occupied (100).
The file's first map line is the top (north) edge, so rows are flipped into the south-up mission grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from sarmesh.errors import ConfigError

_FREE = frozenset(".GS")
_BLOCKED = frozenset("@O")
_GROUND_BLOCKED = frozenset("TW")


@dataclass(frozen=True)
class GridMap:
    """A grid map as layers: occupancy (nav_msgs: −1 unknown, 0 free … 100 occupied) and ground-blocked cells."""

    occupancy: npt.NDArray[np.int8]
    ground_blocked: npt.NDArray[np.bool_]


def parse_movingai(text: str, source: str = "<map>") -> GridMap:
    """Parse the text of a MovingAI ``.map`` file; raises ConfigError with the line number on bad input."""
    lines = text.splitlines()
    header: dict[str, str] = {}
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        i += 1
        if not line:
            continue
        if line == "map":
            break
        parts = line.split()
        if len(parts) != 2:
            raise ConfigError(f"{source}:{i}: bad header line {line!r}")
        header[parts[0]] = parts[1]
    else:
        raise ConfigError(f"{source}: no 'map' line")
    if header.get("type") != "octile":
        raise ConfigError(f"{source}: header 'type octile' missing or different: {header.get('type')!r}")
    try:
        height, width = int(header["height"]), int(header["width"])
    except (KeyError, ValueError) as exc:
        raise ConfigError(f"{source}: header needs integer 'height' and 'width'") from exc
    if height < 1 or width < 1:
        raise ConfigError(f"{source}: map size must be positive, got {width}x{height}")
    rows = lines[i : i + height]
    if len(rows) != height:
        raise ConfigError(f"{source}: header says {height} rows, file has {len(rows)}")
    occ = np.zeros((height, width), dtype=np.int8)
    ground = np.zeros((height, width), dtype=bool)
    for r, raw in enumerate(rows):
        row = raw.rstrip("\r\n")
        if len(row) != width:
            raise ConfigError(f"{source}:{i + r + 1}: row has {len(row)} cells, header says {width}")
        grid_row = height - 1 - r
        for c, ch in enumerate(row):
            if ch in _FREE:
                continue
            if ch in _BLOCKED:
                occ[grid_row, c] = 100
            elif ch in _GROUND_BLOCKED:
                ground[grid_row, c] = True
            else:
                raise ConfigError(f"{source}:{i + r + 1}: unknown terrain {ch!r} at column {c}")
    return GridMap(occupancy=occ, ground_blocked=ground)


def format_movingai(occupancy: npt.NDArray[np.int8], ground_blocked: npt.NDArray[np.bool_] | None = None) -> str:
    """Write layers back as MovingAI text (occupied ≥ 65 → ``@``, ground-blocked → ``T``)."""
    h, w = occupancy.shape
    out = ["type octile", f"height {h}", f"width {w}", "map"]
    for r in range(h - 1, -1, -1):
        row = []
        for c in range(w):
            if occupancy[r, c] >= 65:
                row.append("@")
            elif ground_blocked is not None and ground_blocked[r, c]:
                row.append("T")
            else:
                row.append(".")
        out.append("".join(row))
    return "\n".join(out) + "\n"
