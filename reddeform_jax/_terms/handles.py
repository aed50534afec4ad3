"""The handle constraint term (paper eq. 8) and its hand-derived derivatives (design.md §4).

``E_con = lambda sum_l |D(u_l) - u'_l|^2`` with residual ``sqrt(lambda) (D(u_l) - u'_l)``,
three numbers per handle point, touching only the K nodes that support ``u_l``: a
`PointTerm` without point weights or projector (`Handles` is that class).

Derivatives are written for a *left* increment of every node's transform, in two
parametrisations of the linearised motion ``A_j`` applied after ``T_j``:

- node-centred (what the solvers use): ``A_j(y) = y + v_j + omega_j x (y - p_j)`` with
  ``p_j = T_j(g_j)``; then ``dD(u)/d(v_j, omega_j) = phi_j(u) [ I | -[T_j(u) - p_j]x ]``;
- the paper's world-origin form (§5): ``A_j(y) = y + cbar_j + c_j x y``; then
  ``dD(u)/d(cbar_j, c_j) = phi_j(u) [ I | -[T_j(u)]x ]``.

At the identity pose the gradients of ``|u' - D(u)|^2`` reduce to the paper's §6
expressions ``-2 w_j (u' - D(u))`` and ``-2 w_j u x (u' - D(u))``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._geometry.rigid import RigidTransforms, matrix_to_quat_wxyz
from .cliques import (
    CliquePairs as CliquePairs,
    HandleGram as HandleGram,
    handle_groups as handle_groups,
)
from .points import PointTerm, target_moments as target_moments
from .term import point_block as point_block

# Handle points are a point term: `Handles(sources, targets, binding, weight, cliques)`.
Handles = PointTerm


def constraint_residuals(handles: PointTerm, nodes, transforms: RigidTransforms):
    """``sqrt(lambda) (D(u_l) - u'_l)``: `(L, 3)`."""
    return handles.residuals(nodes, transforms)


def fitted_start(handles: PointTerm, nodes: Float[Array, "n 3"]) -> RigidTransforms:
    """The start of a solve from rest: every node that supports handles at the rigid
    motion that best moves them (weighted by ``phi_j(u_l)``) to their targets, every other
    node at the identity.

    Per node a weighted Kabsch fit: ``R_j`` is the rotation nearest the cross-covariance
    ``sum_l phi_j(u_l) (u'_l - ubar'_j)(u_l - ubar_j)^T + mu_j I``, and ``t_j`` takes the
    weighted mean ``ubar_j`` to ``ubar'_j``. ``mu_j`` (1e-3 of the handles' spread, plus a
    floor for a node under one handle point) picks the smallest rotation among those the
    handles leave undetermined (a node under one point, or collinear points) instead of
    an arbitrary one. From the identity, a far-moved group of handles makes the first
    linearised steps over-rotate the nodes under it, which later steps must undo (10k
    nodes, the scaling benchmark's bend: 11 steps from the identity, 7 from here).
    """
    n = nodes.shape[0]
    idx = handles.binding.indices.reshape(-1)
    w = handles.binding.weights.reshape(-1)
    k = handles.binding.indices.shape[1]
    u = jnp.repeat(handles.sources, k, axis=0)
    v = jnp.repeat(handles.targets, k, axis=0)
    total = lambda x: jax.ops.segment_sum(x, idx, num_segments=n)
    mass = total(w)
    has = mass > 0
    safe = jnp.where(has, mass, 1.0)[:, None]
    u_bar, v_bar = total(w[:, None] * u) / safe, total(w[:, None] * v) / safe
    du, dv = u - u_bar[idx], v - v_bar[idx]
    cross = total(w[:, None, None] * dv[:, :, None] * du[:, None, :])
    spread = total(w * jnp.sum(du**2, axis=-1))
    floor = jnp.finfo(nodes.dtype).eps * mass  # normalised units: the spread is O(1)
    eye = jnp.eye(3, dtype=nodes.dtype)
    cross = cross + (1e-3 * spread + floor)[:, None, None] * eye
    left, _, right = jnp.linalg.svd(cross)
    # The nearest rotation, not a reflection: flip the least singular direction.
    left = left.at[:, :, 2].multiply(jnp.sign(jnp.linalg.det(left @ right))[:, None])
    rotation = jnp.where(has[:, None, None], left @ right, eye)
    # T_j(x) = R_j (x - g_j) + g_j + t_j takes u_bar to v_bar.
    moved = jnp.einsum("nab,nb->na", rotation, u_bar - nodes) + nodes
    translation = jnp.where(has[:, None], v_bar - moved, 0.0)
    return RigidTransforms(matrix_to_quat_wxyz(rotation), translation)


def constraint_jacobian_blocks(
    handles: PointTerm, nodes, transforms: RigidTransforms, *, frame: str = "node"
) -> Float[Array, "L K 3 6"]:
    """Blocks ``d r_l / d(increment of node indices[l, k])`` of the residuals
    (`PointTerm.jacobian_blocks`).

    ``frame="node"``: increments ``(v, omega)`` about the current node centre ``p_j``;
    ``frame="world"``: the paper's ``(cbar, c)`` about the world origin.
    """
    return handles.jacobian_blocks(nodes, transforms, frame=frame)


def paper_identity_gradients(handles: PointTerm):
    """The paper's §6 gradients of ``sum_l |u'_l - D(u_l)|^2`` at the identity pose, per
    node: ``(d/d cbar_j, d/d c_j)`` `(n_used, 3)` each, as `(L, K, 3)` contributions.

    ``d/d cbar_j = -2 w_j (u' - D(u))`` and ``d/d c_j = -2 w_j u x (u' - D(u))`` with
    ``D(u) = u`` at the identity.
    """
    phi = handles.binding.weights[..., None]
    miss = (handles.targets - handles.sources)[:, None, :]
    d_cbar = -2.0 * phi * miss
    d_c = -2.0 * phi * jnp.cross(handles.sources[:, None, :], miss)
    return d_cbar, d_c
