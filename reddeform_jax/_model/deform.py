"""The deformation ``D(x) = sum_j phi_j(x) T_j(x)`` (paper §1)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, ArrayLike, Float

from .._geometry.compiled import jit
from .._geometry.remembered import Memo, remembered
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
    # Row i of node k's affine part [M_k - I | b'_k] `(3, 4)`, flattened: `(n, 12)`.
    table = jnp.concatenate([turn, shift[..., None]], axis=-1).reshape(turn.shape[0], 12)
    return points + _mix(table, binding.indices, binding.weights, points - centre)


@jax.custom_jvp
def _mix(table, idx, phi, rel):
    """``sum_k phi_k A_{idx_k} [rel; 1]`` for the `(3, 4)` rows ``A_j`` of ``table``
    `(n, 12)`: `(N, 3)`.

    One gathered row per support slot and the sums (over K, and the matrix product's
    over 4) written out: XLA's CPU backend fuses that into one pass, where an einsum
    over the gathered `(N, K, 3, 3)` materialises it first and small reductions run
    slowly (43k points, K = 8: 4.9 -> 0.9 ms).
    """
    blended = _gathered(table, idx, phi)
    x, y, z = rel[:, 0:1], rel[:, 1:2], rel[:, 2:3]
    return blended[:, 0::4] * x + blended[:, 1::4] * y + blended[:, 2::4] * z + blended[:, 3::4]


def _gathered(table, idx, phi):
    """``sum_k phi_k table[idx_k]``: `(N, 12)`."""
    return sum(phi[:, k, None] * table[idx[:, k]] for k in range(idx.shape[1]))


def _times(rows, factors):
    """Per point, each group of four of ``rows`` `(N, 12)` dotted with ``factors`` `(N, 4)`:
    `(N, 3)`, as a sum over a reshaped axis, whose transpose (reverse mode) is a broadcast.
    Not as a product with a `(12, 3)` matrix of ones: with YNNPACK kept to dots (the
    library's compile options) that dot took its element-wise operands into a slow
    kernel of its own (``python -m benchmarks.kernel_forms`` times a fit both ways)."""
    return jnp.sum((rows * jnp.tile(factors, 3)).reshape(rows.shape[0], 3, 4), axis=-1)


def _mix_jvp(primals, tangents):
    # Reverse mode transposes this tangent. Autodiff of `_mix`'s forward pass transposed
    # its strided slices into pads, which XLA's CPU backend runs slowly; here every part
    # is a product and a scatter per slot (value_and_grad w.r.t. the transforms of a loss
    # of the deformed armadillo, 43k points on 300 nodes: 55-66 -> 33-43 ms, the forward
    # pass unchanged). Held inputs come as symbolic zeros and cost nothing.
    table, idx, phi, rel = primals
    d_table, _, d_phi, d_rel = (None if isinstance(t, SymbolicZero) else t for t in tangents)
    # `_mix` itself for the value, so that higher derivatives take this rule again.
    out = _mix(table, idx, phi, rel)
    # The blended rows' tangent, then one product with [rel; 1]; the points' own part.
    d_rows = [_gathered(d_table, idx, phi)] if d_table is not None else []
    if d_phi is not None:
        d_rows.append(_gathered(table, idx, d_phi))
    parts = []
    if d_rows:
        rel1 = jnp.concatenate([rel, jnp.ones_like(rel[:, :1])], axis=-1)
        parts.append(_times(sum(d_rows), rel1))
    if d_rel is not None:
        d_rel1 = jnp.concatenate([d_rel, jnp.zeros_like(d_rel[:, :1])], axis=-1)
        parts.append(_times(_gathered(table, idx, phi), d_rel1))
    return out, sum(parts) if parts else jnp.zeros_like(out)


_mix.defjvp(_mix_jvp, symbolic_zeros=True)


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

    Each point is bound to its ``model.k_support`` nearest nodes by a KD-tree (a model of
    a mesh: to its closest face's corners' nodes, `ReducedModel.support`): at once when
    the points and the model are not traced (closed over by a `jax.jit` included: then
    the compiled function only blends); when they are, in the program (the search a host
    callback on CPU, see `nearest_nodes`), and remembered on the host by the content of
    the points and the model's arrays, so that a program called again with the same ones
    fetches the binding (`remembered_binding`). Pass ``binding`` from `ReducedModel.bind`
    to reuse one. Cost O(N K) after binding. Pure, jit-able, vmap-able over transform
    sets, and differentiable in the transforms, the points and the model's ``nodes`` and
    ``sigma``. Points outside every node's support are an error.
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
    return points, remembered_binding(model, points) if binding is None else binding


def remembered_binding(model: ReducedModel, points) -> Binding:
    """``model.bind(points)`` for traced points or a traced model, remembered on the host
    by the content of the model's arrays and the points (`remembered`): a program called
    again with the same model and points fetches the binding instead of evaluating every
    point's weights again (the armadillo, 43k points on 300 nodes: most of a traced
    deform's time). Its derivatives are `ReducedModel.bind`'s, taken in the program."""
    memo = Memo()  # this call site's, held by the program it is traced into
    dynamic, static = eqx.partition((model, points), eqx.is_array)

    def bind_of(dynamic):
        m, p = eqx.combine(dynamic, static)
        return m.bind(p)

    @custom_vmap
    def fetched(dynamic):
        return remembered(lambda: bind_of(dynamic), jax.lax.stop_gradient(dynamic), memo)

    @fetched.def_vmap
    def _batched(axis_size, in_batched, dynamic):
        # A batch of point sets or models binds in the program: the memo holds one value.
        axes = jax.tree_util.tree_map(lambda b: 0 if b else None, in_batched[0])
        out = jax.vmap(bind_of, in_axes=(axes,))(dynamic)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    @jax.custom_jvp
    def bound(dynamic):
        return fetched(dynamic)

    @bound.defjvp
    def _derivative(primals, tangents):
        return jax.jvp(bind_of, primals, tangents)

    return bound(dynamic)
