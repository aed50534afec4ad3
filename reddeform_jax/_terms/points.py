"""Points bound to the model, pulled towards targets: handles, landmarks, scan data.

A `PointTerm` holds L points ``u_l`` bound to their K nodes (a `Binding`), their targets
``t_l``, a scalar weight ``lambda``, optional per-point weights ``w_l`` (robust IRLS sets
them) and an optional projector ``P_l`` `(m, 3)` per point. Its residual is

    r_l = sqrt(lambda w_l) P_l (D(u_l) - t_l),

``m`` numbers per point (3 without a projector). Point-to-plane data takes ``P = n^T``
(the scalar ``n . (D(u) - t)``) or ``P = n n^T``; both give the same objective.

Under node-centred left increments (design.md §4, §7), with ``c_lk = sqrt(lambda w_l)
phi_lk`` and the arm ``a_lk = T_k(u_l) - p_k``:
``dr_l = P_l sum_k c_lk (v_k + omega_k x a_lk)``, so ``J^T r`` sums ``(c rho, c a x rho)``
with ``rho = P^T r``, and the curvature sums ``c rho a^T`` (`reddeform_jax._terms.term`).

Unprojected points with `CliquePairs` take a faster route: their ``J^T J`` is summed per
node pair once (`HandleGram`), turned into each pose in O(Q) (`rotated_gram`), and in
float64 their gradient comes from those sums too (`handle_sums`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._geometry.batched import matvec
from .._geometry.rigid import RigidTransforms, skew
from .._model.deform import blend
from .._weights.families import Binding
from .cliques import CliquePairs, HandleGram
from .term import (
    AbstractTerm,
    AbstractTermJacobian,
    RotatedGram,
    over_filled,
    point_block,
    point_gram,
)

_seg = jax.ops.segment_sum
# Elements of one chunk of a dense Jacobian in `PointJacobian.dense_normal` (32 MiB of
# float64).
DENSE_ROWS = 2**22


def _safe_sqrt(x):
    """``sqrt(x)`` with a zero (not infinite) derivative at ``x = 0``."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


class PointTerm(AbstractTerm):
    """Bound points and their targets (see the module docstring).

    **Fields:** `sources` `(L, 3)` rest positions ``u_l``; `targets` `(L, 3)` ``t_l``;
    `binding` their sparse weights (`(L, K)` indices and ``phi``); `weight` the scalar
    ``lambda``; `cliques` (optional) their `CliquePairs`; `point_weights` (optional)
    `(L,)` ``w_l >= 0``; `projector` (optional) `(L, m, 3)` ``P_l``; `gram` and
    `target_moments`: what `prepared` sums (the `HandleGram` and, in float64,
    `target_moments`), or None.
    """

    sources: Float[Array, "L 3"]
    targets: Float[Array, "L 3"]
    binding: Binding
    weight: Float[Array, ""]
    cliques: CliquePairs | None = None
    point_weights: Float[Array, " L"] | None = None
    projector: Float[Array, "L m 3"] | None = None
    gram: HandleGram | None = None
    target_moments: Float[Array, "n 3 4"] | None = None

    @classmethod
    def point_to_plane(cls, sources, targets, normals, binding, weight, *, point_weights=None,
                       scalar: bool = True) -> PointTerm:  # fmt: skip
        """Points pulled onto the planes through `targets` `(L, 3)` with unit `normals`
        `(L, 3)`: the residual ``n . (D(u) - t)`` (`scalar`) or ``n n^T (D(u) - t)``."""
        n = jnp.asarray(normals)
        projector = n[:, None, :] if scalar else n[:, :, None] * n[:, None, :]
        return cls(sources, targets, binding, weight, None, point_weights, projector)

    @property
    def indices(self) -> Int[Array, "L K"]:
        return self.binding.indices

    @property
    def roots(self) -> Float[Array, " L"] | Float[Array, ""]:
        """``sqrt(lambda w_l)`` `(L,)`, or ``sqrt(lambda)`` without point weights."""
        if self.point_weights is None:
            return jnp.sqrt(self.weight)
        return _safe_sqrt(self.weight * self.point_weights)

    @property
    def scales(self) -> Float[Array, "L K"]:
        """``c_lk = sqrt(lambda w_l) phi_lk``."""
        roots = self.roots
        return (roots if roots.ndim == 0 else roots[:, None]) * self.binding.weights

    @property
    def sums_gram(self) -> bool:
        """Whether products take the per-pair Gram sums (`gram` present)."""
        return self.gram is not None

    def residuals(self, nodes, transforms: RigidTransforms):
        """``sqrt(lambda w_l) P_l (D(u_l) - t_l)``: `(L, m)` (`(L, 3)` unprojected)."""
        d = blend(nodes, transforms, self.sources, self.binding) - self.targets
        if self.projector is not None:
            d = jnp.einsum("lma,la->lm", self.projector, d)
        roots = self.roots
        return (roots if roots.ndim == 0 else roots[:, None]) * d

    def jacobian(self, nodes, transforms: RigidTransforms) -> PointJacobian:
        r = transforms.rotation_matrix
        idx = self.indices
        arm = matvec(r[idx], self.sources[:, None, :] - nodes[idx])
        gram = None if self.gram is None else rotated_gram(self.gram, r)
        # A projected term's rows, formed once for every product of a linear solve.
        rows = None
        if self.projector is not None and gram is None:
            rows = _point_blocks(self.scales, arm, self.projector)
        return PointJacobian(idx, self.scales, arm, self.projector, gram, nodes.shape[0], rows)

    def jacobian_blocks(self, nodes, transforms: RigidTransforms, *, frame: str = "node"):
        """Blocks ``d r_l / d(increment of node indices[l, k])`` `(L, K, m, 6)` (`m = 3`
        unprojected). ``frame="node"``: increments ``(v, omega)`` about the node centre
        ``p_j``; ``frame="world"``: the paper's ``(cbar, c)`` about the world origin
        (``A_j(y) = y + cbar_j + c_j x y``)."""
        idx = self.indices
        centre = (nodes + transforms.translation)[idx]  # p_j = T_j(g_j)
        rel = self.sources[:, None, :] - nodes[idx]
        moved = jnp.einsum("lkab,lkb->lka", transforms.rotation_matrix[idx], rel) + centre
        if frame == "node":
            arm = moved - centre
        elif frame == "world":
            arm = moved
        else:
            raise ValueError(f"frame must be 'node' or 'world', got {frame!r}")
        return _point_blocks(self.scales, arm, self.projector)

    def normalised(self, centre, scale) -> PointTerm:
        to = lambda x: (x - centre) / scale
        return eqx.tree_at(
            lambda h: (h.sources, h.targets), self, (to(self.sources), to(self.targets))
        )

    def block_groups(self, num_nodes):
        """The nodes under the points in the groups of `CliquePairs` (with clique sums)."""
        if self.gram is None:
            return None
        groups = self.cliques.groups
        return jnp.where(groups < 0, num_nodes, groups), self.cliques.groups_filled

    def prepared(self, nodes) -> PointTerm:
        """With the `HandleGram` (where there are `cliques` and no projector) and, in
        float64, the targets' moments (`target_moments`) attached."""
        if self.cliques is None or self.projector is not None:
            return self
        out = eqx.tree_at(lambda h: h.gram, self, HandleGram.build(self, nodes),
                          is_leaf=lambda x: x is None)  # fmt: skip
        return out.with_targets(self.targets, nodes)

    def with_targets(self, targets, nodes) -> PointTerm:
        """The same term with `targets` (in its own coordinates), `target_moments`
        refreshed where it keeps them."""
        out = eqx.tree_at(lambda h: h.targets, self, targets)
        if not _sums_gradient(out, nodes):
            return out
        return eqx.tree_at(lambda h: h.target_moments, out, target_moments(out, nodes),
                           is_leaf=lambda x: x is None)  # fmt: skip

    def gradient(self, nodes, transforms, jac, r):
        """With the Gram sums and the targets' moments (float64), the gradient comes from
        them (`handle_sums`), not from the L residuals: at the armadillo's 3,559 handles
        on 8 nodes each, a scatter of 28k rows per step becomes one of 1.2k. That form
        subtracts sums of size ``lambda |u|^2`` to get the residuals' share, so it loses
        about ``|u| / |D(u) - u'|`` ulps: in float64 solutions move by ~1e-12 of the
        diagonal (the armadillo), in float32 it would swamp the gradient near a
        minimiser, which therefore keeps the sum over the points."""
        if self.target_moments is None or jac.gram is None:
            return jac.rmv(r), None
        centres = nodes + transforms.translation
        force, moment = handle_sums(
            jac.gram, centres, transforms.rotation_matrix, self.target_moments
        )
        return handle_gradient(force, moment), moment

    def motion_gram(self, nodes, transforms, r, centre):
        # A global motion moves every D(u_l) by v + omega x (D(u_l) - c).
        roots = jnp.broadcast_to(self.roots, self.sources.shape[:1])
        if self.projector is None:  # D(u_l) from the residual itself
            c2 = roots**2
            safe = jnp.where(roots > 0, roots, 1.0)[:, None]
            arm = jnp.where(roots[:, None] > 0, r / safe, 0.0) + self.targets - centre
            eye = jnp.eye(3, dtype=arm.dtype)
            ca = c2[:, None] * arm
            cross = -skew(jnp.sum(ca, axis=0))
            turned = jnp.sum(ca * arm) * eye - ca.T @ arm
            return jnp.block([[jnp.sum(c2) * eye, cross], [cross.T, turned]])
        arm = blend(nodes, transforms, self.sources, self.binding) - centre
        rows = _point_blocks(roots[:, None], arm[:, None], self.projector).reshape(-1, 6)
        return rows.T @ rows


def _sums_gradient(term: PointTerm, nodes) -> bool:
    """Whether `PointTerm.gradient` takes the Gram route: with `gram`, in float64."""
    return term.gram is not None and bool(jnp.finfo(nodes.dtype).eps < 1e-10)


def target_moments(points: PointTerm, nodes: Float[Array, "n 3"]) -> Float[Array, "n 3 4"]:
    """``B_k = lambda sum_l w_l phi_lk t_l [u_l - g_k; 1]^T`` per node `(n, 3, 4)`: what
    the targets contribute to the points' gradient (`handle_sums`), gathered once per set
    of targets."""
    idx, phi = points.indices, points.binding.weights
    rel = points.sources[:, None, :] - nodes[idx]
    h = jnp.concatenate([rel, jnp.ones_like(rel[..., :1])], -1)  # (L, K, 4)
    weight = points.weight if points.point_weights is None else (
        points.weight * points.point_weights[:, None])  # fmt: skip
    goal = (weight * phi)[..., None] * points.targets[:, None, :]  # (L, K, 3)
    outer = goal[..., :, None] * h[..., None, :]
    return jax.ops.segment_sum(outer.reshape(-1, 3, 4), idx.reshape(-1), nodes.shape[0])


def _gram_rows(g: HandleGram) -> tuple:
    return g.a, g.b, g.w, g.da, g.db, g.m


def rotated_gram(g: HandleGram, r) -> RotatedGram:
    """The points' ``J^T J`` at node rotations ``r`` `(n, 3, 3)` from its rest-frame sums:
    ``ra = R_a da``, ``rb = R_b db``, ``mr = R_a m R_b^T``; of a padded table, its filled
    rows turned and the padding left zero (`over_filled`)."""
    if g.filled is not None:
        size = g.w.shape[0]

        def leading(s):
            turned = rotated_gram(HandleGram(*(x[:s] for x in _gram_rows(g))), r)
            pad = lambda x: jnp.concatenate([x, jnp.zeros((size - s,) + x.shape[1:], x.dtype)])
            return tuple(pad(x) for x in (turned.ra, turned.rb, turned.mr))

        ra, rb, mr = over_filled(leading, g.filled, size)
        return RotatedGram(g.a, g.b, g.w, ra, rb, mr, g.filled)
    ra = jnp.einsum("qij,qj->qi", r[g.a], g.da)
    rb = jnp.einsum("qij,qj->qi", r[g.b], g.db)
    mr = jnp.einsum("qij,qjk,qlk->qil", r[g.a], g.m, r[g.b])
    return RotatedGram(g.a, g.b, g.w, ra, rb, mr, g.filled)


def _point_blocks(c: Float[Array, "L K"], arm: Float[Array, "L K 3"],
                  projector: Float[Array, "L m 3"] | None) -> Float[Array, "L K m 6"]:
    """A point term's Jacobian blocks ``c_lk P_l [I | -[a_lk]x]``: without a projector
    `point_block`, with one ``c_lk [P_l | a_lk x P_l]`` (each row ``p`` of ``P_l`` gives
    ``-p^T [a]x = (a x p)^T``), formed without the unprojected blocks."""
    if projector is None:
        return point_block(c, arm)
    p = jnp.broadcast_to(projector[:, None], arm.shape[:2] + projector.shape[1:])
    return c[..., None, None] * jnp.concatenate([p, jnp.cross(arm[:, :, None, :], p)], -1)


class PointJacobian(AbstractTermJacobian):
    """A `PointTerm`'s Jacobian: per (point, node) the scale ``c_lk`` and the arm
    ``a_lk``, the projectors, (with clique sums) ``J^T J`` as a `RotatedGram`, and (with
    projectors) the Jacobian's rows ``d r_lm / d(increment of node k)`` `(L, K, m, 6)`,
    which the products take. One ``J^T J z`` of a fit's data term (the bunny's 3,485
    points on 9 nodes each, point-to-plane; ``python -m benchmarks.ynn_fusions``, two
    runs) took 0.55x and 1.07x the time over them that it took from the arms (the
    quieter run first), and with the library's compile options 0.55-0.66x the time it
    took with XLA's defaults."""

    nodes: Int[Array, "L K"]
    scale: Float[Array, "L K"]
    arm: Float[Array, "L K 3"]
    projector: Float[Array, "L m 3"] | None
    gram: RotatedGram | None
    num_nodes: int = eqx.field(static=True)
    rows: Float[Array, "L K m 6"] | None = None

    def blocks(self) -> Float[Array, "L K m 6"]:
        """``d r_l / d(increment of node nodes[l, k])`` (`m = 3` unprojected)."""
        if self.rows is not None:
            return self.rows
        return _point_blocks(self.scale, self.arm, self.projector)

    def mv(self, x):
        h = self.nodes
        if self.rows is not None:
            # Per residual row, the product in the rows' own (L, K, 6) layout, then one
            # contiguous sum over its K 6 entries: over the rows transposed to (L, m, K 6),
            # XLA's CPU backend materialised the product in a copy first. Of the forms
            # tried on a fit's scalar rows, the fastest under the library's compile options
            # and XLA's defaults alike (`python -m benchmarks.kernel_forms`).
            num, k, m, _ = self.rows.shape
            xh = x[h]
            return jnp.stack([jnp.sum((self.rows[:, :, c] * xh).reshape(num, k * 6), -1)
                              for c in range(m)], -1)  # fmt: skip
        moved = x[h, :3] + jnp.cross(x[h, 3:], self.arm)
        out = jnp.sum(self.scale[..., None] * moved, axis=1)
        if self.projector is not None:
            out = jnp.einsum("lma,la->lm", self.projector, out)
        return out

    def rmv(self, r):
        if self.rows is not None:
            if r.shape[-1] == 1:  # no sum over one row: under XLA's default options
                # (a caller's jit) that sum doubled the product's time
                g = self.rows[:, :, 0] * r[:, None, :1]
            else:
                g = jnp.sum(self.rows * r[:, None, :, None], axis=2)
            return _seg(g.reshape(-1, 6), self.nodes.reshape(-1), self.num_nodes)
        if self.projector is not None:
            r = jnp.einsum("lma,lm->la", self.projector, r)
        hr = self.scale[..., None] * r[:, None, :]
        gh = jnp.concatenate([hr, jnp.cross(self.arm, hr)], -1)
        return _seg(gh.reshape(-1, 6), self.nodes.reshape(-1), self.num_nodes)

    def normal_mv(self, x):
        if self.gram is None:
            return self.rmv(self.mv(x))
        return self.gram.mv(x, self.num_nodes)

    def block_diagonal(self):
        n = self.num_nodes
        if self.gram is not None:
            return self.gram.block_diagonal(n)
        if self.projector is None:
            blocks = point_gram(self.scale**2, self.arm)
        else:  # products of the rows, not XLA's CPU dots over (L, K) batches of 6 x 3
            b = self.blocks()
            blocks = jnp.sum(b[..., :, None] * b[..., None, :], axis=-3)
        return _seg(blocks.reshape(-1, 6, 6), self.nodes.reshape(-1), n)

    def normal_parts(self):
        if self.gram is not None:  # its own blocks (a, a) among them
            return None, self.gram, False
        return None, None, True

    def entries(self):
        if self.gram is not None:
            return super().entries()
        blocks = self.blocks()
        h = self.nodes
        pairs = jnp.einsum("lpab,lqac->lpqbc", blocks, blocks)
        rows = jnp.broadcast_to(h[:, :, None], pairs.shape[:3]).reshape(-1)
        cols = jnp.broadcast_to(h[:, None, :], pairs.shape[:3]).reshape(-1)
        return rows, cols, pairs.reshape(-1, 6, 6)

    def dense_normal(self):
        """Without clique sums, ``J^T J`` from ``J`` written densely, a chunk of points
        at a time (`DENSE_ROWS`), and multiplied: adding every point's ``K^2`` blocks
        into place instead cost XLA's CPU scatter 0.1 s for 3.5k points on 18 clusters
        (the fit's coarse level), against a few milliseconds."""
        if self.gram is not None:
            return super().dense_normal()
        blocks = self.blocks()
        num, k, m, _ = blocks.shape
        n = self.num_nodes
        chunk = max(1, min(num, DENSE_ROWS // (m * 6 * n)))
        count = -(-num // chunk)
        pad = count * chunk - num
        blocks = jnp.pad(blocks, ((0, pad), (0, 0), (0, 0), (0, 0)))  # zero rows
        nodes = jnp.pad(self.nodes, ((0, pad), (0, 0)))
        rows = jnp.arange(chunk)[:, None]

        def add(normal, part):
            b, h = part
            dense = jnp.zeros((chunk, n, m, 6), b.dtype).at[rows, h].add(b)
            flat = jnp.transpose(dense, (0, 2, 1, 3)).reshape(chunk * m, 6 * n)
            return normal + flat.T @ flat, None

        parts = (blocks.reshape(count, chunk, k, m, 6), nodes.reshape(count, chunk, k))
        zero = jnp.zeros((6 * n, 6 * n), blocks.dtype)
        return jax.lax.scan(add, zero, parts)[0]

    def coupled(self):
        # Without clique sums the preconditioner's staleness is judged on the other
        # terms' couplings alone (the nodes under points turn with their neighbours).
        if self.gram is None:
            return None
        return self.gram.a, self.gram.b, self.gram.filled

    def curvature_sums(self, r):
        if self.projector is not None:
            r = jnp.einsum("lma,lm->la", self.projector, r)
        mh = self.scale[..., None, None] * r[:, None, :, None] * self.arm[..., None, :]
        return _seg(mh.reshape(-1, 3, 3), self.nodes.reshape(-1), self.num_nodes)

    def stiffness(self):
        c2 = self.scale**2
        if self.projector is None:
            return jnp.sum(c2)
        g = jnp.sum(self.projector**2, axis=(-2, -1))  # tr(P^T P)
        return jnp.sum(c2 * g[:, None]) / 3.0

    def coarsened(self, labels, offset, num) -> PointJacobian:
        gram = None if self.gram is None else self.gram.coarsened(labels, offset)
        return PointJacobian(
            labels[self.nodes], self.scale, self.arm + offset[self.nodes], self.projector,
            gram, num,
        )  # fmt: skip


def handle_sums(gram: RotatedGram, centres, rotation, moments) -> tuple:
    """``(sum_l c_lk r_l, sum_l c_lk r_l a_lk^T)`` per node `(n, 3)`, `(n, 3, 3)`: the
    unprojected points' residuals ``r_l`` against their scales ``c_lk`` and arms ``a_lk =
    R_k (u_l - g_k)``, which give the points' part of ``J^T r`` (`handle_gradient`) and of
    the curvature sums, from the Gram blocks in O(Q) instead of O(L K).

    With ``X_k = [R_k | p_k]`` (``p_k`` the node centres `centres`) and ``h_lk = [u_l -
    g_k; 1]``, ``r_l = sum_k c_lk X_k h_lk - sqrt(lambda w_l) t_l``, so ``sum_l c_lk r_l
    h_lk^T = sum_j X_j G_jk - B_k``: ``G`` the points' Gram sums (here turned into the
    pose, `gram`) and ``B`` the targets' `moments` `(n, 3, 4)` (`target_moments`)."""
    n = centres.shape[0]
    if gram.filled is not None:
        sums = over_filled(lambda s: _pair_sums(gram.leading(s), centres), gram.filled,
                           gram.size)  # fmt: skip
    else:
        sums = _pair_sums(gram, centres)
    force = sums[:, :3] - moments[:, :, 3]
    moment = sums[:, 3:].reshape(n, 3, 3) - jnp.einsum("nac,nbc->nab", moments[:, :, :3], rotation)
    return force, moment


def _pair_sums(gram: RotatedGram, centres) -> Float[Array, "n 12"]:
    """``sum_j X_j G_jk`` per node ``k`` of `handle_sums`, flattened: force, then moment."""
    n = centres.shape[0]
    pa, pb = centres[gram.a], centres[gram.b]
    w = gram.w[:, None]
    outer = lambda p, q: p[:, :, None] * q[:, None, :]
    to_b = jnp.concatenate([gram.ra + w * pa, (gram.mr + outer(pa, gram.rb)).reshape(-1, 9)], 1)
    mr_t = jnp.swapaxes(gram.mr, -1, -2)
    to_a = jnp.concatenate([gram.rb + w * pb, (mr_t + outer(pb, gram.ra)).reshape(-1, 9)], 1)
    return _seg(jnp.concatenate([to_b, to_a]), jnp.concatenate([gram.b, gram.a]), n)


def handle_gradient(force, moment) -> Float[Array, "n 6"]:
    """The points' part of ``J^T r`` from `handle_sums`: ``(sum c r, sum c a x r)``."""
    skew_part = moment - jnp.swapaxes(moment, -1, -2)  # sum c (r a^T - a r^T)
    torque = jnp.stack([skew_part[:, 2, 1], skew_part[:, 0, 2], skew_part[:, 1, 0]], -1)
    return jnp.concatenate([force, torque], -1)
