"""The block-sparse Jacobian of all residuals w.r.t. per-node left increments (DESIGN §6).

Every residual term touches few nodes: a pair term (12 numbers) touches ``j`` and ``k``,
a handle (3 numbers) its K supporting nodes. The Jacobian is kept as those small blocks;
products with it and with the normal matrix ``J^T J`` are gathers and `segment_sum`s,
O(terms) work and memory. Nothing of size ``n x n`` exists unless asked for
(`dense_normal`, used only by the small-``n`` Cholesky path).

Increments are node-centred: ``(v_j, omega_j)`` moves ``T_j`` to
``y -> T_j(y) + v_j + omega_j x (T_j(y) - p_j)``, ``p_j = T_j(g_j)``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._constraints import Handles, constraint_jacobian_blocks
from ._moments import PairMoments
from ._rigid import RigidTransforms, skew


def pair_jacobian_blocks(moments: PairMoments, nodes, transforms: RigidTransforms):
    """``(d r / d inc_j, d r / d inc_k)`` `(T, 12, 6)` each, for `pair_residuals`.

    With ``e = T_j(mu) - T_k(mu)`` and ``F = (R_j - R_k) L``:
    ``de/dv_j = I``, ``de/domega_j = -[T_j(mu) - p_j]x``, ``dF_c/domega_j = -[R_j L_c]x``;
    node ``k`` enters with the opposite sign, all scaled by ``sqrt(m0)``.
    """
    r = transforms.rotation_matrix
    j, k, mu, chol = moments.j, moments.k, moments.mean, moments.chol
    scale = jnp.sqrt(moments.mass)[:, None, None]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=mu.dtype), mu.shape[:-1] + (3, 3))

    def block(i):
        arm = jnp.einsum("tab,tb->ta", r[i], mu - nodes[i])  # T_i(mu) - p_i
        top = jnp.concatenate([eye, -skew(arm)], axis=-1)  # (T, 3, 6)
        cols = jnp.einsum("tab,tbc->tca", r[i], chol)  # column c of R_i L: (T, 3, 3)
        # vec((R_i L)) is row-major: entry (a, c) sits at 3a + c.
        rot = -skew(cols)  # (T, c, a, 3): d (R_i L)[:, c] / d omega
        rot = jnp.transpose(rot, (0, 2, 1, 3)).reshape(-1, 9, 3)
        bottom = jnp.concatenate([jnp.zeros((mu.shape[0], 9, 3), mu.dtype), rot], axis=-1)
        return jnp.concatenate([top, bottom], axis=1)

    return scale * block(j), -scale * block(k)


class BlockJacobian(eqx.Module):
    """The Jacobian ``J`` as blocks; residual order is (pair terms `(T, 12)`, handles `(L, 3)`)."""

    pair_j: Int[Array, " T"]
    pair_k: Int[Array, " T"]
    block_j: Float[Array, "T 12 6"]
    block_k: Float[Array, "T 12 6"]
    handle_nodes: Int[Array, "L K"]
    handle_blocks: Float[Array, "L K 3 6"]
    num_nodes: int = eqx.field(static=True)

    @classmethod
    def build(cls, moments: PairMoments, handles: Handles, nodes, transforms):
        bj, bk = pair_jacobian_blocks(moments, nodes, transforms)
        hb = constraint_jacobian_blocks(handles, nodes, transforms)
        return cls(moments.j, moments.k, bj, bk, handles.indices, hb, nodes.shape[0])

    def mv(self, x: Float[Array, "n 6"]):
        """``J x`` as ``(pair residuals (T, 12), handle residuals (L, 3))``."""
        rp = jnp.einsum("tab,tb->ta", self.block_j, x[self.pair_j]) + jnp.einsum(
            "tab,tb->ta", self.block_k, x[self.pair_k]
        )
        rh = jnp.einsum("lkab,lkb->la", self.handle_blocks, x[self.handle_nodes])
        return rp, rh

    def rmv(self, res) -> Float[Array, "n 6"]:
        """``J^T r`` for ``r = (pair (T, 12), handle (L, 3))``: scatter by `segment_sum`."""
        rp, rh = res
        n = self.num_nodes
        seg = jax.ops.segment_sum
        out = seg(jnp.einsum("tab,ta->tb", self.block_j, rp), self.pair_j, n)
        out = out + seg(jnp.einsum("tab,ta->tb", self.block_k, rp), self.pair_k, n)
        hv = jnp.einsum("lkab,la->lkb", self.handle_blocks, rh)
        return out + seg(hv.reshape(-1, 6), self.handle_nodes.reshape(-1), n)

    def normal_mv(self, x: Float[Array, "n 6"]) -> Float[Array, "n 6"]:
        """``J^T J x`` without forming ``J^T J``."""
        return self.rmv(self.mv(x))

    def block_diagonal(self) -> Float[Array, "n 6 6"]:
        """The 6x6 diagonal blocks of ``J^T J`` (the block-Jacobi preconditioner)."""
        n = self.num_nodes
        seg = jax.ops.segment_sum
        gram = lambda b: jnp.einsum("...ab,...ac->...bc", b, b)
        d = seg(gram(self.block_j), self.pair_j, n) + seg(gram(self.block_k), self.pair_k, n)
        hb = gram(self.handle_blocks).reshape(-1, 6, 6)
        return d + seg(hb, self.handle_nodes.reshape(-1), n)

    def dense_normal(self) -> Float[Array, "6n 6n"]:
        """``J^T J`` as a dense `(6n, 6n)` matrix, assembled from blocks (small ``n`` only)."""
        n = self.num_nodes
        h = jnp.zeros((n, n, 6, 6), self.block_j.dtype)
        bj, bk = self.block_j, self.block_k
        cross = lambda a, b: jnp.einsum("...ab,...ac->...bc", a, b)
        h = h.at[self.pair_j, self.pair_j].add(cross(bj, bj))
        h = h.at[self.pair_k, self.pair_k].add(cross(bk, bk))
        h = h.at[self.pair_j, self.pair_k].add(cross(bj, bk))
        h = h.at[self.pair_k, self.pair_j].add(cross(bk, bj))
        hb, hn = self.handle_blocks, self.handle_nodes
        pair_blocks = jnp.einsum("lpab,lqac->lpqbc", hb, hb)
        rows = jnp.broadcast_to(hn[:, :, None], pair_blocks.shape[:3])
        cols = jnp.broadcast_to(hn[:, None, :], pair_blocks.shape[:3])
        h = h.at[rows, cols].add(pair_blocks)
        return jnp.transpose(h, (0, 2, 1, 3)).reshape(6 * n, 6 * n)
