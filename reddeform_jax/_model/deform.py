"""The deformation ``D(x) = sum_j phi_j(x) T_j(x)`` (paper §1)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._geometry.compiled import jit
from .._geometry.rigid import RigidTransforms
from .._geometry.validate import check_points, is_traced
from .._weights.families import Binding
from .model import ReducedModel


def blend(nodes, transforms: RigidTransforms, points, binding: Binding):
    """``D(x)`` for ``points`` `(N, 3)` already bound to the ``nodes`` `(n, 3)`: O(N K).

    Written as ``x + (sum_k phi_k (M_k - I)) (x - c) + sum_k phi_k b'_k`` about the node
    centroid ``c`` (exactly the blend, for any ``c``), so that no term is of the size of
    the coordinates themselves: far from the origin (float32 at 1e6) the affine form
    ``M x + b`` cancels large numbers and lost several ulps of the result, this one
    rounds once, where ``x`` is added."""
    centre = jax.lax.stop_gradient(jnp.mean(nodes, axis=0))
    r = transforms.rotation_matrix
    # T_k(x) - x = (R_k - I)(x - c) + b'_k, with b'_k = (R_k - I)(c - g_k) + t_k.
    turn = r - jnp.eye(3, dtype=r.dtype)
    shift = jnp.einsum("...ij,...j->...i", turn, centre - nodes) + transforms.translation
    table = jnp.concatenate([turn.reshape(turn.shape[0], 9), shift], axis=-1)  # (n, 12)
    idx, phi = binding.indices, binding.weights
    # One gathered row per support slot and the sums (over K, and the matrix product's
    # over 3) written out: XLA's CPU backend fuses that into one pass, where an einsum
    # over the gathered `(N, K, 3, 3)` materialises it first and small reductions run
    # slowly (43k points, K = 8: 4.9 -> 0.9 ms).
    blended = sum(phi[:, k, None] * table[idx[:, k]] for k in range(idx.shape[1]))
    rel = points - centre
    x, y, z = rel[:, 0:1], rel[:, 1:2], rel[:, 2:3]
    moved = blended[:, 0:9:3] * x + blended[:, 1:9:3] * y + blended[:, 2:9:3] * z
    return points + (moved + blended[:, 9:])


# Compiled once per shape: called outside a trace, the blend op by op took 30x the
# compiled time (43k points, K = 8: 31 ms against 1 ms); inside one, this inlines.
_compiled_blend = jit(blend)


def deform(
    model: ReducedModel,
    transforms: RigidTransforms,
    points: ArrayLike,
    binding: Binding | None = None,
) -> Float[Array, "N 3"]:
    """Deform ``points`` `(N, 3)` by the blend of the node-centred ``transforms``.

    Each point is bound to its ``model.k_support`` nearest nodes by a KD-tree: at once when
    the points and the model are not traced (closed over by a `jax.jit` included: then
    the compiled function only blends), through a host callback when they are (on CPU;
    see `nearest_nodes`); pass ``binding`` from `ReducedModel.bind` to reuse one. Cost
    O(N K) after binding. Pure, jit-able, vmap-able over transform sets, and differentiable
    in the transforms, the points and the model's ``nodes`` and ``sigma``. Points outside
    every node's support are an error.
    """
    if transforms.quat_wxyz.shape[-2] != model.num_nodes:
        raise ValueError(
            f"transforms are for {transforms.quat_wxyz.shape[-2]} nodes, the model has "
            f"{model.num_nodes}"
        )
    points, binding = _points_and_binding(model, points, binding)
    if not (is_traced(transforms.quat_wxyz) or is_traced(transforms.translation)):
        if not (np.all(np.isfinite(transforms.quat_wxyz))
                and np.all(np.isfinite(transforms.translation))):
            raise ValueError("transforms contain NaN or inf")
    return _compiled_blend(model.nodes, transforms, points, binding)


def _points_and_binding(model: ReducedModel, points, binding: Binding | None):
    """Checked ``points`` `(N, 3)` and their binding (``binding`` when given).

    Whatever is not a tracer on entry is kept concrete: inside a `jax.jit`, a jnp op on a
    closed-over numpy array returns a tracer, which would hide from the neighbour search
    that the points are constants. With points, nodes and widths all constants the whole
    binding is computed once, while tracing, and the compiled function only blends.
    """
    if is_traced(points):
        points = check_points(points, "points")
    else:
        with jax.ensure_compile_time_eval():
            points = check_points(points, "points")
            if binding is None and not (is_traced(model.nodes) or is_traced(model.sigma)):
                binding = model.bind(points)
    return points, model.bind(points) if binding is None else binding
