"""The block-sparse Jacobian of a sum of terms w.r.t. per-node left increments (design.md §7).

A `BlockJacobian` is a tuple of the terms' own Jacobians
(`reddeform_jax._terms.term.AbstractTermJacobian`), in the problem's term order, so its
residuals are a tuple too. Its products are the terms' products summed; ``J^T J`` is
assembled from what the terms expose (`NormalBlocks`: diagonal blocks, couplings in one
`RotatedGram`, and the products of the terms that keep theirs matrix-free). Nothing here
knows which kinds of terms there are: O(terms) work, no small matrix products, nothing of
size ``n x n`` (except `dense_normal`, for the small-n direct path).

Second order (`curvature`): the Hessian of ``|r|^2 / 2`` under the exponential update is
``J^T J`` plus one 3x3 block per node on its rotation, from the terms' curvature sums
(`reddeform_jax._terms.term`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.tree_util import Partial
from jaxtyping import Array, Float, Int

from .._geometry.batched import matvec
from .._geometry.rigid import RigidTransforms
from .._terms.cliques import HandleGram
from .._terms.pairs import PairTerm, pair_jacobian_blocks as pair_jacobian_blocks
from .._terms.points import PointTerm
from .._terms.term import RotatedGram as RotatedGram, dense_from_blocks, filled_sizes
from .._weights.density import PairMoments
from .spd import spd_leading, spd_solver

_seg = jax.ops.segment_sum

# Where `over_filled` stops cutting a padded table of node groups (columns): no cut of a
# traced table (`TRACED_GROUP_WIDTH` columns), whose width costs little.
GROUP_FLOOR = 32

# `BlockJacobian.regularisation`'s share of the energy's stiffness (at least 1e6 eps).
REGULARISATION = 1e-10


class BlockJacobian(eqx.Module):
    """``J`` of a sum of terms: `terms`, one `AbstractTermJacobian` each (residuals are
    a tuple in that order); `groups` `(G, m)`, nodes the preconditioner inverts together
    (`grouped_block`), padded with ``num_nodes``, or None, and `groups_filled` `(2,)`
    the rows and columns they fill where the table is padded to a static bound
    (`AbstractTerm.block_groups`); `coarse`, a `reddeform_jax._linear.coarse.CoarseLevel`
    for the preconditioner, or None."""

    terms: tuple
    groups: Int[Array, "G m"] | None
    coarse: object
    num_nodes: int = eqx.field(static=True)
    groups_filled: Int[Array, "2"] | None = None

    @classmethod
    def of_terms(cls, terms, nodes, transforms: RigidTransforms, coarse=None) -> BlockJacobian:
        """The Jacobian of `terms` (`AbstractTerm`s) at ``transforms``; its groups are
        those of the first term that offers any (`AbstractTerm.block_groups`)."""
        n = nodes.shape[0]
        offered = (term.block_groups(n) for term in terms)
        groups, filled = next((g for g in offered if g is not None), (None, None))
        jacs = tuple(term.jacobian(nodes, transforms) for term in terms)
        return cls(jacs, groups, coarse, n, filled)

    @classmethod
    def build(
        cls, moments: PairMoments, handles: PointTerm, nodes, transforms: RigidTransforms,
        gram: HandleGram | None = None, coarse=None,
    ):  # fmt: skip
        """The energy and handle terms' Jacobian at ``transforms``; pass the
        pose-independent `HandleGram` of the handles (built once per problem) to get the
        O(Q) handle products, and a `reddeform_jax._linear.coarse.CoarseLevel` at this
        pose to give the preconditioner a coarse level."""
        handles = eqx.tree_at(lambda h: h.gram, handles, gram, is_leaf=lambda x: x is None)
        return cls.of_terms((PairTerm(moments), handles), nodes, transforms, coarse)

    @property
    def handle_block_nodes(self):
        """`groups` (the nodes under handles, grouped), by its former name."""
        return self.groups

    def mv(self, x: Float[Array, "n 6"]) -> tuple:
        """``J x``: one residual-shaped array per term."""
        return tuple(t.mv(x) for t in self.terms)

    def rmv(self, res) -> Float[Array, "n 6"]:
        """``J^T r`` for ``r`` one array per term."""
        return _total(t.rmv(r) for t, r in zip(self.terms, res, strict=True))

    def normal_mv(self, x: Float[Array, "n 6"]) -> Float[Array, "n 6"]:
        """``J^T J x`` without forming ``J^T J`` (each term its own way)."""
        return _total(t.normal_mv(x) for t in self.terms)

    def assembled(self) -> NormalBlocks:
        """``J^T J`` as the terms expose it (`NormalBlocks`), for products repeated many
        times at one pose (CG)."""
        diagonal, coupling, free = [], [], []
        for t in self.terms:
            d, c, matrix_free = t.normal_parts()
            if matrix_free:
                free.append(t)
                continue
            if d is not None:
                diagonal.append(d)
            if c is not None:
                coupling.append(c)
        # One product for all the unpadded ones; a padded table (`RotatedGram.filled`)
        # keeps its own, over its filled rows.
        whole = [c for c in coupling if c.filled is None]
        padded = tuple(c for c in coupling if c.filled is not None)
        if whole:
            whole = (jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *whole),)
        coupling = tuple(whole) + padded
        n = self.num_nodes
        diagonal = _total(diagonal) if diagonal else jnp.zeros((n, 6, 6), self.dtype)
        return NormalBlocks(diagonal, coupling, tuple(free), n)

    @property
    def dtype(self):
        leaves = jax.tree_util.tree_leaves(self.terms)
        return next(x.dtype for x in leaves if jnp.issubdtype(x.dtype, jnp.floating))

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
        stiffness = self.stiffness()
        finfo = jnp.finfo(stiffness.dtype)
        return max(REGULARISATION, 1e6 * float(finfo.eps)) * stiffness + finfo.tiny

    def stiffness(self) -> Float[Array, ""]:
        """The energy terms' mean translational stiffness per node (the mean of ``m0``
        in `block_diagonal`'s pair part); pose-independent. A problem without energy (a
        single node) takes the other terms' instead."""
        energy = [t.stiffness() for t in self.terms if t.regularises]
        others = [t.stiffness() for t in self.terms if not t.regularises]
        energy = _total(energy) if energy else jnp.zeros((), self.dtype)
        others = _total(others) if others else jnp.zeros((), self.dtype)
        return jnp.where(energy > 0, energy, others) / self.num_nodes

    def block_diagonal(self) -> Float[Array, "n 6 6"]:
        """The 6x6 diagonal blocks of ``J^T J`` (the block-Jacobi preconditioner)."""
        return _total(t.block_diagonal() for t in self.terms)

    def grouped_block(self, damping, precision="single"):
        """``r_H -> (A_HH + damping I)^-1 r_H`` for the nodes ``H`` of `groups`, with
        ``A = J^T J`` assembled densely on them: one block per group `(G, m)` (padded with
        ``num_nodes``), coupling between groups left out. Stiff handles (a large
        ``lambda``) couple these nodes far more strongly than the energy does; inverting
        their blocks exactly takes that stiffness out of the conditioning that CG sees.
        `precision` of the stored inverses as for `reddeform_jax._linear.spd.spd_solver`."""
        groups, n = self.groups, self.num_nodes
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
        for rows, cols, blocks in normal.entries():
            block = add(block, rows, cols, blocks)
        block = block[:num, :m, :m]
        mat = jnp.transpose(block, (0, 1, 3, 2, 4)).reshape(num, 6 * m, 6 * m)
        scale = jnp.trace(mat, axis1=-2, axis2=-1)[:, None, None] / (6 * m)
        eye = jnp.eye(6 * m, dtype=mat.dtype)
        mat = mat + (damping + 1e-12 * scale + jnp.finfo(mat.dtype).tiny) * eye
        solver = spd_solver(mat, precision)
        # Of a padded table, also the solvers of the leading slots the groups may fill
        # (`reddeform_jax._linear.cg`'s product takes the one they do): a padded slot is
        # coupled to nothing, so their inverses are the leading parts of the whole one.
        widths = [m] if self.groups_filled is None else filled_sizes(m, floor=GROUP_FLOOR)
        return Partial(_grouped, {w: spd_leading(solver, 6 * w) for w in widths})

    def dense_normal(self) -> Float[Array, "dof dof"]:
        """``J^T J`` as a dense `(6n, 6n)` matrix, assembled from blocks (small ``n`` only)."""
        normal = self.assembled()
        nodes = jnp.arange(self.num_nodes)
        rows, cols, blocks = nodes, nodes, normal.diagonal
        for coupling in normal.coupling:
            r, c, b = coupling.entries()
            rows = jnp.concatenate([rows, r.astype(rows.dtype)])
            cols = jnp.concatenate([cols, c.astype(cols.dtype)])
            blocks = jnp.concatenate([blocks, b])
        out = dense_from_blocks(self.num_nodes, rows, cols, blocks)
        # Matrix-free terms form theirs as they can best (`AbstractTermJacobian.dense_normal`).
        return _total([out] + [t.dense_normal() for t in normal.free])


def _total(parts):
    parts = iter(parts)
    out = next(parts)
    for p in parts:
        out = out + p
    return out


class NormalBlocks(eqx.Module):
    """``J^T J`` of a `BlockJacobian` as its terms expose it: per node the 6x6 diagonal
    blocks they assemble, every coupling they give in `RotatedGram`'s 16 numbers (the
    energy's pair terms, the handles' clique pairs: one table, and each padded one
    apart), and the terms that keep their own matrix-free product (`free`).

    A product then costs gathers, cross products and one segment sum, where the
    Jacobian's own form (`BlockJacobian.normal_mv`) takes about twenty passes over the
    pairs, and reads 16 numbers per pair where explicit 6x6 blocks, applied both ways,
    read 72 (memory-bound at 10k nodes, 44k pairs)."""

    diagonal: Float[Array, "n 6 6"]
    coupling: tuple  # of RotatedGram
    free: tuple
    num_nodes: int = eqx.field(static=True)

    def mv(self, x: Float[Array, "n 6"]) -> Float[Array, "n 6"]:
        out = matvec(self.diagonal, x)
        for coupling in self.coupling:
            out = out + coupling.mv(x, self.num_nodes)
        for t in self.free:
            out = out + t.normal_mv(x)
        return out

    def entries(self) -> list:
        """``[(rows, cols, blocks), ...]`` of everything but `diagonal`, to be added into
        a dense matrix."""
        out = [c.entries() for c in self.coupling]
        return out + [t.entries() for t in self.free]


def _grouped(solvers: dict, r: Float[Array, "g w 6"]) -> Float[Array, "g w 6"]:
    """The first ``g`` groups' blocks solved by ``solvers[w]``, for their leading ``w``
    slots."""
    g, w = r.shape[:2]
    return spd_leading(solvers[w], 6 * w, g)(r.reshape(g, -1)).reshape(r.shape)


def curvature(jac: BlockJacobian, res, sums=None) -> Float[Array, "n 3 3"]:
    """The residual-curvature blocks ``S_i`` `(n, 3, 3)` at residuals ``res`` (one array per
    term; see `reddeform_jax._terms.term`): ``J^T J + blockdiag(0, S_i)`` is the exact
    Hessian of ``|r|^2 / 2`` for the exponential update, so Newton's method converges
    quadratically where Gauss–Newton, with a residual that does not vanish at the optimum,
    converges only linearly. `sums`: per term its curvature sums computed already (the
    second value of `reddeform_jax._solvers.problem.Problem.gradient`), or None, used
    instead of summing over that term's residuals."""
    if sums is None:
        sums = (None,) * len(jac.terms)
    m = _total(
        t.curvature_sums(r) if s is None else s
        for t, r, s in zip(jac.terms, res, sums, strict=True)
    )
    eye = jnp.eye(3, dtype=m.dtype)
    trace = jnp.trace(m, axis1=-2, axis2=-1)[:, None, None]
    return 0.5 * (m + jnp.swapaxes(m, -1, -2)) - trace * eye
