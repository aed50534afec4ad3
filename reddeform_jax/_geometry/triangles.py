"""The closest point of a triangle mesh: which face, and where on it.

- `closest_barycentric`: the barycentric coordinates `(N, 3)` of the point of a triangle
  closest to a point (the region test of Ericson, *Real-Time Collision Detection* §5.1.5),
  in numpy or in JAX, differentiable in the point and continuous everywhere: where two
  regions meet they give the same answer.
- `FaceSearch`: the face of a mesh closest to every point, exact, on the host: a KD-tree of
  samples on the faces proposes candidates, and a bound proves them (`FaceSearch`); points
  the first candidates do not prove are searched again with more.
- `LastQuery`: a host function for `jax.pure_callback` (the search from inside a trace)
  that remembers its last query, so that a compiled function called again with the same
  points skips the search.

Ties (a point equally near two faces, such as one on a shared edge) go to either face;
`closest_barycentric` makes the choice harmless where the faces share the closest point.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import scipy.spatial
from jaxtyping import ArrayLike

# Candidate faces proposed per point before the bound is checked.
_CANDIDATES = 8


def closest_barycentric(corners, points, xp=jnp):
    """Barycentric coordinates `(N, 3)` (non-negative, summing to 1) of the point of each
    triangle ``corners`` `(N, 3, 3)` (its corners ``a, b, c``) closest to ``points`` `(N, 3)`.

    ``xp`` is `jax.numpy` (default; differentiable, with no NaN in the derivative of a
    degenerate triangle) or `numpy`. A degenerate triangle (collinear or coincident corners)
    is treated through its edges and corners, which the region tests reach first.
    """
    a, b, c = corners[..., 0, :], corners[..., 1, :], corners[..., 2, :]
    dot = lambda u, v: xp.sum(u * v, axis=-1)
    ab, ac = b - a, c - a
    ap, bp, cp = points - a, points - b, points - c
    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4

    def ratio(num, den):  # a selected region always has den > 0; elsewhere a safe 0
        ok = den > 0
        return xp.where(ok, num, 0.0) / xp.where(ok, den, 1.0)

    one, zero = xp.ones_like(d1), xp.zeros_like(d1)
    v_ab = ratio(d1, d1 - d3)  # on edge ab
    w_ac = ratio(d2, d2 - d6)  # on edge ac
    w_bc = ratio(d4 - d3, (d4 - d3) + (d5 - d6))  # on edge bc
    inner = va + vb + vc
    v_in, w_in = ratio(vb, inner), ratio(vc, inner)

    # The regions, in the order the tests take them (the first that holds wins). An edge
    # of length 0 has no region of its own (its tests hold trivially): its ends' do.
    regions = [
        ((d1 <= 0) & (d2 <= 0), (one, zero, zero)),
        ((d3 >= 0) & (d4 <= d3), (zero, one, zero)),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0) & (d1 - d3 > 0), (1 - v_ab, v_ab, zero)),
        ((d6 >= 0) & (d5 <= d6), (zero, zero, one)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0) & (d2 - d6 > 0), (1 - w_ac, zero, w_ac)),
        ((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0) & ((d4 - d3) + (d5 - d6) > 0),
         (zero, 1 - w_bc, w_bc)),
    ]
    out = (1 - v_in - w_in, v_in, w_in)
    for holds, coords in reversed(regions):
        out = tuple(xp.where(holds, u, o) for u, o in zip(coords, out))
    return xp.stack(out, axis=-1)


def _distances(vertices, faces, points, candidates):
    """Squared distances `(N, C)` from each point to its candidate faces `(N, C)`."""
    corners = vertices[faces[candidates]]  # (N, C, 3, 3)
    x = np.broadcast_to(points[:, None, :], candidates.shape + (3,))
    beta = closest_barycentric(corners, x, np)
    closest = np.einsum("ncv,ncvd->ncd", beta, corners)
    return np.sum((closest - x) ** 2, axis=-1)


class FaceSearch:
    """The exact closest-face search of one mesh (host code), with its KD-tree of samples.

    ``vertices`` `(V, 3)` float, ``faces`` `(F, 3)` int (at least one face). Calling it with
    ``points`` `(N, 3)` gives the closest face of each, `(N,)` int32.

    Every face holds samples such that each of its points lies within ``h`` of one: its
    centroid where the face's corners lie within ``h`` of it, else the corners of a grid of
    sub-triangles with edges of at most ``h``; ``h`` is the 90th percentile of the faces'
    centroid-to-corner distances, so a mesh with a few large faces keeps a tight bound.
    A face none of whose samples lies nearer than ``r`` is at least ``r - h`` away.

    A face found within ``1e-12`` of the mesh's extent of a point is taken without proof:
    a point on the surface rarely needs more than the first candidates.

    A point that is one of the mesh's vertices takes a face of that vertex at once (its
    closest point is the vertex itself, on every face around it): the common case of a
    mesh's own vertices and of handles given as vertex positions skips the search.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        corners = self.vertices[self.faces]
        centroids = corners.mean(axis=1)
        reach = np.linalg.norm(corners - centroids[:, None], axis=-1).max(axis=1)
        self.h = h = max(float(np.quantile(reach, 0.9)), 1e-300)
        samples, owner = [centroids[reach <= h]], [np.flatnonzero(reach <= h)]
        edges = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=-1).max(axis=1)
        large = np.flatnonzero(reach > h)
        steps = np.ceil(edges[large] / h).astype(np.int64)
        for m in np.unique(steps):  # faces of one grid size together
            which = large[steps == m]
            i, j = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")
            keep = i + j <= m
            beta = np.stack([m - i[keep] - j[keep], i[keep], j[keep]], axis=1) / m
            grid = np.einsum("sv,fvd->fsd", beta, corners[which])
            samples.append(grid.reshape(-1, 3))
            owner.append(np.repeat(which, len(beta)))
        self.tie = 1e-12 * float(np.ptp(self.vertices, axis=0).max(initial=0.0))
        self.owner = np.concatenate(owner)
        self.tree = scipy.spatial.cKDTree(np.concatenate(samples))
        self.vertex_tree = scipy.spatial.cKDTree(self.vertices)
        self.vertex_face = np.full(len(self.vertices), -1, dtype=np.int64)
        self.vertex_face[self.faces.reshape(-1)] = np.repeat(np.arange(len(self.faces)), 3)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.zeros(len(x), dtype=np.int32)
        for start in range(0, len(x), 4096):  # bounded memory: a block of points at a time
            out[start:start + 4096] = self._block(x[start:start + 4096])
        return out

    def _block(self, x: np.ndarray) -> np.ndarray:
        num_samples = len(self.owner)
        face = np.zeros(len(x), dtype=np.int32)
        gap, vertex = self.vertex_tree.query(x, workers=-1)
        at_vertex = (gap == 0) & (self.vertex_face[vertex] >= 0)
        face[at_vertex] = self.vertex_face[vertex[at_vertex]]
        todo = np.flatnonzero(~at_vertex)
        k = min(_CANDIDATES, num_samples)
        while len(todo):
            far, near = self.tree.query(x[todo], k=k, workers=-1)
            far, near = far.reshape(len(todo), k), near.reshape(len(todo), k)
            cand = self.owner[near]
            d2 = _distances(self.vertices, self.faces, x[todo], cand)
            best = np.argmin(d2, axis=1)
            rows = np.arange(len(todo))
            face[todo] = cand[rows, best]
            dist = np.sqrt(d2[rows, best])
            # A face within `tie` (1e-12 of the mesh's extent) is as close as any: the
            # binding is continuous across the faces it could otherwise take.
            proved = (k == num_samples) | (dist <= far[:, -1] - self.h) | (dist <= self.tie)
            todo = todo[~proved]
            k = min(4 * k, num_samples)
        return face

class LastQuery:
    """A host function of points, for `jax.pure_callback`, that answers a repeated query
    from its memory: ``fn(points)`` for points `(..., N, 3)` (a tuple of arrays or one),
    computed again only when the points change. It keeps copies of the points and the
    answer (the buffers it is handed are not its own); one instance belongs to one traced
    call site."""

    def __init__(self, fn: Callable):
        self.fn = fn
        self._last = None  # (points, answer); replaced whole, so reads are atomic

    def __call__(self, points: ArrayLike):
        points = np.asarray(points)
        last = self._last
        if last is not None and np.array_equal(last[0], points):
            return last[1]
        out = self.fn(points)
        self._last = (np.array(points), jax.tree_util.tree_map(np.copy, out))
        return out

