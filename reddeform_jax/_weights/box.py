"""Moments of axis-aligned boxes and of their disjoint unions (Botsch et al., paper eq. 2-4).

A cubic cell ``C_j = {x : |x - g_j|_inf <= h_j}`` has mass ``(2 h_j)^3``, mean ``g_j`` and
covariance ``h_j^2 / 3 I`` (a uniform interval of width ``2h`` has variance ``(2h)^2 / 12``).
Cells of a grid overlap only on faces (measure zero), so the moments of a union of cells are
the sums of the cells' moments (`combine_densities`). The intersection of two boxes is a box.

The pair weight of Botsch et al. is ``w_jk = (area of the shared face) / (sum of the
distances from the two centres to that face)`` (`face_weight`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import scipy.sparse
from jaxtyping import Array, Float

from .density import Density, isotropic_density


def cube_density(centres: Float[Array, "n 3"], half_edge: Float[Array, " n"]) -> Density:
    """Moments of the indicator of each cube: `(n,)` terms."""
    return isotropic_density((2.0 * half_edge) ** 3, centres, half_edge / jnp.sqrt(3.0))


def box_intersection(g_j, h_j, g_k, h_k):
    """Centre `(T, 3)` and half extents `(T, 3)` (zero when empty) of ``C_j ∩ C_k``."""
    lo = jnp.maximum(g_j - h_j[:, None], g_k - h_k[:, None])
    hi = jnp.minimum(g_j + h_j[:, None], g_k + h_k[:, None])
    return 0.5 * (lo + hi), 0.5 * jnp.maximum(hi - lo, 0.0)


def box_density(centre: Float[Array, "T 3"], half: Float[Array, "T 3"]) -> Density:
    """Moments of the indicator of axis-aligned boxes: covariance ``diag(half^2 / 3)``."""
    mass = jnp.prod(2.0 * half, axis=-1)
    std = half / jnp.sqrt(3.0)
    chol = std[:, :, None] * jnp.eye(3, dtype=centre.dtype)
    return Density(mass, centre, chol**2, chol)


def face_weight(g_j, g_k, h_j, h_k) -> Float[Array, " T"]:
    """Botsch et al.'s ``w_jk`` for face-adjacent cubes: shared face area / ``(h_j + h_k)``.

    The face's normal is the axis of largest centre offset; the face is the overlap of the
    two cubes' extents along the other two axes.
    """
    _, half = box_intersection(g_j, h_j, g_k, h_k)
    normal = jnp.argmax(jnp.abs(g_k - g_j), axis=-1)
    tangential = jnp.arange(3)[None, :] != normal[:, None]
    area = jnp.prod(jnp.where(tangential, 2.0 * half, 1.0), axis=-1)
    return area / (h_j + h_k)


def common_cells(num_nodes: int, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cells of ``V_j ∩ V_k`` for every pair, as padded indices `(P, B)` and a mask.

    ``V_j = C_j ∪ (∪_{k in N(j)} C_k)`` is cell j with its neighbours (the paper's "total
    neighbouring volume", taken closed so that ``C_j, C_k ⊂ V_j ∩ V_k``, as eq. 2 has it).
    Since cells overlap only on faces, ``V_j ∩ V_k`` is the union of the cells in
    ``N̄(j) ∩ N̄(k)``; on a cubic grid that is exactly ``{j, k}`` (the grid graph has no
    triangles), so eq. 4 equals eq. 2 there.
    """
    pairs = np.asarray(pairs, dtype=np.int64)
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int64), np.zeros((0, 2), bool)
    ones = np.ones(len(pairs))
    adj = scipy.sparse.coo_matrix(
        (np.concatenate([ones, ones]), (np.concatenate(pairs.T[::-1]), np.concatenate(pairs.T))),
        shape=(num_nodes, num_nodes),
    ).tocsr()
    adj = (adj + scipy.sparse.identity(num_nodes, format="csr")).astype(bool).astype(np.int8)
    common = adj[pairs[:, 0]].multiply(adj[pairs[:, 1]]).tocsr()
    counts = np.diff(common.indptr)
    width = int(counts.max())
    idx = np.zeros((len(pairs), width), np.int64)
    mask = np.arange(width)[None, :] < counts[:, None]
    idx[mask] = common.indices
    return idx, mask
