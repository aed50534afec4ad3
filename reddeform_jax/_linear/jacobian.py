"""The block-sparse Jacobian of all residuals w.r.t. per-node left increments (design.md §6).

Every residual term touches few nodes: a pair term (12 numbers) touches ``j`` and ``k``,
a handle (3 numbers) its K supporting nodes. Increments are node-centred: ``(v_i,
omega_i)`` moves ``T_i`` to ``y -> T_i(y) + v_i + omega_i x (T_i(y) - p_i)``, with
``p_i = T_i(g_i)``. Every block then has the form ``c [ I | -[a]x ]`` (a point moved by the
increment) or ``c [ 0 | -[f]x ]`` (a direction turned by it), so the Jacobian is stored
as those *arms* ``a, f`` and scales ``c``, and products with ``J``, ``J^T`` and ``J^T J``
are cross products, gathers and `segment_sum`s: O(terms) work, no small matrix
products, nothing of size ``n x n`` (except `dense_normal`, for the small-n direct path).

Pair term ``t`` (hand-derived, checked against autodiff in the tests), with
``e = T_j(mu) - T_k(mu)``, ``F = (R_j - R_k) L`` and ``s = sqrt(m0)``:
``de = s (v_j + omega_j x a_j - v_k - omega_k x a_k)`` with ``a_i = T_i(mu) - p_i``;
``dF[:, c] = s (omega_j x f_jc - omega_k x f_kc)`` with ``f_ic = R_i L[:, c]``.
Handle ``l``: ``dr_l = sqrt(lambda) sum_k phi_lk (v_k + omega_k x a_lk)``,
``a_lk = T_k(u_l) - p_k`` (see `reddeform_jax._terms.handles`).

Second order (`curvature`): with the exponential update ``T_i(y) -> p_i + v_i +
exp([omega_i]x) (T_i(y) - p_i)`` every residual is linear in ``v`` and, per node, a sum of
``c exp([omega]x) a`` terms, so the Hessian of ``|r|^2 / 2`` is ``J^T J`` plus one 3x3
block per node on its rotation: ``S_i = sum c (sym(r a^T) - (r . a) I)`` over the arms
``a`` of node ``i`` and the residual ``r`` they sit in (from ``1/2 omega x (omega x a)``).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.tree_util import Partial
from jaxtyping import Array, Float, Int

from .._geometry.batched import matvec, rmatvec
from .._geometry.rigid import RigidTransforms, skew
from .._terms.handles import HandleGram, Handles, point_block
from .._weights.density import PairMoments
from .spd import spd_solver

_seg = jax.ops.segment_sum

# `BlockJacobian.regularisation`'s share of the energy's stiffness (at least 1e6 eps).
REGULARISATION = 1e-10


def _point_gram(c2, a):
    """``c^2 [I, -[a]x; [a]x, |a|^2 I - a a^T]``: the Gram block of ``c [I | -[a]x]``."""
    eye = jnp.eye(3, dtype=a.dtype)
    k = skew(a)
    rr = jnp.sum(a * a, -1)[..., None, None] * eye - a[..., :, None] * a[..., None, :]
    top = jnp.concatenate([jnp.broadcast_to(eye, k.shape), -k], -1)
    return c2[..., None, None] * jnp.concatenate([top, jnp.concatenate([k, rr], -1)], -2)


def _direction_gram(c2, f):
    """Gram block of ``c [0 | -[f_c]x]`` summed over the columns ``f[..., :, c]``."""
    ff = jnp.sum(f * f, axis=(-2, -1))[..., None, None] * jnp.eye(3, dtype=f.dtype)
    rr = ff - jnp.einsum("...ac,...bc->...ab", f, f)
    out = jnp.zeros(f.shape[:-2] + (6, 6), f.dtype)
    return out.at[..., 3:, 3:].set(c2[..., None, None] * rr)


class RotatedGram(eqx.Module):
    """A symmetric block matrix ``sum_q (C_q + C_q^T)``, block ``C_q`` at ``(a, b)``, each
    in 16 numbers: ``C = [w I, -[rb]x; [ra]x, tr(mr) I - mr^T]``. It maps node ``b``'s
    increment ``(v, omega)`` to node ``a`` as ``(w v + omega x rb, ra x v + tr(mr) omega -
    mr^T omega)``.

    The handle part of ``J^T J`` has this form (`build`: `HandleGram` sums turned into the
    current pose, ``ra = R_a da``, ``rb = R_b db``, ``mr = R_a m R_b^T``), and so does
    every block coupling two pair-term nodes (`BlockJacobian.assembled`).
    """

    a: Int[Array, " Q"]
    b: Int[Array, " Q"]
    w: Float[Array, " Q"]
    ra: Float[Array, "Q 3"]
    rb: Float[Array, "Q 3"]
    mr: Float[Array, "Q 3 3"]

    @classmethod
    def build(cls, g: HandleGram, r) -> RotatedGram:
        ra = jnp.einsum("qij,qj->qi", r[g.a], g.da)
        rb = jnp.einsum("qij,qj->qi", r[g.b], g.db)
        mr = jnp.einsum("qij,qjk,qlk->qil", r[g.a], g.m, r[g.b])
        return cls(g.a, g.b, g.w, ra, rb, mr)

    def mv(self, x, num_nodes: int):
        """The product with ``x`` `(n, 6)`: both orientations of every block, one scatter."""
        tr = jnp.trace(self.mr, axis1=-2, axis2=-1)[:, None]
        v, w = x[self.b, :3], x[self.b, 3:]
        out_v = self.w[:, None] * v + jnp.cross(w, self.rb)
        out_w = jnp.cross(self.ra, v) + tr * w - rmatvec(self.mr, w)
        v, w = x[self.a, :3], x[self.a, 3:]
        back_v = self.w[:, None] * v + jnp.cross(w, self.ra)
        back_w = jnp.cross(self.rb, v) + tr * w - matvec(self.mr, w)
        out = jnp.concatenate([jnp.concatenate([out_v, out_w], -1),
                               jnp.concatenate([back_v, back_w], -1)])  # fmt: skip
        return _seg(out, jnp.concatenate([self.a, self.b]), num_nodes)

    def blocks(self) -> Float[Array, "Q 6 6"]:
        """The blocks ``C_q`` `(Q, 6, 6)`, node ``a`` (rows) by node ``b`` (columns)."""
        eye = jnp.eye(3, dtype=self.w.dtype)
        tr = jnp.trace(self.mr, axis1=-2, axis2=-1)[:, None, None]
        top = jnp.concatenate([self.w[:, None, None] * eye, -skew(self.rb)], -1)
        bottom = jnp.concatenate([skew(self.ra), tr * eye - jnp.swapaxes(self.mr, -1, -2)], -1)
        return jnp.concatenate([top, bottom], -2)

    def entries(self):
        """``(rows, cols, blocks)`` of both orientations, `(2Q,)`, `(2Q,)`, `(2Q, 6, 6)`,
        to be scattered (added) into a dense matrix."""
        c = self.blocks()
        rows, cols = jnp.concatenate([self.a, self.b]), jnp.concatenate([self.b, self.a])
        return rows, cols, jnp.concatenate([c, jnp.swapaxes(c, -1, -2)])

    def block_diagonal(self, num_nodes: int):
        c = self.blocks()
        blocks = (c + jnp.swapaxes(c, -1, -2)) * (self.a == self.b)[:, None, None]
        return _seg(blocks, self.a, num_nodes)


class BlockJacobian(eqx.Module):
    """``J`` as arms and scales; residual order is (pair terms `(T, 12)`, handles `(L, 3)`)."""

    pair_j: Int[Array, " T"]
    pair_k: Int[Array, " T"]
    pair_scale: Float[Array, " T"]
    arm_j: Float[Array, "T 3"]
    arm_k: Float[Array, "T 3"]
    dir_j: Float[Array, "T 3 3"]  # columns f_jc = R_j L[:, c]
    dir_k: Float[Array, "T 3 3"]
    handle_nodes: Int[Array, "L K"]
    handle_scale: Float[Array, "L K"]  # sqrt(lambda) phi_lk
    handle_arm: Float[Array, "L K 3"]
    gram: RotatedGram | None
    handle_block_nodes: Int[Array, "G m"] | None  # nodes under handles, grouped (`handle_block`)
    coarse: object  # a `reddeform_jax._linear.coarse.CoarseLevel` for the preconditioner, or None
    num_nodes: int = eqx.field(static=True)

    @classmethod
    def build(
        cls, moments: PairMoments, handles: Handles, nodes, transforms: RigidTransforms,
        gram: HandleGram | None = None, coarse=None,
    ):  # fmt: skip
        """The blocks at ``transforms``; pass the pose-independent `HandleGram` of the
        handles (built once per problem) to get the O(Q) handle products, and a
        `reddeform_jax._linear.coarse.CoarseLevel` at this pose to give the preconditioner a
        coarse level."""
        r = transforms.rotation_matrix
        idx = handles.indices
        rel = handles.sources[:, None, :] - nodes[idx]
        handle_arm = matvec(r[idx], rel)
        handle_scale = jnp.sqrt(handles.weight) * handles.binding.weights
        rotated = None if gram is None else RotatedGram.build(gram, r)
        return cls(
            moments.j, moments.k, *_pair_arms(moments, nodes, r),
            idx, handle_scale, handle_arm, rotated,
            None if rotated is None else _padded(handles.cliques.groups, nodes.shape[0]),
            coarse, nodes.shape[0],
        )  # fmt: skip

    def mv(self, x: Float[Array, "n 6"]):
        """``J x`` as ``(pair residuals (T, 12), handle residuals (L, 3))``."""
        return self._pairs_mv(x), self._handles_mv(x)

    def rmv(self, res, handles=None) -> Float[Array, "n 6"]:
        """``J^T r`` for ``r = (pair (T, 12), handle (L, 3))``, scattered by `segment_sum`;
        `handles`: the handles' part, summed already (`handle_gradient`), instead."""
        rp, rh = res
        return self._pairs_rmv(rp) + (self._handles_rmv(rh) if handles is None else handles)

    def normal_mv(self, x: Float[Array, "n 6"]) -> Float[Array, "n 6"]:
        """``J^T J x`` without forming ``J^T J``; the handle part per clique pair when the
        handles came with `CliquePairs` (O(Q) instead of O(L K))."""
        return self._pairs_rmv(self._pairs_mv(x)) + self._handles_normal_mv(x)

    def _handles_normal_mv(self, x):
        if self.gram is None:
            return self._handles_rmv(self._handles_mv(x))
        return self.gram.mv(x, self.num_nodes)

    def assembled(self) -> NormalBlocks:
        """``J^T J`` with its energy part assembled into 6x6 blocks (`NormalBlocks`), for
        products repeated many times at one pose (CG)."""
        # With ``B_i = s [I, -[a_i]x; 0, -[f_ic]x (c = 0, 1, 2)]`` the block coupling j to k
        # is ``-B_j^T B_k``, and ``[a]x [b]x = b a^T - (a . b) I`` gives it `RotatedGram`'s
        # form. Built from the arms so, not as products of the (12, 6) blocks, which XLA's
        # CPU backend runs as loops (44k pairs: 3 ms against 14 ms).
        s2 = self.pair_scale**2
        m = self.arm_j[:, :, None] * self.arm_k[:, None, :]
        m = m + jnp.einsum("tac,tbc->tab", self.dir_j, self.dir_k)
        coupling = RotatedGram(
            self.pair_j, self.pair_k, -s2, -s2[:, None] * self.arm_j,
            -s2[:, None] * self.arm_k, -s2[:, None, None] * m,
        )  # fmt: skip
        if self.gram is not None:  # the handles' blocks join them: one product for both
            coupling = jax.tree_util.tree_map(
                lambda a, b: jnp.concatenate([a, b]), coupling, self.gram
            )
        return NormalBlocks(self, self._pairs_block_diagonal(), coupling)

    def _pairs_mv(self, x):
        v, w = x[:, :3], x[:, 3:]
        j, k = self.pair_j, self.pair_k
        top = v[j] - v[k] + jnp.cross(w[j], self.arm_j) - jnp.cross(w[k], self.arm_k)
        turn = lambda wi, f: jnp.cross(wi[:, None, :], jnp.swapaxes(f, -1, -2))  # (T, c, a)
        dfc = turn(w[j], self.dir_j) - turn(w[k], self.dir_k)
        bottom = jnp.swapaxes(dfc, -1, -2).reshape(-1, 9)  # row-major (a, c)
        return self.pair_scale[:, None] * jnp.concatenate([top, bottom], -1)

    def _handles_mv(self, x):
        h = self.handle_nodes
        moved = x[h, :3] + jnp.cross(x[h, 3:], self.handle_arm)
        return jnp.sum(self.handle_scale[..., None] * moved, axis=1)

    def _pairs_rmv(self, rp):
        n = self.num_nodes
        rp = self.pair_scale[:, None] * rp
        rho = rp[:, :3]
        cols = jnp.swapaxes(rp[:, 3:].reshape(-1, 3, 3), -1, -2)  # (T, c, a): columns
        torque = lambda arm, f: jnp.cross(arm, rho) + jnp.sum(
            jnp.cross(jnp.swapaxes(f, -1, -2), cols), axis=1
        )
        gj = jnp.concatenate([rho, torque(self.arm_j, self.dir_j)], -1)
        gk = -jnp.concatenate([rho, torque(self.arm_k, self.dir_k)], -1)
        return _seg(gj, self.pair_j, n) + _seg(gk, self.pair_k, n)

    def _handles_rmv(self, rh):
        hr = self.handle_scale[..., None] * rh[:, None, :]
        gh = jnp.concatenate([hr, jnp.cross(self.handle_arm, hr)], -1)
        return _seg(gh.reshape(-1, 6), self.handle_nodes.reshape(-1), self.num_nodes)

    def regularisation(self) -> Float[Array, ""]:
        """The shift ``mu`` that every step's system ``J^T J + mu I`` (and its
        preconditioner) carries: `REGULARISATION` of the energy's mean translational
        stiffness per node (pose-independent, so a preconditioner built at rest has it).

        Handles that pin fewer than three independent points leave rigid motions of the
        whole shape free (one point: the rotations about it), a null space of ``J^T J``.
        The gradient has no component there, but round-off does, and an unshifted solve
        (a singular Cholesky, or CG through a preconditioner with a near-singular coarse
        level or handle block) amplified it into steps of huge spurious rotation, so the
        solver never moved. The shift bounds those components by ``eps / REGULARISATION``
        of the step; it vanishes with the gradient, so the minimiser is unchanged, and it
        slows convergence only on modes softer than ``mu``."""
        finfo = jnp.finfo(self.pair_scale.dtype)
        return max(REGULARISATION, 1e6 * float(finfo.eps)) * self.stiffness() + finfo.tiny

    def stiffness(self) -> Float[Array, ""]:
        """The energy's mean translational stiffness per node, ``2 sum_t s_t^2 / n``
        (the mean of ``m0`` in `block_diagonal`'s pair part); pose-independent. A model
        without pairs (a single node) takes the handles' instead."""
        energy = 2.0 * jnp.sum(self.pair_scale**2)
        handles = jnp.sum(self.handle_scale**2)
        return jnp.where(energy > 0, energy, handles) / self.num_nodes

    def block_diagonal(self) -> Float[Array, "n 6 6"]:
        """The 6x6 diagonal blocks of ``J^T J`` (the block-Jacobi preconditioner)."""
        n = self.num_nodes
        out = self._pairs_block_diagonal()
        if self.gram is not None:
            return out + self.gram.block_diagonal(n)
        dh = _point_gram(self.handle_scale**2, self.handle_arm).reshape(-1, 6, 6)
        return out + _seg(dh, self.handle_nodes.reshape(-1), n)

    def _pairs_block_diagonal(self):
        """Per node, its pair terms' `_point_gram` plus `_direction_gram` blocks, summed:
        ``[m0 I, -[m1]x; [m1]x, tr(M) I - M]`` with ``m0 = sum s^2``, ``m1 = sum s^2 a``
        and ``M = sum s^2 (a a^T + f f^T)``. Those 13 sums are scattered rather than the
        36 entries of each block (XLA's CPU scatter: 26 ms for the blocks at 44k pairs)."""
        s2 = jnp.concatenate([self.pair_scale, self.pair_scale]) ** 2
        a = jnp.concatenate([self.arm_j, self.arm_k])
        f = jnp.concatenate([self.dir_j, self.dir_k])
        m = a[:, :, None] * a[:, None, :] + jnp.einsum("tac,tbc->tab", f, f)
        sums = jnp.concatenate([s2[:, None], s2[:, None] * a, s2[:, None] * m.reshape(-1, 9)], 1)
        sums = _seg(sums, jnp.concatenate([self.pair_j, self.pair_k]), self.num_nodes)
        m0, m1, mm = sums[:, 0], sums[:, 1:4], sums[:, 4:].reshape(-1, 3, 3)
        eye = jnp.eye(3, dtype=sums.dtype)
        top = jnp.concatenate([m0[:, None, None] * eye, -skew(m1)], -1)
        trace = jnp.trace(mm, axis1=-2, axis2=-1)[:, None, None]
        return jnp.concatenate([top, jnp.concatenate([skew(m1), trace * eye - mm], -1)], -2)

    def handle_block(self, damping, precision="single"):
        """``r_H -> (A_HH + damping I)^-1 r_H`` for the nodes ``H`` under handles, with
        ``A = J^T J`` assembled densely on them: one block per group of
        `handle_block_nodes` `(G, m)` (padded with ``num_nodes``), coupling between groups
        left out. Stiff handles (a large ``lambda``) couple these nodes far more strongly
        than the energy does; inverting their blocks exactly takes that stiffness out of
        the conditioning that CG sees. `precision` of the stored inverses as for
        `reddeform_jax._linear.spd.spd_solver`."""
        groups, n = self.handle_block_nodes, self.num_nodes
        num, m = groups.shape
        # (group, slot) of every node; other nodes and pairs across groups go to the spare
        # group `num`, slot `m`.
        flat = groups.reshape(-1)
        group = jnp.full(n + 1, num, jnp.int32).at[flat].set(
            jnp.repeat(jnp.arange(num, dtype=jnp.int32), m)
        )[:n]
        slot = jnp.full(n + 1, m, jnp.int32).at[flat].set(
            jnp.tile(jnp.arange(m, dtype=jnp.int32), num)
        )[:n]
        normal = self.assembled()
        block = jnp.zeros((num + 1, m + 1, m + 1, 6, 6), normal.diagonal.dtype)

        def add(block, a, b, blocks):
            same = jnp.where(group[a] == group[b], group[a], num)
            return block.at[same, slot[a], slot[b]].add(blocks)

        nodes = jnp.arange(n)
        block = add(block, nodes, nodes, normal.diagonal)
        block = add(block, *normal.coupling.entries())[:num, :m, :m]
        mat = jnp.transpose(block, (0, 1, 3, 2, 4)).reshape(num, 6 * m, 6 * m)
        scale = jnp.trace(mat, axis1=-2, axis2=-1)[:, None, None] / (6 * m)
        eye = jnp.eye(6 * m, dtype=mat.dtype)
        mat = mat + (damping + 1e-12 * scale + jnp.finfo(mat.dtype).tiny) * eye
        return Partial(_grouped, spd_solver(mat, precision))

    def dense_normal(self) -> Float[Array, "6n 6n"]:
        """``J^T J`` as a dense `(6n, 6n)` matrix, assembled from blocks (small ``n`` only)."""
        n = self.num_nodes
        normal = self.assembled()
        nodes = jnp.arange(n)
        h = jnp.zeros((n, n, 6, 6), normal.diagonal.dtype).at[nodes, nodes].add(normal.diagonal)
        rows, cols, blocks = normal.coupling.entries()
        h = h.at[rows, cols].add(blocks)
        if self.gram is None:  # else the handles' blocks are among `coupling`'s
            hn, hb = self.handle_nodes, point_block(self.handle_scale, self.handle_arm)
            blocks = jnp.einsum("lpab,lqac->lpqbc", hb, hb)
            rows = jnp.broadcast_to(hn[:, :, None], blocks.shape[:3])
            cols = jnp.broadcast_to(hn[:, None, :], blocks.shape[:3])
            h = h.at[rows, cols].add(blocks)
        return jnp.transpose(h, (0, 2, 1, 3)).reshape(6 * n, 6 * n)


class NormalBlocks(eqx.Module):
    """``J^T J`` of a `BlockJacobian` with the energy pairs' part assembled: per node its
    6x6 diagonal block, per pair term the block coupling node ``j`` (rows) to ``k``
    (columns), in `RotatedGram`'s 16 numbers, followed there by the handles' blocks (one
    per clique pair) when the Jacobian has them; else the handles keep the Jacobian's own
    product.

    A product then costs gathers, cross products and one segment sum, where the
    Jacobian's own form (`BlockJacobian.normal_mv`) takes about twenty passes over the
    pairs, and reads 16 numbers per pair where explicit 6x6 blocks, applied both ways,
    read 72 (memory-bound at 10k nodes, 44k pairs)."""

    jac: BlockJacobian
    diagonal: Float[Array, "n 6 6"]
    coupling: RotatedGram  # one block per pair term, node j (a) to node k (b)

    def mv(self, x: Float[Array, "n 6"]) -> Float[Array, "n 6"]:
        out = matvec(self.diagonal, x)
        out = out + self.coupling.mv(x, self.jac.num_nodes)
        if self.jac.gram is None:
            out = out + self.jac._handles_normal_mv(x)
        return out


def _grouped(solver, r: Float[Array, "G m 6"]) -> Float[Array, "G m 6"]:
    return solver(r.reshape(r.shape[0], -1)).reshape(r.shape)


def _padded(groups, num_nodes):
    """`CliquePairs.groups` padded with ``num_nodes`` (a zero row in `handle_block`'s
    products) instead of -1."""
    return jnp.where(groups < 0, num_nodes, groups)


def handle_sums(gram: RotatedGram, centres, rotation, moments) -> tuple:
    """``(sum_l c_lk r_l, sum_l c_lk r_l a_lk^T)`` per node `(n, 3)`, `(n, 3, 3)`: the
    handles' residuals ``r_l`` against their scales ``c_lk`` and arms ``a_lk =
    R_k (u_l - g_k)`` (`BlockJacobian`), which give the handles' part of ``J^T r``
    (`handle_gradient`) and of the curvature (`curvature`'s `handles`), from the Gram
    blocks in O(Q) instead of O(L K) (`reddeform_jax._solvers.problem.Problem.gradient`).

    With ``X_k = [R_k | p_k]`` (``p_k`` the node centres `centres`) and ``h_lk = [u_l -
    g_k; 1]``, ``r_l = sum_k c_lk X_k h_lk - sqrt(lambda) u'_l``, so ``sum_l c_lk r_l
    h_lk^T = sum_j X_j G_jk - B_k``: ``G`` the handles' Gram sums (here turned into the
    pose, `gram`) and ``B`` the targets' `moments` `(n, 3, 4)`
    (`reddeform_jax._terms.handles.target_moments`)."""
    n = centres.shape[0]
    pa, pb = centres[gram.a], centres[gram.b]
    w = gram.w[:, None]
    outer = lambda p, q: p[:, :, None] * q[:, None, :]
    to_b = jnp.concatenate([gram.ra + w * pa, (gram.mr + outer(pa, gram.rb)).reshape(-1, 9)], 1)
    mr_t = jnp.swapaxes(gram.mr, -1, -2)
    to_a = jnp.concatenate([gram.rb + w * pb, (mr_t + outer(pb, gram.ra)).reshape(-1, 9)], 1)
    sums = _seg(jnp.concatenate([to_b, to_a]), jnp.concatenate([gram.b, gram.a]), n)
    force = sums[:, :3] - moments[:, :, 3]
    moment = sums[:, 3:].reshape(n, 3, 3) - jnp.einsum("nac,nbc->nab", moments[:, :, :3], rotation)
    return force, moment


def handle_gradient(force, moment) -> Float[Array, "n 6"]:
    """The handles' part of ``J^T r`` from `handle_sums`: ``(sum c r, sum c a x r)``."""
    skew_part = moment - jnp.swapaxes(moment, -1, -2)  # sum c (r a^T - a r^T)
    torque = jnp.stack([skew_part[:, 2, 1], skew_part[:, 0, 2], skew_part[:, 1, 0]], -1)
    return jnp.concatenate([force, torque], -1)


def curvature(jac: BlockJacobian, res, handles=None) -> Float[Array, "n 3 3"]:
    """The residual-curvature blocks ``S_i`` `(n, 3, 3)` at residuals ``res`` (see the module
    docstring): ``J^T J + blockdiag(0, S_i)`` is the exact Hessian of ``|r|^2 / 2`` for the
    exponential update, so Newton's method converges quadratically where Gauss–Newton,
    with a residual that does not vanish at the optimum, converges only linearly.
    `handles`: the handles' ``sum c r a^T`` `(n, 3, 3)` (`handle_sums`), used instead of
    summing over the handle residuals ``res[1]``."""
    rp, rh = res
    s = jac.pair_scale[:, None, None]
    cols = rp[:, 3:].reshape(-1, 3, 3)  # (T, a, c): residual column c of F
    outer = lambda arm, f: s * (
        rp[:, :3, None] * arm[:, None, :] + jnp.einsum("tac,tbc->tab", cols, f)
    )
    m = _seg(outer(jac.arm_j, jac.dir_j), jac.pair_j, jac.num_nodes)
    m = m - _seg(outer(jac.arm_k, jac.dir_k), jac.pair_k, jac.num_nodes)
    if handles is None:
        mh = jac.handle_scale[..., None, None] * rh[:, None, :, None] * jac.handle_arm[..., None, :]
        handles = _seg(mh.reshape(-1, 3, 3), jac.handle_nodes.reshape(-1), jac.num_nodes)
    m = m + handles
    eye = jnp.eye(3, dtype=m.dtype)
    trace = jnp.trace(m, axis1=-2, axis2=-1)[:, None, None]
    return 0.5 * (m + jnp.swapaxes(m, -1, -2)) - trace * eye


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
