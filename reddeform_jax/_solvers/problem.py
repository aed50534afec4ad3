"""The least-squares problem every solver works on: a sum of terms over the node transforms.

Solvers see the problem in *normalised* coordinates (``x -> (x - c) / s`` with ``c`` the
node centroid and ``s`` the node bounding-box diagonal), so that their tolerances mean the
same thing at every scale. Every term is quadratic in lengths, so the objective is divided
by ``s^2`` and the minimiser is unchanged; rotations are unchanged and translations scale
by ``1 / s``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
from jaxtyping import Array, Float

from .._geometry.compiled import jit
from .._geometry.rigid import (
    RigidTransforms,
    quat_wxyz_multiply,
    skew,
    so3_left_jacobian_inverse,
    twist_rotation_vector,
)
from .._linear.cg import normal_preconditioner
from .._linear.coarse import Clusters, CoarseLevel
from .._linear.jacobian import BlockJacobian
from .._terms.pairs import PairTerm
from .._terms.points import PointTerm
from .._weights.density import PairMoments

# `without_free_motions`: a global rigid motion is free when ``J`` sees it at most this
# many times the steps' regularisation (per unit length of the motion).
FREE_MOTION = 1e3


class Problem(eqx.Module):
    """A sum of terms (`reddeform_jax._terms.term.AbstractTerm`) over the node
    transforms, in normalised coordinates, with the normalisation.

    `terms`: the terms, in the order of `residuals`; `solve` builds (the energy's
    `PairTerm`, the handles' `PointTerm`), and further terms follow those.
    """

    terms: tuple
    nodes: Float[Array, "n 3"]
    centre: Float[Array, " 3"]
    scale: Float[Array, ""]
    clusters: Clusters | None  # the preconditioner's coarse level
    rest_preconditioner: object = None  # `normal_preconditioner` at rest, or None
    # The handle points span a plane, so no global rigid motion is free and the steps
    # skip `without_free_motions` (known only for concrete sources; False when traced).
    pinned: bool = eqx.field(static=True, default=False)

    @classmethod
    def build(
        cls, nodes, moments: PairMoments, handles: PointTerm, num_clusters: int = 0, sigma=None,
        pinned: bool = False, extra: tuple = (),
    ) -> Problem:
        """The energy's pair terms `moments`, the `handles` and any `extra` terms, in world
        units (see `of_terms`)."""
        return cls.of_terms(nodes, (PairTerm(moments), handles, *extra), num_clusters, sigma,
                            pinned)  # fmt: skip

    @classmethod
    def of_terms(cls, nodes, terms, num_clusters: int = 0, sigma=None,
                 pinned: bool = False) -> Problem:  # fmt: skip
        """`terms` in world units, normalised here and `prepared`. `num_clusters`:
        clusters of the preconditioner's coarse level (0: none). `sigma` `(n,)`: the node
        widths, whose largest is the length scale of a model whose nodes span no length (a
        single node). `pinned`: see the field."""
        return _normalised_problem(cls, nodes, terms, num_clusters, sigma, pinned)

    @property
    def moments(self) -> PairMoments:
        """The first `PairTerm`'s moments (the energy's)."""
        return next(t for t in self.terms if isinstance(t, PairTerm)).moments

    @property
    def handle_index(self) -> int:
        """Where the handles are among `terms`: the first `PointTerm`."""
        return next(i for i, t in enumerate(self.terms) if isinstance(t, PointTerm))

    @property
    def handles(self) -> PointTerm:
        return self.terms[self.handle_index]

    @property
    def gram(self):
        """The handles' `HandleGram` (None without clique pairs)."""
        return self.handles.gram

    def with_rest_preconditioner(self, precision: str = "single") -> Problem:
        """This problem with the PCG preconditioner of its rest pose (every transform the
        identity) attached: a solver carries it into the pose it is at
        (`reddeform_jax._linear.cg.rotated_preconditioner`) instead of building one per
        solve. ``J^T J`` depends on where the terms' points are bound, on their weights and
        projectors, never on their targets: `with_targets` keeps it, new weights or
        projectors (a robust reweighting) call for a new one. `precision`: of its stored
        inverses (`reddeform_jax.CG.inverse_precision`)."""
        return eqx.tree_at(
            lambda p: p.rest_preconditioner, self, _rest_preconditioner(self, precision),
            is_leaf=lambda x: x is None,
        )

    def with_targets(self, targets: Float[Array, "L 3"]) -> Problem:
        """The same problem with the handles' targets replaced (world units); the sums
        that depend on them (`PointTerm.with_targets`) are refreshed."""
        local = (targets - self.centre) / self.scale
        i = self.handle_index
        handles = self.terms[i].with_targets(local, self.nodes)
        return self.with_term(i, handles)

    def with_term(self, i: int, term) -> Problem:
        """The same problem with term ``i`` replaced (by one in normalised units)."""
        terms = self.terms[:i] + (term,) + self.terms[i + 1 :]
        return eqx.tree_at(lambda p: p.terms, self, terms)

    def to_local(self, t: RigidTransforms) -> RigidTransforms:
        return RigidTransforms(t.quat_wxyz, t.translation / self.scale)

    def to_world(self, t: RigidTransforms) -> RigidTransforms:
        return RigidTransforms(t.quat_wxyz, t.translation * self.scale)

    def residuals(self, t: RigidTransforms) -> tuple:
        """One array per term, in normalised units (``(pair residuals (T, 12), handle
        residuals (L, 3), ...)`` for `solve`'s problems)."""
        return tuple(term.residuals(self.nodes, t) for term in self.terms)

    def jacobian(self, t: RigidTransforms) -> BlockJacobian:
        coarse = None
        if self.clusters is not None:
            coarse = CoarseLevel.build(self.clusters, self.nodes + t.translation)
        return BlockJacobian.of_terms(self.terms, self.nodes, t, coarse)

    def gradient(self, jac: BlockJacobian, t: RigidTransforms, res):
        """``J^T r`` at ``t`` (`jac` its Jacobian, `res` its residuals) and per term the
        curvature sums it computed on the way, or None (for
        `reddeform_jax._linear.jacobian.curvature`): each term's `AbstractTerm.gradient`,
        which may take sums prepared ahead of time (the handles' Gram blocks and targets'
        moments) instead of its residuals."""
        parts = [term.gradient(self.nodes, t, tj, r)
                 for term, tj, r in zip(self.terms, jac.terms, res, strict=True)]  # fmt: skip
        grad = parts[0][0]
        for g, _ in parts[1:]:
            grad = grad + g
        return grad, tuple(s for _, s in parts)

    def energy_share(self, res) -> tuple:
        """``(energy, total)``: the sum of squares of the regularising terms' residuals and
        of all of them."""
        energy = sum(jnp.sum(r**2) for term, r in zip(self.terms, res, strict=True)
                     if term.regularises)  # fmt: skip
        return energy, sum_squares(res)


# The set-up runs as one program wherever it is called. Called eagerly (a test, an advanced
# user), its few hundred array operations would otherwise each compile a program of their
# own, the first time their shapes are seen: 12 s and 16 s for the two on a bar of 24 nodes.
@jit
def _normalised_problem(cls, nodes, terms, num_clusters, sigma, pinned) -> Problem:
    # The normalisation does not change the minimiser, so it carries no gradient.
    centre = jax.lax.stop_gradient(jnp.mean(nodes, axis=0))
    extent = jax.lax.stop_gradient(jnp.max(nodes, axis=0) - jnp.min(nodes, axis=0))
    scale = jnp.linalg.norm(extent)
    if sigma is not None:
        scale = jnp.where(scale > 0, scale, jax.lax.stop_gradient(jnp.max(sigma)))
    scale = jnp.maximum(scale, jnp.finfo(nodes.dtype).tiny)
    nodes = (nodes - centre) / scale
    terms = tuple(t.normalised(centre, scale).prepared(nodes) for t in terms)
    clusters = Clusters.farthest_point(nodes, num_clusters) if num_clusters else None
    return cls(terms, nodes, centre, scale, clusters, pinned=pinned)


@jit
def _rest_preconditioner(problem: Problem, precision: str):
    n = problem.nodes.shape[0]
    jac = problem.jacobian(RigidTransforms.identity(n, problem.nodes.dtype))
    return normal_preconditioner(jac, jac.regularisation(), precision)


def without_free_motions(
    problem: Problem, t: RigidTransforms, residual, mu, x: Float[Array, "n 6"]
) -> Float[Array, "n 6"]:
    """The step ``x`` `(n, 6)` at pose ``t`` less its part along the global rigid motions
    that the objective leaves free: those whose ``|J m|^2`` is at most `FREE_MOTION`
    times the steps' regularisation ``mu`` per unit ``|m|^2``.

    Handles that pin one point leave the rotations about it free, two points the rotation
    about their line. There ``J^T J`` is singular but for the residuals' own turning and
    ``mu``, and the solve divides whatever misalignment of the gradient there is by ``mu``:
    steps that mostly spin the whole shape, which never shrink. The objective does not
    change along such a motion, so removing it loses no descent.

    ``J m`` of a global motion ``(v, omega)`` about the node centroid ``c`` needs no
    product with ``J``: every term gives ``J^T J`` on the six motions as a sum over its
    residuals, O(terms) (`AbstractTerm.motion_gram`: a pair residual's 3-vectors turn by
    ``omega x``, a point's ``D(u)`` moves by ``v + omega x (D(u) - c)``).
    A `Problem.pinned` problem returns ``x`` as it is."""
    if problem.pinned:
        return x
    centres = problem.nodes + t.translation
    n, dtype = centres.shape[0], x.dtype
    c = jnp.mean(centres, axis=0)
    eye = jnp.eye(3, dtype=dtype)

    # |J m|^2 on the motions (translations, then rotations about c).
    seen = sum(term.motion_gram(problem.nodes, t, r, c)
               for term, r in zip(problem.terms, residual, strict=True))  # fmt: skip
    # The motions' own Gram |m|^2, and the motions as steps `(6, n, 6)`.
    offset = centres - c
    zero = jnp.zeros_like(eye)
    spin = jnp.sum(offset * offset) * eye - offset.T @ offset
    length = jnp.block([[n * eye, zero], [zero, n * eye + spin]])
    ones = jnp.broadcast_to(eye, (n, 3, 3))
    moves = jnp.concatenate([ones, jnp.zeros_like(ones)], -1)  # (n, a, 6)
    turns = jnp.concatenate([skew(offset), ones], -1)  # rows a: (e_a x offset, e_a)
    motions = jnp.concatenate([moves, turns], 1).transpose(1, 0, 2)
    # Orthonormal motions diagonalising |J m|^2: a generalised eigenproblem.
    lower = jnp.linalg.cholesky(length)
    inv = jax.scipy.linalg.solve_triangular(lower, jnp.eye(6, dtype=dtype), lower=True)
    value, vector = jnp.linalg.eigh(inv @ seen @ inv.T)
    coefficients = inv.T @ vector  # columns: motions of unit length
    free = value <= FREE_MOTION * mu
    along = coefficients.T @ jnp.einsum("mnc,nc->m", motions, x)
    along = jnp.where(free, along, 0.0)
    return x - jnp.einsum("m,mnc->nc", coefficients @ along, motions)


def sum_squares(res) -> Float[Array, ""]:
    return sum(jnp.sum(r**2) for r in jax.tree_util.tree_leaves(res))


# A flat chart of the rigid transforms about a base pose, for solvers that add steps to
# `y` (optimistix, jaxopt): per node y = (v, phi), with
#   R(y) = exp(phi) R_base,   t(y) = t_base + v.
# A chart increment dy and a node-centred left increment (v, omega) are related by
# v = dv, omega = J_l(phi) dphi, with J_l the left Jacobian of SO(3)'s exponential.


def chart(base: RigidTransforms, y: Float[Array, "n 6"]) -> RigidTransforms:
    q = quat_wxyz_multiply(jaxlie.SO3.exp(y[:, 3:]).wxyz, base.quat_wxyz)
    return RigidTransforms(q, base.translation + y[:, :3])


def tangent_to_chart(y: Float[Array, "n 6"], increment: Float[Array, "n 6"]):
    """The chart step ``dy`` for a left increment ``(v, omega)`` at ``chart(y)``.

    The rotation is first saturated as the paper's projection does (`twist_rotation_vector`:
    angle ``atan |omega|``), so that a linearised step asking for a huge rotation turns by
    at most 90 degrees; to first order in ``omega`` nothing changes, so Newton's local
    convergence is kept."""
    omega = twist_rotation_vector(increment[:, 3:])
    dphi = jnp.einsum("nab,nb->na", so3_left_jacobian_inverse(y[:, 3:]), omega)
    return jnp.concatenate([increment[:, :3], dphi], axis=1)
