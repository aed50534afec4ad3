"""Batches of small dense symmetric positive definite matrices, inverted once and applied
many times: the preconditioners' exact blocks, with at most ``6 * 256`` rows (the coarse
level, `LinearSolverConfig.max_clusters`) or ``6 * 128``
(`reddeform_jax._terms.handles.MAX_HANDLE_BLOCK`).

The inverse is formed explicitly, so that applying it is one matrix-vector product: two
triangular solves on XLA's CPU backend were measured five times slower (474 rows: 105 us
against 20 us per application inside a loop; 1536 rows: 4.4 ms against 0.8 ms), and CG
applies each block once per iteration. Forming the inverse costs a few factorisations
(at 1536 rows it took the coarse level's build from 136 ms to 232 ms), paid once per
preconditioner build.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.tree_util import Partial
from jaxtyping import Array, Float

from .._geometry.batched import matvec

_BATCHED_MAX = 32  # larger matrices are inverted one at a time (see `spd_solver`)
_WRITTEN_MAX = 12

# Inverses of more than `_WRITTEN_MAX` rows are stored and applied in single precision.
# They only precondition CG, whose own arithmetic stays in the working precision, so their
# rounding costs some iterations, never accuracy; and applying them is the dearest part
# of a CG iteration at a few hundred nodes, bound by reading the matrices (armadillo
# re-solve, 300 nodes: three 192-row handle blocks and a 210-row coarse level; ~10% more
# CG iterations, ~15% less time per update; 10k-node full solve ~15% faster).
STORED = jnp.float32


def spd_solver(mats: Float[Array, "G d d"]) -> Partial:
    """``r -> mats^-1 r`` for ``r`` `(G, d)`, as a `jax.tree_util.Partial` whose inverses
    are pytree leaves (a solver can keep it in its loop state)."""
    d = mats.shape[-1]

    def inverse(m):
        eye = jnp.broadcast_to(jnp.eye(d, dtype=m.dtype), m.shape)
        inv = jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(m), True), eye)
        return 0.5 * (inv + jnp.swapaxes(inv, -1, -2))  # symmetric, as CG needs

    # Batched dense factorisations of large matrices inside one XLA CPU program were seen
    # to stall; `lax.map` inverts them one at a time.
    inverses = inverse(mats) if d <= _BATCHED_MAX else jax.lax.map(inverse, mats)
    if d > _WRITTEN_MAX:
        inverses = inverses.astype(STORED)
    return Partial(_apply, inverses)


def _apply(inverse, r):
    # Blocks of a node or two are applied written out (`reddeform_jax._geometry.batched`).
    if inverse.shape[-1] <= _WRITTEN_MAX:
        return matvec(inverse, r)
    return jnp.einsum("gij,gj->gi", inverse, r.astype(inverse.dtype)).astype(r.dtype)
