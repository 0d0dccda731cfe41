"""Seeded random and adversarial test maps (south-up occupancy grids, 0 free / 100 occupied)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Occ = npt.NDArray[np.int8]


def salt(n: int, density: float, seed: int) -> Occ:
    """Independent random blocked cells."""
    return np.where(np.random.default_rng(seed).random((n, n)) < density, 100, 0).astype(np.int8)


def blocks(n: int, density: float, seed: int) -> Occ:
    """Random blocked 2×2 blocks (the STC/DARP benchmark convention)."""
    c = np.random.default_rng(seed).random((n // 2, n // 2)) < density
    return np.where(np.kron(c, np.ones((2, 2), dtype=bool)), 100, 0).astype(np.int8)


def split_in_pieces(n: int) -> Occ:
    """Free space in three disconnected pieces (walls across the map)."""
    occ = np.zeros((n, n), dtype=np.int8)
    occ[:, n // 3] = 100
    occ[:, 2 * n // 3] = 100
    return occ


def maze(n: int, seed: int) -> Occ:
    """A perfect maze (corridors one cell wide): no cycles at all, the hardest case for balanced splits."""
    rng = np.random.default_rng(seed)
    m = n // 2
    occ = np.full((2 * m + 1, 2 * m + 1), 100, dtype=np.int8)
    seen = np.zeros((m, m), dtype=bool)
    stack = [(0, 0)]
    seen[0, 0] = True
    occ[1, 1] = 0
    while stack:
        r, c = stack[-1]
        nbrs = [
            (r + dr, c + dc)
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
            if 0 <= r + dr < m and 0 <= c + dc < m and not seen[r + dr, c + dc]
        ]
        if not nbrs:
            stack.pop()
            continue
        nr, nc = nbrs[int(rng.integers(len(nbrs)))]
        seen[nr, nc] = True
        occ[2 * nr + 1, 2 * nc + 1] = 0
        occ[r + nr + 1, c + nc + 1] = 0
        stack.append((nr, nc))
    return occ


def partly_blocked(n: int, seed: int) -> Occ:
    """Free 2×2 blocks with one cell of many blocks blocked (DARP drops those blocks entirely)."""
    rng = np.random.default_rng(seed)
    occ = np.zeros((n, n), dtype=np.int8)
    for br in range(0, n - 1, 2):
        for bc in range(0, n - 1, 2):
            if rng.random() < 0.2:
                occ[br + int(rng.integers(2)), bc + int(rng.integers(2))] = 100
    return occ
