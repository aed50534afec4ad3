"""The deformation energy as a term: its pair residuals and their hand-derived Jacobian.

Pair term ``t`` (design.md §3, §6) couples nodes ``j`` and ``k`` by the 12 numbers
``sqrt(m0) [T_j(mu) - T_k(mu); vec((R_j - R_k) L)]``. With ``e = T_j(mu) - T_k(mu)``,
``F = (R_j - R_k) L`` and ``s = sqrt(m0)``, under node-centred left increments:
``de = s (v_j + omega_j x a_j - v_k - omega_k x a_k)`` with ``a_i = T_i(mu) - p_i``;
``dF[:, c] = s (omega_j x f_jc - omega_k x f_kc)`` with ``f_ic = R_i L[:, c]``.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._geometry.rigid import RigidTransforms, skew
from .._weights.density import PairMoments, pair_residuals
from .term import AbstractTerm, AbstractTermJacobian, RotatedGram, point_block

_seg = jax.ops.segment_sum


class PairTerm(AbstractTerm):
    """The energy's pair terms: `moments` (`PairMoments`, T terms)."""

    moments: PairMoments
    regularises: ClassVar[bool] = True

    def residuals(self, nodes, transforms: RigidTransforms) -> Float[Array, "T 12"]:
        return pair_residuals(self.moments, nodes, transforms)

    def jacobian(self, nodes, transforms: RigidTransforms) -> PairJacobian:
        m = self.moments
        arms = _pair_arms(m, nodes, transforms.rotation_matrix)
        return PairJacobian(m.j, m.k, *arms, nodes.shape[0])

    def normalised(self, centre, scale) -> PairTerm:
        m = self.moments
        return PairTerm(eqx.tree_at(
            lambda m: (m.mean, m.chol), m, ((m.mean - centre) / scale, m.chol / scale)
        ))  # fmt: skip

    def motion_gram(self, nodes, transforms, r, centre) -> Float[Array, "6 6"]:
        # A global motion turns every 3-vector of a residual (`e` and the columns of `F`)
        # by ``omega x`` and translates nothing: only the rotations see it.
        columns = jnp.swapaxes(r[:, 3:].reshape(-1, 3, 3), -1, -2).reshape(-1, 3)
        turned = _spin_gram(r[:, :3]) + _spin_gram(columns)
        return jnp.zeros((6, 6), r.dtype).at[3:, 3:].set(turned)


def _spin_gram(w):
    """``sum [w]x^T [w]x = |w|^2 I - w w^T`` over 3-vectors ``w`` `(m, 3)`."""
    return jnp.sum(w * w) * jnp.eye(3, dtype=w.dtype) - w.T @ w


class PairJacobian(AbstractTermJacobian):
    """The pair terms' Jacobian as arms and scales (see the module docstring)."""

    j: Int[Array, " T"]
    k: Int[Array, " T"]
    scale: Float[Array, " T"]  # sqrt(m0)
    arm_j: Float[Array, "T 3"]
    arm_k: Float[Array, "T 3"]
    dir_j: Float[Array, "T 3 3"]  # columns f_jc = R_j L[:, c]
    dir_k: Float[Array, "T 3 3"]
    num_nodes: int = eqx.field(static=True)
    regularises: ClassVar[bool] = True

    def mv(self, x):
        v, w = x[:, :3], x[:, 3:]
        j, k = self.j, self.k
        top = v[j] - v[k] + jnp.cross(w[j], self.arm_j) - jnp.cross(w[k], self.arm_k)
        turn = lambda wi, f: jnp.cross(wi[:, None, :], jnp.swapaxes(f, -1, -2))  # (T, c, a)
        dfc = turn(w[j], self.dir_j) - turn(w[k], self.dir_k)
        bottom = jnp.swapaxes(dfc, -1, -2).reshape(-1, 9)  # row-major (a, c)
        return self.scale[:, None] * jnp.concatenate([top, bottom], -1)

    def rmv(self, rp):
        n = self.num_nodes
        rp = self.scale[:, None] * rp
        rho = rp[:, :3]
        cols = jnp.swapaxes(rp[:, 3:].reshape(-1, 3, 3), -1, -2)  # (T, c, a): columns
        torque = lambda arm, f: jnp.cross(arm, rho) + jnp.sum(
            jnp.cross(jnp.swapaxes(f, -1, -2), cols), axis=1
        )
        gj = jnp.concatenate([rho, torque(self.arm_j, self.dir_j)], -1)
        gk = -jnp.concatenate([rho, torque(self.arm_k, self.dir_k)], -1)
        return _seg(gj, self.j, n) + _seg(gk, self.k, n)

    def block_diagonal(self):
        """Per node, its pair terms' point Gram plus direction Gram blocks, summed:
        ``[m0 I, -[m1]x; [m1]x, tr(M) I - M]`` with ``m0 = sum s^2``, ``m1 = sum s^2 a``
        and ``M = sum s^2 (a a^T + f f^T)``. Those 13 sums are scattered rather than the
        36 entries of each block (XLA's CPU scatter: 26 ms for the blocks at 44k pairs)."""
        s2 = jnp.concatenate([self.scale, self.scale]) ** 2
        a = jnp.concatenate([self.arm_j, self.arm_k])
        f = jnp.concatenate([self.dir_j, self.dir_k])
        m = a[:, :, None] * a[:, None, :] + jnp.einsum("tac,tbc->tab", f, f)
        sums = jnp.concatenate([s2[:, None], s2[:, None] * a, s2[:, None] * m.reshape(-1, 9)], 1)
        sums = _seg(sums, jnp.concatenate([self.j, self.k]), self.num_nodes)
        m0, m1, mm = sums[:, 0], sums[:, 1:4], sums[:, 4:].reshape(-1, 3, 3)
        eye = jnp.eye(3, dtype=sums.dtype)
        top = jnp.concatenate([m0[:, None, None] * eye, -skew(m1)], -1)
        trace = jnp.trace(mm, axis1=-2, axis2=-1)[:, None, None]
        return jnp.concatenate([top, jnp.concatenate([skew(m1), trace * eye - mm], -1)], -2)

    def normal_parts(self):
        # With ``B_i = s [I, -[a_i]x; 0, -[f_ic]x (c = 0, 1, 2)]`` the block coupling j to k
        # is ``-B_j^T B_k``, and ``[a]x [b]x = b a^T - (a . b) I`` gives it `RotatedGram`'s
        # form. Built from the arms so, not as products of the (12, 6) blocks, which XLA's
        # CPU backend runs as loops (44k pairs: 3 ms against 14 ms).
        s2 = self.scale**2
        m = self.arm_j[:, :, None] * self.arm_k[:, None, :]
        m = m + jnp.einsum("tac,tbc->tab", self.dir_j, self.dir_k)
        coupling = RotatedGram(
            self.j, self.k, -s2, -s2[:, None] * self.arm_j,
            -s2[:, None] * self.arm_k, -s2[:, None, None] * m,
        )  # fmt: skip
        return self.block_diagonal(), coupling, False

    def coupled(self):
        return self.j, self.k, None

    def curvature_sums(self, rp):
        s = self.scale[:, None, None]
        cols = rp[:, 3:].reshape(-1, 3, 3)  # (T, a, c): residual column c of F
        outer = lambda arm, f: s * (
            rp[:, :3, None] * arm[:, None, :] + jnp.einsum("tac,tbc->tab", cols, f)
        )
        m = _seg(outer(self.arm_j, self.dir_j), self.j, self.num_nodes)
        return m - _seg(outer(self.arm_k, self.dir_k), self.k, self.num_nodes)

    def stiffness(self):
        return 2.0 * jnp.sum(self.scale**2)

    def coarsened(self, labels, offset, num) -> PairJacobian:
        return PairJacobian(
            labels[self.j], labels[self.k], self.scale, self.arm_j + offset[self.j],
            self.arm_k + offset[self.k], self.dir_j, self.dir_k, num,
        )  # fmt: skip


def _pair_arms(moments: PairMoments, nodes, r):
    """``(s, a_j, a_k, f_j, f_k)`` of the pair terms at rotations ``r`` (see the module
    docstring): ``s = sqrt(m0)``, ``a_i = R_i (mu - g_i)``, ``f_i = R_i L``."""
    arm = lambda i: jnp.einsum("tab,tb->ta", r[i], moments.mean - nodes[i])
    cols = lambda i: jnp.einsum("tab,tbc->tac", r[i], moments.chol)
    scale = jnp.sqrt(jnp.maximum(moments.mass, 0.0))
    return scale, arm(moments.j), arm(moments.k), cols(moments.j), cols(moments.k)


def _pair_block(scale, arm, f) -> Float[Array, "T 12 6"]:
    """One node's block ``s [I | -[a]x ; 0 | -[f_c]x (c = 0, 1, 2)]`` of a pair term."""
    top = point_block(jnp.ones_like(scale), arm)
    rot = -skew(jnp.swapaxes(f, -1, -2))  # (T, c, a, 3)
    rot = jnp.swapaxes(rot, 1, 2).reshape(-1, 9, 3)  # rows in the residual's (a, c) order
    bottom = jnp.concatenate([jnp.zeros_like(rot), rot], -1)
    return scale[:, None, None] * jnp.concatenate([top, bottom], 1)


def pair_jacobian_blocks(moments: PairMoments, nodes, transforms: RigidTransforms):
    """``(d r / d inc_j, d r / d inc_k)`` `(T, 12, 6)` each, for `pair_residuals`."""
    s, aj, ak, fj, fk = _pair_arms(moments, nodes, transforms.rotation_matrix)
    return _pair_block(s, aj, fj), -_pair_block(s, ak, fk)
