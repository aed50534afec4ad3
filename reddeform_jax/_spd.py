"""Batches of small dense symmetric positive definite matrices, factorised once and applied
many times (the preconditioners' exact blocks).

Up to `EXPLICIT_INVERSE_MAX` rows the inverse is formed explicitly: applying it is one
matrix-vector product, where two triangular solves on XLA's CPU backend were measured
five times slower (474 rows: 105 us against 20 us per application inside a loop), and CG
applies the block once per iteration. Larger matrices keep their Cholesky factor: their
inverse costs six times the factorisation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.tree_util import Partial
from jaxtyping import Array, Float

EXPLICIT_INVERSE_MAX = 768
_BATCHED_MAX = 32  # larger factorisations go one at a time (see `spd_solver`)


def spd_solver(mats: Float[Array, "G d d"]) -> Partial:
    """``r -> mats^-1 r`` for ``r`` `(G, d)`, as a `jax.tree_util.Partial` whose factors are
    pytree leaves (a solver can keep it in its loop state)."""
    d = mats.shape[-1]
    # Batched dense factorisations of large matrices inside one XLA CPU program were seen
    # to stall; `lax.map` factorises them one at a time.
    each = (lambda f, x: f(x)) if d <= _BATCHED_MAX else jax.lax.map
    if d > EXPLICIT_INVERSE_MAX:
        return Partial(_apply_factor, each(jnp.linalg.cholesky, mats))

    def inverse(m):
        eye = jnp.broadcast_to(jnp.eye(d, dtype=m.dtype), m.shape)
        inv = jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(m), True), eye)
        return 0.5 * (inv + jnp.swapaxes(inv, -1, -2))  # symmetric, as CG needs

    return Partial(_apply_inverse, each(inverse, mats))


def _apply_inverse(inverse, r):
    return jnp.einsum("gij,gj->gi", inverse, r)


def _apply_factor(factor, r):
    solve = lambda fb: jax.scipy.linalg.cho_solve((fb[0], True), fb[1])
    return jax.lax.map(solve, (factor, r))
