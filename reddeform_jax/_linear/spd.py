"""Batches of small dense symmetric positive definite matrices, inverted once and applied
many times: the preconditioners' exact blocks, with at most ``6 * 256`` rows (the coarse
level, `CG.max_clusters`) or ``6 * 128``
(`reddeform_jax._terms.cliques.MAX_HANDLE_BLOCK`).

The inverse is formed explicitly, so that applying it is one matrix-vector product: two
triangular solves on XLA's CPU backend were measured five times slower (474 rows: 105 us
against 20 us per application inside a loop; 1536 rows: 4.4 ms against 0.8 ms), and CG
applies each block once per iteration. Forming the inverse costs a few factorisations
(at 1536 rows it took the coarse level's build from 136 ms to 232 ms), paid once per
preconditioner build.

Every factorisation is handed to LAPACK in batches small enough to run inline
(`lapack_batch`), also under `jax.vmap` (`spd_inverse` has its own batching rule): jaxlib's
CPU kernels (0.10) split a larger batch over XLA's intra-op thread pool and block the
calling pool thread until the pieces are done, without running any of them itself. When
as many such calls run side by side as the pool has threads (two on a 2-core machine),
every thread waits and the program hangs in a futex wait (measured: `jax.vmap` of the
armadillo re-solve over 4 target sets, whose three 192-row handle blocks and 210-row
coarse level became batches of 4; two independent batched Choleskys of 8x192x192 in one
jitted function do it too).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap
from jax.tree_util import Partial
from jaxtyping import Array, Float

from .._geometry.batched import matvec

_WRITTEN_MAX = 12

# jaxlib's CPU LAPACK kernels run a batch inline while batch * cost < _LAPACK_SPLIT, with
# cost n^3 / 3 for a Cholesky and about n^3 for a triangular solve with n right-hand sides
# (read from jaxlib 0.10.2's lapack kernels); at and above it they split it over the pool.
_LAPACK_SPLIT = 200_000

# With ``precision="single"`` (the default of `CG.inverse_precision`), inverses of more
# than `_WRITTEN_MAX` rows are stored and applied in single precision. They only
# precondition CG, whose own arithmetic stays in the working precision, so their rounding
# costs some iterations, never accuracy; and applying them is the dearest part of a CG
# iteration at a few hundred nodes, bound by reading the matrices (armadillo re-solve, 300
# nodes: three 192-row handle blocks and a 210-row coarse level; ~10% more CG iterations,
# ~15% less time per update; 10k-node full solve ~15% faster).
PRECISIONS = ("single", "working")


def lapack_batch(d: int) -> int:
    """The most `d`-row matrices one LAPACK call of `spd_inverse` is given (at least one):
    their Cholesky and triangular solves stay under the kernels' splitting threshold."""
    return max(1, (_LAPACK_SPLIT - 1) // d**3)


def _inverse_in_one_call(m: Float[Array, "c d d"]) -> Float[Array, "c d d"]:
    d = m.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(d, dtype=m.dtype), m.shape)
    inv = jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(m), True), eye)
    return 0.5 * (inv + jnp.swapaxes(inv, -1, -2))  # symmetric, as CG needs


def _inverse_in_chunks(mats: Float[Array, "G d d"]) -> Float[Array, "G d d"]:
    num, d = mats.shape[0], mats.shape[-1]
    per_call = lapack_batch(d)
    if num <= per_call:
        return _inverse_in_one_call(mats)
    calls = -(-num // per_call)
    pad = calls * per_call - num  # identities: factorable, then dropped
    eye = jnp.broadcast_to(jnp.eye(d, dtype=mats.dtype), (pad, d, d))
    padded = jnp.concatenate([mats, eye]).reshape(calls, per_call, d, d)
    return jax.lax.map(_inverse_in_one_call, padded).reshape(-1, d, d)[:num]


@custom_vmap
def spd_inverse(mats: Float[Array, "G d d"]) -> Float[Array, "G d d"]:
    """The symmetrised inverses `(G, d, d)` of SPD ``mats`` `(G, d, d)`, factored in
    LAPACK calls of at most `lapack_batch` matrices each, one after another (`lax.map`).

    Under `jax.vmap` the mapped axis joins ``G`` (one batch, chunked the same way), where
    vmapping the plain code would put it inside every call of the `lax.map`. Not
    differentiable (a custom batching rule; preconditioners need no derivative)."""
    return _inverse_in_chunks(mats)


@spd_inverse.def_vmap
def _spd_inverse_vmap(axis_size, in_batched, mats):
    (batched,) = in_batched
    if not batched:
        return spd_inverse(mats), False
    d = mats.shape[-1]
    flat = spd_inverse(mats.reshape((-1, d, d)))
    return flat.reshape(mats.shape), True


def spd_solver(mats: Float[Array, "G d d"], precision: str = "single") -> Partial:
    """``r -> mats^-1 r`` for ``r`` `(G, d)`, as a `jax.tree_util.Partial` whose inverses
    are pytree leaves (a solver can keep it in its loop state). No gradient flows into
    ``mats`` (a preconditioner's blocks). `precision`: the inverses of more than
    `_WRITTEN_MAX` rows are kept in float32 (``"single"``) or in the matrices' dtype
    (``"working"``); smaller ones always in the matrices' dtype."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    inverses = spd_inverse(jax.lax.stop_gradient(mats))
    if mats.shape[-1] > _WRITTEN_MAX and precision == "single":
        inverses = inverses.astype(jnp.float32)
    return Partial(_apply, inverses)


def spd_leading(solver: Partial, dim: int, count: int | None = None) -> Partial:
    """`spd_solver`'s solver of its first `count` matrices' (all by default) leading
    `dim` rows and columns: theirs exactly where the rows after `dim` are coupled to
    nothing before them (padding)."""
    inverse = solver.args[0]
    count = inverse.shape[0] if count is None else count
    if inverse.shape[0] == count and inverse.shape[-1] == dim:
        return solver
    return Partial(_apply, inverse[:count, :dim, :dim])


def _apply(inverse, r):
    # Blocks of a node or two are applied written out (`reddeform_jax._geometry.batched`).
    if inverse.shape[-1] <= _WRITTEN_MAX:
        return matvec(inverse, r)
    return jnp.einsum("gij,gj->gi", inverse, r.astype(inverse.dtype)).astype(r.dtype)
