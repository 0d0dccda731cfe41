"""Geodesic (obstacle-respecting) distances on a grid mask, in cells, octile metric without corner cutting."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import dijkstra

from sarmesh.ncc.grid_geometry import Cell

_SQRT2 = float(np.sqrt(2.0))


def distances_from(mask: npt.NDArray[np.bool_], sources: Sequence[Cell]) -> npt.NDArray[np.float64]:
    """``len(sources)`` × H × W distances (cells) from each source through ``mask`` cells; ``inf`` if unreachable.

    Straight steps cost 1, diagonal steps √2 and are allowed only when both side cells are in ``mask``.
    A source outside ``mask`` gets an all-``inf`` layer.
    """
    h, w = mask.shape
    idx = np.arange(h * w).reshape(h, w)
    rows: list[npt.NDArray[np.int64]] = []
    cols: list[npt.NDArray[np.int64]] = []
    vals: list[npt.NDArray[np.float64]] = []

    def add(a: npt.NDArray[np.bool_], ia: npt.NDArray[np.int64], ib: npt.NDArray[np.int64], cost: float) -> None:
        rows.append(ia[a])
        cols.append(ib[a])
        vals.append(np.full(int(a.sum()), cost))

    right = mask[:, :-1] & mask[:, 1:]
    add(right, idx[:, :-1], idx[:, 1:], 1.0)
    up = mask[:-1, :] & mask[1:, :]
    add(up, idx[:-1, :], idx[1:, :], 1.0)
    diag = mask[:-1, :-1] & mask[1:, 1:] & mask[1:, :-1] & mask[:-1, 1:]
    add(diag, idx[:-1, :-1], idx[1:, 1:], _SQRT2)
    add(diag, idx[:-1, 1:], idx[1:, :-1], _SQRT2)
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    v = np.concatenate(vals)
    graph = coo_matrix((v, (r, c)), shape=(h * w, h * w)).tocsr()
    out = np.full((len(sources), h, w), np.inf)
    valid = [k for k, s in enumerate(sources) if 0 <= s[0] < h and 0 <= s[1] < w and mask[s]]
    if valid:
        d = dijkstra(graph, directed=False, indices=[int(idx[sources[k]]) for k in valid])
        d = np.atleast_2d(d).reshape(len(valid), h, w)
        d[:, ~mask] = np.inf
        out[valid] = d
    return out


def step_graph(mask: npt.NDArray[np.bool_]) -> csr_matrix:
    """The 4-adjacency of ``mask`` cells as a sparse graph over flat cell indices (row * W + col), unit
    weights, both directions stored so searches can run as directed (no per-call symmetrisation)."""
    h, w = mask.shape
    idx = np.arange(h * w).reshape(h, w)
    right = mask[:, :-1] & mask[:, 1:]
    down = mask[:-1, :] & mask[1:, :]
    r = np.concatenate([idx[:, :-1][right], idx[:-1, :][down]])
    c = np.concatenate([idx[:, 1:][right], idx[1:, :][down]])
    rows, cols = np.concatenate([r, c]), np.concatenate([c, r])
    return coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(h * w, h * w)).tocsr()


def step_distances(mask: npt.NDArray[np.bool_], sources: Sequence[Cell]) -> npt.NDArray[np.float64]:
    """``len(sources)`` × H × W counts of 4-adjacent steps from each source through ``mask``; ``inf`` if none."""
    h, w = mask.shape
    graph = step_graph(mask)
    out = np.full((len(sources), h, w), np.inf)
    valid = [k for k, s in enumerate(sources) if 0 <= s[0] < h and 0 <= s[1] < w and mask[s]]
    if valid:
        flat = [sources[k][0] * w + sources[k][1] for k in valid]
        d = dijkstra(graph, directed=True, unweighted=True, indices=flat)
        d = np.atleast_2d(d).reshape(len(valid), h, w)
        d[:, ~mask] = np.inf
        out[valid] = d
    return out
