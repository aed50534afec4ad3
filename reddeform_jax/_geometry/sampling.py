"""Node placement: farthest-point sampling and voxel grids (numpy, at model construction)."""

from __future__ import annotations

import numpy as np


def farthest_point_sampling(points: np.ndarray, num: int, seed: int = 0) -> np.ndarray:
    """Indices of ``num`` points chosen greedily, each the farthest from those chosen so far.

    Deterministic for a seed (the seed picks the first point). O(N num) time, O(N) memory.
    Consecutive chosen points are never closer than the final covering radius, so every
    input point lies within that radius of a chosen one.
    """
    points = np.asarray(points, dtype=np.float64)
    rng = np.random.default_rng(seed)
    chosen = np.empty(num, dtype=np.int64)
    chosen[0] = rng.integers(len(points))
    # Coordinates as rows, and every step's arrays preallocated: a row-wise sum over
    # `(N, 3)` and its temporaries cost 5-11x the time (43k points, 300 of them: 405 ->
    # 37 ms), for the same sums in the same order.
    cols = np.ascontiguousarray(points.T)
    diff = np.empty_like(cols)
    dist2 = np.empty(len(points))
    new = np.empty(len(points))

    def squared_distances(i: int, out: np.ndarray) -> None:
        np.subtract(cols, cols[:, i : i + 1], out=diff)
        np.multiply(diff, diff, out=diff)
        np.add(diff[0], diff[1], out=out)
        np.add(out, diff[2], out=out)

    squared_distances(int(chosen[0]), dist2)
    for i in range(1, num):
        far = int(np.argmax(dist2))
        chosen[i] = far
        squared_distances(far, new)
        np.minimum(dist2, new, out=dist2)
    return chosen


def voxel_cells(points: np.ndarray, num: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Cubic cells of one edge length covering ``points``, about ``num`` of them occupied.

    Returns the integer grid coordinates `(n, 3)` of the occupied cells (sorted, unique),
    their centres `(n, 3)` and the edge length. The edge is found by bisection on the
    occupied-cell count, so ``n`` is as close to ``num`` as the grid allows (not exactly
    ``num``).
    """
    points = np.asarray(points, dtype=np.float64)
    lo = points.min(axis=0)
    extent = float(np.max(points.max(axis=0) - lo))
    extent = extent if extent > 0 else 1.0

    def occupied(edge):
        # Shift by half an edge so that points on the bounding box faces sit inside cells.
        return np.unique(np.floor((points - lo) / edge + 0.5).astype(np.int64), axis=0)

    small, large = extent * 1e-4, extent * 2.0
    for _ in range(60):
        mid = np.sqrt(small * large)
        if len(occupied(mid)) > num:
            small = mid
        else:
            large = mid
    cells = occupied(large)
    return cells, lo + cells * large, large
