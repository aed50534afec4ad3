"""Products of batches of small matrices with vectors, written out for XLA's CPU backend.

An `einsum` over a batch of small matrices lowers to a batched ``dot``, which XLA's CPU
backend runs as a loop of tiny products and fuses with nothing around it (gathers,
cross products, sums); written as a sum of ``d`` scaled columns the same product fuses
into one elementwise pass. Measured inside a loop, as CG applies them: 300 blocks of 6x6
3.1 -> 2.4 us, 10k blocks of 3x3 53 -> 39 us; the handle Gram's product 38 -> 26 us at
1,344 pairs, 1.21 -> 0.95 ms at 44k.
"""

from __future__ import annotations

from jaxtyping import Array, Float


def matvec(m: Float[Array, "*b r c"], x: Float[Array, "*b c"]) -> Float[Array, "*b r"]:
    """``m x`` for every matrix of the batch."""
    return sum(m[..., j] * x[..., j, None] for j in range(m.shape[-1]))


def rmatvec(m: Float[Array, "*b r c"], x: Float[Array, "*b r"]) -> Float[Array, "*b c"]:
    """``m^T x`` for every matrix of the batch."""
    return sum(m[..., i, :] * x[..., i, None] for i in range(m.shape[-2]))
