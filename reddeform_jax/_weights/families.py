"""Weight families ``w_j(x)`` and the sparse top-K binding of points to nodes (design.md §2).

Every family is written as a function of the per-node width ``sigma_j`` and of the point's
offset from the node, so that it is differentiable in the points, the node positions and
the widths. What ``sigma`` means depends on the family:

- `gaussian`: ``exp(-|x-g_j|^2 / 2 sigma_j^2)``; ``sigma_j`` is the standard deviation.
- `wendland`: ``(1-r)^4 (4r+1)`` with ``r = |x-g_j| / sigma_j``; ``sigma_j`` is the
  support radius ``h_j``.
- `embedded`: ``(1 - |x-g_j| / d_max(x))^2`` (Sumner et al.), ``d_max(x)`` the distance
  from x to its (K+1)-th nearest node; ``sigma_j`` is not used by the weight.
- `cells`: ``1`` inside the cube ``|x-g_j|_inf <= sigma_j``, else 0; ``sigma_j`` is the
  half edge of the cell.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

# The neighbour search has its own module; importers of this one find it here too.
from .._geometry.neighbours import nearest_nodes as nearest_nodes

WEIGHT_FAMILIES = ("gaussian", "wendland", "embedded", "cells")


def _safe_norm(d: Float[Array, "... 3"]) -> Float[Array, "..."]:
    # Gradient of |d| is NaN at d = 0; evaluate sqrt only where it is positive.
    d2 = jnp.sum(d * d, axis=-1)
    pos = d2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, d2, 1.0)), 0.0)


def gaussian(offset: Float[Array, "... 3"], sigma: Float[Array, "..."]):
    """``exp(-|offset|^2 / 2 sigma^2)``."""
    return jnp.exp(-jnp.sum(offset**2, axis=-1) / (2.0 * sigma**2))


def wendland(offset: Float[Array, "... 3"], radius: Float[Array, "..."]):
    """Wendland's C2 function ``(1-r)^4 (4r+1)`` for ``r = |offset| / radius < 1``, else 0."""
    r = jnp.minimum(_safe_norm(offset) / radius, 1.0)
    return (1.0 - r) ** 4 * (4.0 * r + 1.0)


def embedded(offset: Float[Array, "... 3"], d_max: Float[Array, "..."]):
    """Sumner et al.'s ``(1 - |offset| / d_max)^2``, clamped at 0 beyond ``d_max``."""
    return jnp.maximum(1.0 - _safe_norm(offset) / d_max, 0.0) ** 2


def cell_indicator(offset: Float[Array, "... 3"], half_size: Float[Array, "..."]):
    """``1`` where ``max_i |offset_i| <= half_size`` (closed cube), else ``0``."""
    inside = jnp.max(jnp.abs(offset), axis=-1) <= half_size
    return inside.astype(offset.dtype)


class Binding(eqx.Module):
    """Points bound to their K supporting nodes, computed once per point set.

    **Fields:**
    - `indices`: `(N, K)` int, the nodes that support each point (nearest first).
    - `weights`: `(N, K)` normalised weights ``phi_j(x) = w_j(x) / sum_k w_k(x)``; each row
      sums to 1. Differentiable in the points and in the model's ``nodes`` and ``sigma``.
    - `raw_sum`: `(N,)` the un-normalised ``sum_k w_k(x)`` (0 means "outside every support").
    """

    indices: Int[Array, "N K"]
    weights: Float[Array, "N K"]
    raw_sum: Float[Array, " N"]


def raw_weights(weight, nodes, sigma, points, indices, d_max=None):
    """Un-normalised ``w_j(x)`` for ``j`` in ``indices``: `(N, K)`."""
    offset = points[:, None, :] - nodes[indices]
    width = sigma[indices]
    if weight == "gaussian":
        return gaussian(offset, width)
    if weight == "wendland":
        return wendland(offset, width)
    if weight == "embedded":
        return embedded(offset, d_max[:, None])
    if weight == "cells":
        return cell_indicator(offset, width)
    raise ValueError(f"unknown weight {weight!r}; choose one of {WEIGHT_FAMILIES}")


def support_size(weight: str, k_support: int, num_nodes: int) -> int:
    """How many nearest nodes `bind` looks up per point (one more for Sumner's ``d_max``)."""
    k = min(k_support, num_nodes)
    return min(k + 1, num_nodes) if weight == "embedded" else k


def bind(weight: str, nodes, sigma, points, k_support: int, indices=None) -> Binding:
    """Bind ``points`` `(N, 3)` to their ``k_support`` nearest nodes with normalised weights.

    Cost O(N K) to evaluate (plus the neighbour search, skipped when ``indices`` `(N, k)`
    from `nearest_nodes` with ``k = support_size(...)`` are given); the result is reused by
    every deformation of the same points.
    """
    n = nodes.shape[0]
    k = min(k_support, n)
    if indices is None:
        indices = nearest_nodes(nodes, points, support_size(weight, k_support, n))
    idx, d_max = indices, None
    if weight == "embedded":
        # Sumner's d_max: distance to the (K+1)-th nearest node. A model of exactly K
        # nodes has none: the K-th, scaled, and at least that node's width (else a point
        # at the only node of a one-node model would have d_max = 0 and no weight).
        idx = indices[:, :k]
        d_max = _safe_norm(nodes[indices[:, -1]] - points)
        if k == n:
            d_max = jnp.maximum(1.5 * d_max, sigma[indices[:, -1]])
    w = raw_weights(weight, nodes, sigma, points, idx, d_max)
    total = jnp.sum(w, axis=-1)
    safe = jnp.where(total > 0, total, 1.0)
    return Binding(idx, w / safe[:, None], total)
