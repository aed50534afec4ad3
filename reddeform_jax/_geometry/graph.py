"""The energy graph: which node pairs the deformation energy couples."""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial


def knn_pairs(nodes: np.ndarray, k: int) -> np.ndarray:
    """Unique pairs ``(j, k)``, ``j < k``, where either node is among the other's ``k``
    nearest: the symmetrised K-nearest-neighbour graph, `(P, 2)` int, sorted."""
    nodes = np.asarray(nodes, dtype=np.float64)
    n = len(nodes)
    k = min(k, n - 1)
    if k <= 0:
        return np.zeros((0, 2), dtype=np.int64)
    _, idx = scipy.spatial.cKDTree(nodes).query(nodes, k=k + 1)
    rows = np.repeat(np.arange(n), k)
    cols = idx[:, 1:].reshape(-1)
    return _unique_pairs(rows, cols)


def pairs_from_edges(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Unique pairs ``(j, k)``, ``j < k`` `(P, 2)` int, sorted, of the undirected edges
    ``rows[i] -- cols[i]`` (self loops dropped): e.g. each node to its nearest along a
    surface, symmetrised."""
    return _unique_pairs(np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64))


def face_adjacent_pairs(cells: np.ndarray) -> np.ndarray:
    """Pairs of occupied grid cells (integer coordinates `(n, 3)`) that share a face."""
    lookup = {tuple(c): i for i, c in enumerate(np.asarray(cells).tolist())}
    rows, cols = [], []
    for i, c in enumerate(np.asarray(cells).tolist()):
        for axis in range(3):
            nb = list(c)
            nb[axis] += 1
            j = lookup.get(tuple(nb))
            if j is not None:
                rows.append(i)
                cols.append(j)
    return _unique_pairs(np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64))


def _unique_pairs(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    pairs = np.stack([np.minimum(rows, cols), np.maximum(rows, cols)], axis=1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    return np.unique(pairs, axis=0).astype(np.int64)


def connected_components(num_nodes: int, pairs: np.ndarray) -> int:
    """Number of connected components of the graph on ``num_nodes`` nodes."""
    if num_nodes == 0:
        return 0
    adj = scipy.sparse.coo_matrix(
        (np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(num_nodes, num_nodes)
    )
    return int(scipy.sparse.csgraph.connected_components(adj, directed=False)[0])
