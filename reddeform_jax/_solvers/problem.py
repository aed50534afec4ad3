"""The least-squares problem every solver works on: energy terms plus handle terms.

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

from .._geometry.rigid import (
    RigidTransforms,
    quat_wxyz_multiply,
    skew,
    so3_left_jacobian_inverse,
    twist_rotation_vector,
)
from .._linear.cg import normal_preconditioner
from .._linear.coarse import Clusters, CoarseLevel
from .._linear.jacobian import BlockJacobian, handle_gradient, handle_sums
from .._terms.handles import HandleGram, Handles, constraint_residuals, target_moments
from .._weights.density import PairMoments, pair_residuals

# `without_free_motions`: a global rigid motion is free when ``J`` sees it at most this
# many times the steps' regularisation (per unit length of the motion).
FREE_MOTION = 1e3


class Problem(eqx.Module):
    """Pair moments and handles in normalised coordinates, with the normalisation."""

    moments: PairMoments
    handles: Handles
    nodes: Float[Array, "n 3"]
    centre: Float[Array, " 3"]
    scale: Float[Array, ""]
    gram: HandleGram | None
    clusters: Clusters | None  # the preconditioner's coarse level
    rest_preconditioner: object = None  # `normal_preconditioner` at rest, or None
    # Where `sums_handles`: the targets' moments (`target_moments`), for `gradient`.
    target_moments: Float[Array, "n 3 4"] | None = None
    # The handle points span a plane, so no global rigid motion is free and the steps
    # skip `without_free_motions` (known only for concrete sources; False when traced).
    pinned: bool = eqx.field(static=True, default=False)

    @classmethod
    def build(
        cls, nodes, moments: PairMoments, handles: Handles, num_clusters: int = 0, sigma=None,
        pinned: bool = False,
    ) -> Problem:
        """`num_clusters`: clusters of the preconditioner's coarse level (0: none).
        `sigma` `(n,)`: the node widths, whose largest is the length scale of a model whose
        nodes span no length (a single node). `pinned`: see the field."""
        # The normalisation does not change the minimiser, so it carries no gradient.
        centre = jax.lax.stop_gradient(jnp.mean(nodes, axis=0))
        extent = jax.lax.stop_gradient(jnp.max(nodes, axis=0) - jnp.min(nodes, axis=0))
        scale = jnp.linalg.norm(extent)
        if sigma is not None:
            scale = jnp.where(scale > 0, scale, jax.lax.stop_gradient(jnp.max(sigma)))
        scale = jnp.maximum(scale, jnp.finfo(nodes.dtype).tiny)
        to = lambda x: (x - centre) / scale
        moments = eqx.tree_at(
            lambda m: (m.mean, m.chol), moments, (to(moments.mean), moments.chol / scale)
        )
        handles = eqx.tree_at(
            lambda h: (h.sources, h.targets), handles, (to(handles.sources), to(handles.targets))
        )
        nodes = to(nodes)
        gram = None if handles.cliques is None else HandleGram.build(handles, nodes)
        clusters = Clusters.farthest_point(nodes, num_clusters) if num_clusters else None
        problem = cls(moments, handles, nodes, centre, scale, gram, clusters, pinned=pinned)
        return problem._with_moments()

    def with_rest_preconditioner(self, precision: str = "single") -> Problem:
        """This problem with the PCG preconditioner of its rest pose (every transform the
        identity) attached: a solver carries it into the pose it is at
        (`reddeform_jax._linear.cg.rotated_preconditioner`) instead of building one per
        solve. Its handle blocks do not depend on the targets. `precision`: of its
        stored inverses (`reddeform_jax.CG.inverse_precision`)."""
        n = self.nodes.shape[0]
        jac = self.jacobian(RigidTransforms.identity(n, self.nodes.dtype))
        return eqx.tree_at(
            lambda p: p.rest_preconditioner, self,
            normal_preconditioner(jac, jac.regularisation(), precision),
            is_leaf=lambda x: x is None,
        )

    def with_targets(self, targets: Float[Array, "L 3"]) -> Problem:
        """The same problem with the handles' targets replaced (world units); of the rest
        only `target_moments` depends on them, and is refreshed."""
        local = (targets - self.centre) / self.scale
        return eqx.tree_at(lambda p: p.handles.targets, self, local)._with_moments()

    def _with_moments(self) -> Problem:
        """This problem with `target_moments` of its targets, where `gradient` uses them."""
        if not self.sums_handles:
            return self
        moments = target_moments(self.handles, self.nodes)
        return eqx.tree_at(lambda p: p.target_moments, self, moments, is_leaf=lambda x: x is None)

    @property
    def sums_handles(self) -> bool:
        """Whether `gradient` takes the handles' part from the Gram blocks and the targets'
        moments: with `gram`, in float64 (see `gradient`)."""
        return self.gram is not None and jnp.finfo(self.nodes.dtype).eps < 1e-10

    def to_local(self, t: RigidTransforms) -> RigidTransforms:
        return RigidTransforms(t.quat_wxyz, t.translation / self.scale)

    def to_world(self, t: RigidTransforms) -> RigidTransforms:
        return RigidTransforms(t.quat_wxyz, t.translation * self.scale)

    def residuals(self, t: RigidTransforms):
        """``(pair residuals (T, 12), handle residuals (L, 3))`` in normalised units."""
        return (
            pair_residuals(self.moments, self.nodes, t),
            constraint_residuals(self.handles, self.nodes, t),
        )

    def jacobian(self, t: RigidTransforms) -> BlockJacobian:
        coarse = None
        if self.clusters is not None:
            coarse = CoarseLevel.build(self.clusters, self.nodes + t.translation)
        return BlockJacobian.build(self.moments, self.handles, self.nodes, t, self.gram, coarse)

    def gradient(self, jac: BlockJacobian, t: RigidTransforms, res):
        """``J^T r`` at ``t`` (`jac` its Jacobian, `res` its residuals) and the handles'
        curvature sums for `reddeform_jax._linear.jacobian.curvature` (None without `gram`).
        With `gram` the handles' part comes from the Gram blocks and the targets'
        moments (`handle_sums`), not from the L handle residuals: at the armadillo's
        3,559 handles on 8 nodes each, a scatter of 28k rows per step becomes one of
        1.2k. That form subtracts sums of size ``lambda |u|^2`` to get the residuals'
        share, so it loses about ``|u| / |D(u) - u'|`` ulps: in float64 solutions move
        by ~1e-12 of the diagonal (the armadillo), in float32 it would swamp the
        gradient near a minimiser, which therefore keeps the sum over the handles."""
        if not self.sums_handles:
            return jac.rmv(res), None
        centres = self.nodes + t.translation
        force, moment = handle_sums(jac.gram, centres, t.rotation_matrix, self.target_moments)
        return jac.rmv(res, handles=handle_gradient(force, moment)), moment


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
    product with ``J``: it turns every 3-vector of a pair residual (``e`` and the columns
    of ``F``) by ``omega x``, and moves each handle point's ``D(u)`` by ``v + omega x
    (D(u) - c)``; so ``J^T J`` on the six motions is a sum over the residuals, O(terms).
    A `Problem.pinned` problem returns ``x`` as it is."""
    if problem.pinned:
        return x
    pairs, handles = residual
    centres = problem.nodes + t.translation
    n, dtype = centres.shape[0], x.dtype
    c = jnp.mean(centres, axis=0)
    eye = jnp.eye(3, dtype=dtype)

    def spin_gram(w):  # sum of [w]x^T [w]x = |w|^2 I - w w^T over 3-vectors w `(m, 3)`
        return jnp.sum(w * w) * eye - w.T @ w

    # |J m|^2 on the motions (translations, then rotations about c).
    root = jnp.sqrt(problem.handles.weight)
    arm = handles / root + problem.handles.targets - c  # D(u_l) - c
    cross = -root**2 * jnp.sum(skew(arm), axis=0)
    columns = jnp.swapaxes(pairs[:, 3:].reshape(-1, 3, 3), -1, -2).reshape(-1, 3)  # of F
    turned = spin_gram(pairs[:, :3]) + spin_gram(columns) + root**2 * spin_gram(arm)
    seen = jnp.block([[root**2 * arm.shape[0] * eye, cross], [cross.T, turned]])
    # The motions' own Gram |m|^2, and the motions as steps `(6, n, 6)`.
    offset = centres - c
    zero = jnp.zeros_like(eye)
    length = jnp.block([[n * eye, zero], [zero, n * eye + spin_gram(offset)]])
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
