"""Distances along a surface: Dijkstra on the mesh's edges (numpy/scipy, at model
construction).

**What "geodesic" means here.** The length of the shortest path in the graph of the mesh's
edges and of the unfolded diagonals across them (below), found by
`scipy.sparse.csgraph.dijkstra`. Exact polyhedral geodesics (MMP / Chen-Han, as in the
``pygeodesic`` or ``potpourri3d`` libraries) or the heat method would be closer to the true
surface distance, but they are one more compiled dependency, and nothing here needs that
accuracy: a model only asks which nodes are near a point *on the surface*, so that parts
that touch in space but not along the surface are not joined. Paths along edges alone
overestimate the surface distance by zig-zagging (8.5% on average on an icosphere, 23% at
worst; up to sqrt 2 on a grid cut along one diagonal, across the other); the graph here
also holds, for every edge between two triangles, the straight unfolded segment joining
their opposite vertices, which brings that to 1.7% on average (5% at worst) on an
icosphere, and on a flat grid to at most 8.2% (``cos 22.5 + (sqrt 2 - 1) sin 22.5``, exact
along the axes and both diagonals). That shifts widths and neighbour ranks by as much,
never across a gap.

Costs: farthest-point sampling runs one Dijkstra per new sample, limited to the current
covering radius (only the vertices that the new sample can claim are searched, about
N / i at step i); the k nearest sources of every vertex come from Dijkstra runs limited
to a radius that grows until every vertex has found its k, chunked so that no
(sources, N) matrix is held at once. Neither searches all pairs, though scipy returns each
source's distances as a full row of N (a fill and a scan of n N numbers in all, cheap
beside the search). Measured on 2 shared CPU cores, 200 nodes: the bunny (3.5k vertices)
builds in 0.08 s (0.03 s in Euclidean distance), the armadillo (43k) in 1.6 s (0.3 s),
the skull (50k) in 1.3 s (0.35 s).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial

# Entries of one chunk of the (sources, N) distance matrix of a limited Dijkstra (32 MiB).
_CHUNK_ELEMENTS = 2**22


def check_faces(faces, num_vertices: int) -> np.ndarray:
    """``faces`` as an `(F, 3)` int64 array of vertex indices in ``0 .. num_vertices-1``;
    `None` or an empty array gives `(0, 3)` (a point cloud). Raises `ValueError` naming
    what is wrong (shape, NaN, non-integer or out-of-range entries)."""
    if faces is None:
        return np.zeros((0, 3), dtype=np.int64)
    try:
        arr = np.asarray(faces)
    except Exception as e:  # ragged lists and the like
        raise ValueError(f"faces must be an (F, 3) array of vertex indices: {e}") from None
    if arr.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    ):
        raise ValueError(f"faces must be an array of vertex indices, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3) (triangles), got {arr.shape}")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)):
            raise ValueError("faces contain NaN or inf")
        if not np.all(arr == np.round(arr)):
            raise ValueError("faces must hold integer vertex indices, got fractions")
    arr = arr.astype(np.int64)
    bad = (arr < 0) | (arr >= num_vertices)
    if np.any(bad):
        row = int(np.flatnonzero(bad.any(axis=1))[0])
        raise ValueError(
            f"faces index vertices out of range 0..{num_vertices - 1}: {int(bad.sum())} "
            f"entries (first: face {row}, {arr[row].tolist()})"
        )
    return arr


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """`(N,)` each vertex's share of the surface: a third of the area of every triangle it
    belongs to (0 for a vertex that no face uses). They sum to the surface's area."""
    v = np.asarray(vertices, dtype=np.float64)
    a, b, c = (v[faces[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    return np.bincount(faces.reshape(-1), np.repeat(area / 3.0, 3), minlength=len(v))


def edge_graph(vertices: np.ndarray, faces: np.ndarray) -> scipy.sparse.csr_matrix:
    """The mesh's edges, and the unfolded diagonals across them, as a symmetric sparse
    `(N, N)` matrix of lengths.

    A diagonal joins the two vertices opposite an edge shared by two triangles, with the
    length of the straight line between them once the two triangles are unfolded into one
    plane, where that line crosses the shared edge (a convex pair): an exact path on the
    surface that an edge path would zig-zag around. ``faces`` `(F, 3)` index the rows of
    ``vertices`` `(N, 3)`, which must be distinct (weld duplicates first).
    """
    v = np.asarray(vertices, dtype=np.float64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    opposite = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
    key = np.sort(e, axis=1)
    rows, cols = [key[:, 0]], [key[:, 1]]
    lengths = [np.linalg.norm(v[key[:, 0]] - v[key[:, 1]], axis=1)]
    # Edges in exactly two triangles (manifold, interior): pair up their opposite vertices.
    _, inverse, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(inverse, kind="stable")
    first = np.flatnonzero(count[inverse[order]] == 2)[::2]
    one, two = order[first], order[first + 1]
    a, b, c, d = key[one, 0], key[one, 1], opposite[one], opposite[two]
    ab = np.linalg.norm(v[b] - v[a], axis=1)
    ok = (ab > 0) & (c != d)
    # In the plane of the unfolding: a at 0, b at (ab, 0), c above the axis, d below.
    def place(p):
        w = v[p] - v[a]
        x = np.einsum("ij,ij->i", w, v[b] - v[a]) / np.where(ok, ab, 1.0)
        return x, np.sqrt(np.maximum(np.einsum("ij,ij->i", w, w) - x * x, 0.0))
    cx, cy = place(c)
    dx, dy = place(d)
    h = cy + dy
    cross = cx + (dx - cx) * cy / np.where(h > 0, h, 1.0)  # where cd meets the axis
    ok &= (h > 0) & (cross > 0) & (cross < ab)
    rows.append(c[ok])
    cols.append(d[ok])
    lengths.append(np.hypot(cx - dx, h)[ok])
    return _symmetric(len(v), np.concatenate(rows), np.concatenate(cols),
                      np.concatenate(lengths))


def knn_graph(points: np.ndarray, k: int) -> scipy.sparse.csr_matrix:
    """The stand-in for a surface when there are no faces: each point joined to its ``k``
    nearest (Euclidean, symmetric union), weighted by length; ``points`` distinct."""
    n = len(points)
    k = min(k, n - 1)
    if k <= 0:
        return scipy.sparse.csr_matrix((n, n))
    _, idx = scipy.spatial.cKDTree(points).query(points, k=k + 1)
    rows = np.repeat(np.arange(n), k)
    cols = idx[:, 1:].reshape(-1)
    return _symmetric(n, rows, cols, np.linalg.norm(points[rows] - points[cols], axis=1))


def _symmetric(n, rows, cols, lengths) -> scipy.sparse.csr_matrix:
    """Undirected edges (the shortest of repeated ones, no self loops) as a csr matrix."""
    lo, hi = np.minimum(rows, cols), np.maximum(rows, cols)
    keep = lo != hi
    lo, hi, lengths = lo[keep], hi[keep], lengths[keep]
    order = np.lexsort((lengths, hi, lo))
    lo, hi, lengths = lo[order], hi[order], lengths[order]
    first = np.ones(len(lo), dtype=bool)
    first[1:] = (lo[1:] != lo[:-1]) | (hi[1:] != hi[:-1])
    lo, hi, lengths = lo[first], hi[first], lengths[first]
    both = (np.concatenate([lo, hi]), np.concatenate([hi, lo]))
    return scipy.sparse.csr_matrix((np.concatenate([lengths, lengths]), both), shape=(n, n))


def components(graph) -> tuple[int, np.ndarray]:
    """Number of connected components and the `(N,)` label of every vertex."""
    num, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    return int(num), labels


def dijkstra(graph, sources, limit: float = np.inf) -> np.ndarray:
    """Edge-path distances `(len(sources), N)` from each source, ``inf`` beyond ``limit``."""
    return scipy.sparse.csgraph.dijkstra(graph, directed=True, indices=sources, limit=limit)


def farthest_point_sampling(graph, num: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``num`` vertex indices chosen greedily, each the farthest in edge-path distance from
    those chosen so far, and the final distance `(N,)` of every vertex to its nearest
    chosen one (its maximum is the covering radius).

    Deterministic for a seed (the seed picks the first vertex, as Euclidean sampling does).
    A vertex that no chosen vertex reaches is at distance ``inf``, the farthest of all, so
    every connected component gets a sample before any gets a second.

    Each step is the multi-source Dijkstra (``min_only``) of all samples so far, updated
    incrementally: a Dijkstra from the new sample limited to the current covering radius
    (nothing farther can change), whose ball shrinks as the samples fill the surface.
    """
    n = graph.shape[0]
    rng = np.random.default_rng(seed)
    chosen = np.empty(num, dtype=np.int64)
    chosen[0] = rng.integers(n)
    dist = dijkstra(graph, chosen[0])
    for i in range(1, num):
        far = int(np.argmax(dist))
        chosen[i] = far
        np.minimum(dist, dijkstra(graph, far, limit=dist[far]), out=dist)
    return chosen, dist


def voronoi(graph, sources) -> tuple[np.ndarray, np.ndarray]:
    """Every vertex's distance to its nearest source and that source's position in
    ``sources`` (-1 where none is reachable): one multi-source Dijkstra."""
    sources = np.asarray(sources, dtype=np.int64)
    dist, _, owner = scipy.sparse.csgraph.dijkstra(
        graph, directed=True, indices=sources, min_only=True, return_predecessors=True
    )
    pos = np.full(graph.shape[0], -1, dtype=np.int64)
    pos[sources] = np.arange(len(sources))
    return dist, np.where(owner >= 0, pos[np.maximum(owner, 0)], -1)


def nearest_sources(
    graph, sources: np.ndarray, k: int, radius: float, targets: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest ``sources`` of every vertex in edge-path distance, nearest first
    (of the vertices ``targets`` alone, where given: their rows are all that is merged).

    Returns positions in ``sources`` `(N, k)` (-1 where the vertex's component holds fewer
    than ``k`` sources) and their distances `(N, k)` (``inf`` there); equal distances are
    ordered by position.

    Dijkstra from every source limited to ``radius``, a chunk of sources at a time, each
    chunk's distances merged into a running k smallest per vertex. Where a vertex has found
    fewer sources than its component holds (up to ``k``), the radius doubles and only the
    sources within it of such a vertex run again (found by one multi-source Dijkstra from
    those vertices).
    """
    sources = np.asarray(sources, dtype=np.int64)
    n, m = graph.shape[0], len(sources)
    rows = np.arange(n) if targets is None else np.asarray(targets, dtype=np.int64)
    _, labels = components(graph)
    per_component = np.bincount(labels[sources], minlength=labels.max() + 1)
    want = np.minimum(k, per_component[labels[rows]])
    chunk = max(1, _CHUNK_ELEMENTS // max(n, 1))
    best_d = np.full((len(rows), k), np.inf)
    best_i = np.full((len(rows), k), -1, dtype=np.int64)
    active = np.arange(m)
    limit = float(radius) if radius > 0 else np.inf
    while True:
        stale = np.isin(best_i, active)  # these sources run again, farther
        best_d[stale], best_i[stale] = np.inf, -1
        for start in range(0, len(active), chunk):
            part = active[start:start + chunk]
            reached = dijkstra(graph, sources[part], limit=limit)
            d = np.concatenate([best_d, (reached if targets is None else reached[:, rows]).T], 1)
            i = np.concatenate([best_i, np.broadcast_to(part, (len(rows), len(part)))], 1)
            keep = np.argpartition(d, k - 1, axis=1)[:, :k]
            best_d = np.take_along_axis(d, keep, 1)
            best_i = np.take_along_axis(i, keep, 1)
        short = np.flatnonzero(np.sum(np.isfinite(best_d), axis=1) < want)
        if len(short) == 0 or not np.isfinite(limit):
            break
        limit *= 2.0
        reach = scipy.sparse.csgraph.dijkstra(
            graph, directed=True, indices=rows[short], limit=limit, min_only=True
        )
        active = np.flatnonzero(np.isfinite(reach[sources]))
    best_i[~np.isfinite(best_d)] = -1
    order = np.lexsort((np.where(best_i < 0, m, best_i), best_d), axis=1)
    return np.take_along_axis(best_i, order, 1), np.take_along_axis(best_d, order, 1)
