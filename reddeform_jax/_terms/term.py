"""What a term of the least-squares problem gives the solvers (design.md §7).

The objective over the node transforms is a sum of terms, ``sum_t |r_t(T)|^2``. A term
(`AbstractTerm`) gives its residuals at a pose, its linearisation there
(`AbstractTermJacobian`) and its share of the quantities the solvers need beside products
with ``J``: the Gram matrix of the global rigid motions (`AbstractTerm.motion_gram`, for
`reddeform_jax._solvers.problem.without_free_motions`) and a gradient that may use sums
prepared ahead of time (`AbstractTerm.gradient`).

Increments are node-centred left increments ``(v_i, omega_i)``: node ``i``'s transform
moves to ``y -> T_i(y) + v_i + omega_i x (T_i(y) - p_i)``, ``p_i = T_i(g_i)``. Every block of
every term's Jacobian then has the form ``c P [ I | -[a]x ]`` (a point ``a`` away from the
node centre, moved by the increment, seen through a projector ``P``) or ``c [ 0 | -[f]x ]``
(a direction turned by it), so a term's Jacobian is stored as its *arms* ``a, f`` and
scales ``c``, and products with it are gathers, cross products and segment sums.

Second order: with the exponential update ``T_i(y) -> p_i + v_i + exp([omega_i]x) (T_i(y) -
p_i)`` every residual is linear in ``v`` and, per node, a sum of ``c exp([omega]x) a``
terms (seen through ``P``), so the Hessian of ``|r|^2 / 2`` is ``J^T J`` plus one 3x3
block per node on its rotation: ``S_i = sym(M_i) - tr(M_i) I`` with ``M_i = sum c rho a^T``
over the arms ``a`` of node ``i`` and the residual ``rho = P^T r`` they sit in (from ``1/2
omega x (omega x a)``). A term gives its ``M_i`` (`AbstractTermJacobian.curvature_sums`).
"""

from __future__ import annotations

import abc
import functools
from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._geometry.batched import matvec, rmatvec
from .._geometry.rigid import RigidTransforms, skew

_seg = jax.ops.segment_sum

def filled_sizes(size: int, floor: int = 4096) -> list[int]:
    """The sizes `over_filled` cuts a padded table of `size` rows down to, largest first:
    eighths, down to the first at most `floor`."""
    sizes = [size]
    while sizes[-1] > floor:
        sizes.append(-(-sizes[-1] // 8))
    return sizes


def over_filled(fn: Callable, filled: Int[Array, ""] | None, size: int, floor: int = 4096):
    """``fn(s)``, where ``fn(s)`` computes from the first ``s`` of a table's `size` rows, for
    the smallest ``s`` among ``size, ceil(size / 8), ceil(size / 64), ...`` (`filled_sizes`)
    that holds its `filled` leading rows; every row after those is padding that
    contributes nothing. The whole table where `filled` is None.

    A table whose size is only known when the program runs (found on the host under a
    trace) is padded to a static bound, which may be a hundred times its filled rows; one
    branch per cut (`jax.lax.switch`) keeps a product over it within eight times the cost
    of the filled rows (or of `floor` rows), where padding cost all of the bound. Each
    branch is compiled, so the cuts are few, and a table of at most `floor` rows is not
    cut at all: on the armadillo's traced solve, cuts by quarters down to 256 rows
    compiled in 15-17 s, by eighths (45150, 5644, 706) in 13-14 s, none in 11 s. Every
    branch must return the same shapes."""
    sizes = [size] if filled is None else filled_sizes(size, floor)
    if len(sizes) == 1:
        return fn(size)
    filled = jnp.asarray(filled)
    which = jnp.sum(jnp.asarray(sizes, filled.dtype) >= filled) - 1
    return jax.lax.switch(which, [functools.partial(fn, s) for s in sizes])


def dense_from_blocks(
    num_nodes: int,
    rows: Int[Array, " B"],
    cols: Int[Array, " B"],
    blocks: Float[Array, "B 6 6"],
) -> Float[Array, "dof dof"]:
    """The dense `(6n, 6n)` matrix whose `(6, 6)` block at nodes ``(rows[i], cols[i])``
    is the sum of the ``blocks[i]`` placed there."""
    n = num_nodes
    h = jnp.zeros((n, n, 6, 6), blocks.dtype).at[rows, cols].add(blocks)
    return jnp.transpose(h, (0, 2, 1, 3)).reshape(6 * n, 6 * n)


def point_block(c: Float[Array, "*b"], arm: Float[Array, "*b 3"]) -> Float[Array, "*b 3 6"]:
    """``c [ I | -[arm]x ]``: how a point ``arm`` away from the rotation centre moves under
    a left increment ``(v, omega)``, scaled by ``c``."""
    eye = jnp.broadcast_to(jnp.eye(3, dtype=arm.dtype), arm.shape + (3,))
    return c[..., None, None] * jnp.concatenate([eye, -skew(arm)], axis=-1)


def point_gram(c2, a):
    """``c^2 [I, -[a]x; [a]x, |a|^2 I - a a^T]``: the Gram block of ``c [I | -[a]x]``."""
    eye = jnp.eye(3, dtype=a.dtype)
    k = skew(a)
    rr = jnp.sum(a * a, -1)[..., None, None] * eye - a[..., :, None] * a[..., None, :]
    top = jnp.concatenate([jnp.broadcast_to(eye, k.shape), -k], -1)
    return c2[..., None, None] * jnp.concatenate([top, jnp.concatenate([k, rr], -1)], -2)


class RotatedGram(eqx.Module):
    """A symmetric block matrix ``sum_q (C_q + C_q^T)``, block ``C_q`` at ``(a, b)``, each
    in 16 numbers: ``C = [w I, -[rb]x; [ra]x, tr(mr) I - mr^T]``. It maps node ``b``'s
    increment ``(v, omega)`` to node ``a`` as ``(w v + omega x rb, ra x v + tr(mr) omega -
    mr^T omega)``.

    Every block of ``J^T J`` that couples two nodes through unprojected points or the
    pair terms has this form (``[a]x [b]x = b a^T - (a . b) I``); terms give their
    couplings so (`AbstractTermJacobian.normal_parts`), and the assembled normal matrix
    applies all of them in one pass (`reddeform_jax._linear.jacobian.NormalBlocks`).
    A block with ``a == b`` stands for its symmetric part on the diagonal. `filled`: the
    number of leading blocks that may be nonzero in a padded table (the rest are zero
    blocks at ``(0, 0)``; see `over_filled`), or None for every block.
    """

    a: Int[Array, " Q"]
    b: Int[Array, " Q"]
    w: Float[Array, " Q"]
    ra: Float[Array, "Q 3"]
    rb: Float[Array, "Q 3"]
    mr: Float[Array, "Q 3 3"]
    filled: Int[Array, ""] | None = None

    @property
    def size(self) -> int:
        return self.w.shape[0]

    def leading(self, s: int) -> RotatedGram:
        """The first ``s`` blocks, as a table without padding."""
        return RotatedGram(*(x[:s] for x in (self.a, self.b, self.w, self.ra, self.rb, self.mr)))

    def mv(self, x, num_nodes: int):
        """The product with ``x`` `(n, 6)`: both orientations of every block, one scatter."""
        if self.filled is not None:
            return over_filled(lambda s: self.leading(s).mv(x, num_nodes), self.filled,
                               self.size)  # fmt: skip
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
        if self.filled is not None:
            return over_filled(lambda s: self.leading(s).block_diagonal(num_nodes),
                               self.filled, self.size)  # fmt: skip
        c = self.blocks()
        blocks = jnp.where((self.a == self.b)[:, None, None], c + jnp.swapaxes(c, -1, -2), 0.0)
        return _seg(blocks, self.a, num_nodes)

    def coarsened(self, labels, offset) -> RotatedGram:
        """The same blocks between clusters (`reddeform_jax._linear.coarse`): node ``i``
        becomes cluster ``labels[i]``, and its arms are measured from the cluster's centre,
        ``offset[i]`` away."""
        da, db = offset[self.a], offset[self.b]
        w = self.w[:, None]
        ra, rb = self.ra + w * da, self.rb + w * db
        mr = (
            self.mr + self.ra[:, :, None] * db[:, None, :] + da[:, :, None] * self.rb[:, None, :]
            + w[..., None] * da[:, :, None] * db[:, None, :]
        )  # fmt: skip
        return RotatedGram(labels[self.a], labels[self.b], self.w, ra, rb, mr, self.filled)


class AbstractTermJacobian(eqx.Module):
    """One term's Jacobian at a pose, w.r.t. the node-centred left increments `(n, 6)`.

    Besides the products, it gives ``J^T J`` in the pieces the linear algebra assembles:
    its 6x6 diagonal blocks, its couplings as a `RotatedGram` where it has that form, and
    else its own matrix-free product (`normal_parts`), with explicit blocks for the dense
    path and the exactly inverted groups of the preconditioner (`entries`).
    `regularises`: its term's (`AbstractTerm.regularises`). Concrete classes end with a
    static field ``num_nodes: int``, the number of nodes (or clusters) it acts on.
    """

    regularises: ClassVar[bool] = False

    @abc.abstractmethod
    def mv(self, x: Float[Array, "n 6"]) -> Array:
        """``J x``, shaped like the term's residuals."""

    @abc.abstractmethod
    def rmv(self, r: Array) -> Float[Array, "n 6"]:
        """``J^T r`` for ``r`` shaped like the term's residuals."""

    def normal_mv(self, x: Float[Array, "n 6"]) -> Float[Array, "n 6"]:
        """``J^T J x``."""
        return self.rmv(self.mv(x))

    @abc.abstractmethod
    def block_diagonal(self) -> Float[Array, "n 6 6"]:
        """The 6x6 diagonal blocks of ``J^T J``."""

    @abc.abstractmethod
    def normal_parts(self) -> tuple:
        """``(diagonal, coupling, matrix_free)``: ``J^T J`` as its diagonal blocks `(n, 6,
        6)` (or None) plus a `RotatedGram` (or None) plus, if `matrix_free`, this
        Jacobian's own `normal_mv` (then the other two are None)."""

    def entries(self):
        """``(rows, cols, blocks)``: ``J^T J`` as 6x6 blocks to be added into a dense
        matrix at node ``rows`` by node ``cols``. Needed of a term whose `normal_parts` is
        matrix-free; the default gathers the others' parts."""
        diagonal, coupling, _ = self.normal_parts()
        nodes = jnp.arange(self.num_nodes)
        rows, cols, blocks = [], [], []
        if diagonal is not None:
            rows, cols, blocks = [nodes], [nodes], [diagonal]
        if coupling is not None:
            r, c, b = coupling.entries()
            rows, cols, blocks = rows + [r], cols + [c], blocks + [b]
        return jnp.concatenate(rows), jnp.concatenate(cols), jnp.concatenate(blocks)

    def dense_normal(self) -> Float[Array, "dof dof"]:
        """``J^T J`` as a dense `(6n, 6n)` matrix (small ``n``: the dense path, the
        coarse level): its `entries` added into place."""
        return dense_from_blocks(self.num_nodes, *self.entries())

    @abc.abstractmethod
    def coupled(self):
        """``(a, b, filled)``: int arrays of the node pairs this term couples (for deciding
        when a preconditioner built at another pose is stale) and, where they are padded
        to a static bound, how many lead (`RotatedGram.filled`), else None; or None."""

    @abc.abstractmethod
    def curvature_sums(self, r: Array) -> Float[Array, "n 3 3"]:
        """``M_i = sum c rho a^T`` per node at residuals ``r`` (see the module docstring)."""

    @abc.abstractmethod
    def stiffness(self) -> Float[Array, ""]:
        """The sum over nodes of the translational diagonal of ``J^T J`` divided by three
        (pose-independent)."""

    @abc.abstractmethod
    def coarsened(self, labels: Int[Array, " n"], offset: Float[Array, "n 3"], num: int):
        """The Jacobian of the same residuals w.r.t. rigid increments of ``num`` clusters
        of nodes (`reddeform_jax._linear.coarse`): nodes become their clusters
        ``labels``, every arm is measured from its cluster's centre (``+ offset[i]``)."""


class AbstractTerm(eqx.Module):
    """A term ``|r(T)|^2`` of the objective over the node transforms.

    `regularises`: whether it is a deformation energy, whose stiffness sets the solvers'
    regularisation and whose share of the objective is the deformation's (the others
    pull points somewhere: handles, data)."""

    regularises: ClassVar[bool] = False

    @abc.abstractmethod
    def residuals(self, nodes: Float[Array, "n 3"], transforms: RigidTransforms) -> Array:
        """The residuals at ``transforms`` (shape the term's own)."""

    @abc.abstractmethod
    def jacobian(self, nodes, transforms: RigidTransforms) -> AbstractTermJacobian:
        """Its Jacobian at ``transforms``."""

    @abc.abstractmethod
    def normalised(self, centre: Float[Array, " 3"], scale: Float[Array, ""]):
        """The same term in coordinates ``x -> (x - centre) / scale``, its residuals
        divided by ``scale`` (every term is quadratic in lengths)."""

    def block_groups(self, num_nodes: int) -> tuple | None:
        """``(groups, filled)``: groups of nodes `(G, m)` (padded with ``num_nodes``) that
        this term couples so stiffly that the preconditioner should invert them together,
        and, for a table padded to a static bound, its filled rows and columns `(2,)`
        (the groups in its leading rows, each from the left; `over_filled`), else None.
        None without groups."""
        return None

    def prepared(self, nodes: Float[Array, "n 3"]):
        """The term with whatever it sums once per problem (pose-independent) attached."""
        return self

    def gradient(self, nodes, transforms: RigidTransforms, jac: AbstractTermJacobian, r):
        """``(J^T r, sums)``: its gradient share and, where it computed them on the way,
        its `curvature_sums` (else None)."""
        return jac.rmv(r), None

    @abc.abstractmethod
    def motion_gram(self, nodes, transforms: RigidTransforms, r, centre) -> Float[Array, "6 6"]:
        """``|J m|^2`` on the six global rigid motions ``m = (v, omega)`` about ``centre``
        (every node centre ``p`` moving by ``v + omega x (p - centre)``), at residuals ``r``:
        `(6, 6)`, translations first."""
