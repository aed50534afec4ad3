"""The deformation ``D(x) = sum_j phi_j(x) T_j(x)`` (paper §1)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._model import ReducedModel
from ._rigid import RigidTransforms
from ._validate import check_points, is_traced
from ._weights import Binding


def blend(nodes, transforms: RigidTransforms, points, binding: Binding):
    """``D(x)`` for ``points`` `(N, 3)` already bound to the ``nodes`` `(n, 3)`: O(N K)."""
    m, b = transforms.affine(nodes)
    idx, phi = binding.indices, binding.weights
    # sum_k phi_k (M_k x + b_k) = (sum_k phi_k M_k) x + sum_k phi_k b_k
    m_blend = jnp.einsum("nk,nkij->nij", phi, m[idx])
    b_blend = jnp.einsum("nk,nki->ni", phi, b[idx])
    return jnp.einsum("nij,nj->ni", m_blend, points) + b_blend


def deform(
    model: ReducedModel,
    transforms: RigidTransforms,
    points: Float[Array, "N 3"],
    binding: Binding | None = None,
) -> Float[Array, "N 3"]:
    """Deform ``points`` `(N, 3)` by the blend of the node-centred ``transforms``.

    Each point is bound to its ``model.k_support`` nearest nodes (a KD-tree outside jit or
    for closed-over constants, an exact top-k inside a trace); pass ``binding`` from
    `ReducedModel.bind` to reuse it. Cost O(N K) after binding. Pure, jit-able,
    vmap-able over transform sets, and differentiable in the transforms, the points and
    the model's ``nodes`` and ``sigma``. Points outside every node's support are an error.
    """
    if transforms.quat_wxyz.shape[-2] != model.num_nodes:
        raise ValueError(
            f"transforms are for {transforms.quat_wxyz.shape[-2]} nodes, the model has "
            f"{model.num_nodes}"
        )
    points = check_points(points, "points")
    if not (is_traced(transforms.quat_wxyz) or is_traced(transforms.translation)):
        if not (np.all(np.isfinite(transforms.quat_wxyz))
                and np.all(np.isfinite(transforms.translation))):
            raise ValueError("transforms contain NaN or inf")
    if binding is None:
        binding = model.bind(points)
    return blend(model.nodes, transforms, points, binding)
