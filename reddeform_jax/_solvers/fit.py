"""`fit`: a reduced model registered to a scan by non-rigid ICP (design.md §9).

A fit alternates, for at most ``max_iterations`` rounds:

1. deform the source points by the current transforms, ``x_i = D(u_i)``, and turn their
   normals with the blended rotations;
2. re-associate: each ``x_i`` pairs with its nearest target point ``t_c(i)``
   (`reddeform_jax._geometry.correspondence.closest_points`), kept when within
   ``max_distance``, when the normals agree within ``max_angle`` degrees, and when within
   ``distance_gate`` times the median distance of the pairs kept so far;
3. weigh the kept pairs by a robust kernel of their residuals (IRLS: ``w = rho'(r) / r``,
   held fixed for the round), the scale annealed geometrically from wide to final;
4. a few Gauss-Newton steps (the structured solver with PCG, `optimistix_gn`) on

       E(T) = E_energy(T) / alpha + lambda sum_i w_i |P_i (D(u_i) - t_c(i))|^2
              + lambda_l sum_l |D(u_l) - y_l|^2,

   ``P_i = n_c(i)^T`` for point-to-plane, ``I`` for point-to-point, ``(n_i + n_c(i))^T /
   |.|`` for the symmetric objective (``n_i`` the deformed source normal, held fixed for
   the round); ``y_l`` the landmarks' targets.

It stops when under ``correspondence_tol`` of the pairs changed and the nodes moved by
under ``xtol`` of the node diagonal in a round, once the robust scale is at its final
value. One last solve at the last correspondences and weights, to convergence, gives the
result; with a robust kernel at a given scale Newton steps on the robust objective (its
exact Hessian has ``rho''``) go on from there to a stationary point of it
(`_robust_newton`). The gradient is implicit (`_fit_argmin`): the correspondences and the
kernel's final scale are held at their final values (with the adaptive scale, the robust
weights too) and the transforms solve the stationarity condition, so
``theta_bar = -(d grad_y E / d theta)^T H^{-1} y_bar`` with the exact Hessian, as in
`reddeform_jax._solvers.solve` (design.md §9).
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._energy.abstract import AbstractEnergy
from .._energy.registry import as_energy
from .._geometry.compiled import jit
from .._geometry.correspondence import closest_points
from .._geometry.rigid import RigidTransforms
from .._geometry.validate import check_choice, is_concrete, is_traced
from .._io.scan import as_scan, estimate_normals
from .._linear.cg import LinearSolverConfig, normal_preconditioner, pcg, rotation_mv
from .._linear.jacobian import curvature
from .._linear.linear_solvers import CG, Auto, as_linear_solver
from .._model.deform import blend
from .._model.model import ReducedModel
from .._terms.pairs import PairTerm
from .._terms.points import PointTerm
from .._terms.robust import KERNELS, robust_kernel
from .._weights.binding import SurfaceSupport, compacted_support, has_ball_support
from .._weights.families import Binding, bind
from .common import ProgressChannel, SolverOptions, run_with_progress
from .optimistix_gn import gauss_newton
from .problem import Problem, chart, sum_squares

DATA_TERMS = ("point_to_plane", "point_to_point", "symmetric")
SEARCHES = ("auto", "brute_force")  # `closest_points`' methods that work inside a trace

#: `FitResult.result` codes.
CONVERGED, MAX_ITERATIONS, NO_CORRESPONDENCES, NOT_FINITE, INDEFINITE = 0, 1, 2, 3, 4
RESULT_NAMES = ("converged", "max_iterations", "no_correspondences", "not_finite",
                "indefinite_hessian")  # fmt: skip

_SCALE_FLOOR = 2e-3  # of the source diagonal: no adaptive kernel scale below it
ROUND_CG_RTOL = 1e-2  # the rounds' PCG tolerance, unless the linear solver's own is looser


class FitResult(eqx.Module):
    """What `fit` returns.

    **Fields:**
    - `transforms`: the fitted `RigidTransforms` `(n,)` (differentiable, see `fit`).
    - `points`: `(N, 3)` the fitted source points ``D(u_i)``.
    - `result`: int code, `RESULT_NAMES[result]`: 0 converged (correspondences and
      transforms settled and the last solve met its tolerance), 1 out of rounds (or the
      last solve short of its tolerance), 2 no valid correspondence in the last round, 3 a
      non-finite result, 4 ``indefinite_hessian``: with a bounded robust kernel, the
      robust objective's Hessian showed non-positive curvature at the answer (a saddle,
      not known to be a minimiser; its gradient is not to be trusted).
    - `converged`: ``result == 0``.
    - `num_iterations`: rounds taken.
    - `valid`: `(N,)` bool, the source points that had a partner in the last round;
      `partners` `(N,)` int, their target points; `weights` `(N,)` their robust weights
      at the answer (not differentiated).
    - `report`: per round (arrays `(max_iterations,)`, NaN past `num_iterations`):
      ``"valid"`` (fraction of source points with a partner), ``"distance"`` (mean
      distance to the partner, world units), ``"residual"`` (RMS data residual),
      ``"changed"`` (fraction of pairs that changed), ``"moved"`` (max node translation
      in the round, of the node diagonal), ``"scale"`` (robust scale), ``"energy"``
      (the objective after the round), ``"steps"`` (Gauss-Newton steps tried, those a
      backtracking refused included).
    """

    transforms: RigidTransforms
    points: Float[Array, "N 3"]
    result: Int[Array, ""]
    num_iterations: Int[Array, ""]
    valid: Bool[Array, " N"]
    partners: Int[Array, " N"]
    weights: Float[Array, " N"]
    report: dict

    @property
    def converged(self) -> Bool[Array, ""]:
        return self.result == CONVERGED


class _Params(eqx.Module):
    """What the fit depends on differentiably."""

    model: ReducedModel
    sources: Float[Array, "N 3"]
    targets: Float[Array, "M 3"]
    normals: Float[Array, "M 3"]
    landmark_targets: Float[Array, "K 3"] | None
    energy_weight: Float[Array, ""]
    landmark_weight: Float[Array, ""]
    energy: AbstractEnergy  # its options are static fields


class _Support(eqx.Module):
    """Fixed per fit, not differentiated: the sources' support indices and how many of
    their columns are weight slots, the landmarks' rows, the source normals at rest, the
    gates and robust scales (world units)."""

    indices: Int[Array, "N k"]
    landmarks: Int[Array, " K"] | None
    source_normals: Float[Array, "N 3"]
    max_distance: Float[Array, ""]
    scale_start: Float[Array, ""]
    scale_final: Float[Array, ""]
    slots: int = eqx.field(static=True)  # the sources' weight slots, `indices`' first
    surface: SurfaceSupport | None = None  # a mesh model's shares (`ReducedModel.support`)


class _Spec(eqx.Module):
    """Static description of a fit."""

    data: str = eqx.field(static=True)
    robust: object = eqx.field(static=True)  # a kernel name or None
    adaptive_scale: bool = eqx.field(static=True)
    max_iterations: int = eqx.field(static=True)
    anneal_rounds: int = eqx.field(static=True)
    max_angle: object = eqx.field(static=True)
    distance_gate: object = eqx.field(static=True)  # a float or None
    oriented: bool = eqx.field(static=True)
    search: str = eqx.field(static=True)
    correspondence_tol: float = eqx.field(static=True)
    round_options: SolverOptions
    final_options: SolverOptions
    progress: object = eqx.field(static=True, default=None)  # host callable or None


class _Pairs(eqx.Module):
    """One round's data pairs, held fixed while it is solved: partners `(N,)`, weights
    `(N,)` (0 for pairs that failed a gate) and, for the symmetric objective, the
    deformed source normals `(N, 3)`."""

    partners: Int[Array, " N"]
    weights: Float[Array, " N"]
    source_normals: Float[Array, "N 3"]


def _bindings(params: _Params, support: _Support):
    m = params.model
    return bind(m.family, m.nodes, m.sigma, params.sources, support.slots, support.indices,
                support.surface)  # fmt: skip


def _sub_binding(binding: Binding, rows) -> Binding:
    return Binding(
        binding.indices[rows], binding.weights[rows], binding.raw_sum[rows], binding.dropped[rows]
    )


def _projector(spec: _Spec, target_normals, source_normals):
    """``P_i`` `(N, 1, 3)` of the data term, or None (point-to-point)."""
    if spec.data == "point_to_point":
        return None
    n = target_normals
    if spec.data == "symmetric":
        n = n + source_normals
        n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return n[:, None, :]


def _problem(params: _Params, support: _Support, pairs: _Pairs, spec: _Spec,
             energy_scale=1.0) -> Problem:  # fmt: skip
    """The weighted least-squares problem of one round (world units in, normalised)."""
    m = params.model
    moments = params.energy.moments(m)
    binding = _bindings(params, support)
    n_src = params.sources.shape[0]
    num_pairs = moments.mass.shape[0]
    # Data weight: the energy's pair count spread over the sources, so neither side's
    # share depends on the counts; alpha (the energy weight) scales the balance.
    lam = (num_pairs / n_src) / (params.energy_weight * energy_scale)
    targets = params.targets[pairs.partners]
    normals = params.normals[pairs.partners]
    projector = _projector(spec, normals, jax.lax.stop_gradient(pairs.source_normals))
    data = PointTerm(params.sources, targets, binding, lam, None, pairs.weights, projector)
    terms = [PairTerm(moments), data]
    if support.landmarks is not None:
        rows = support.landmarks
        lb = _sub_binding(binding, rows)
        k = rows.shape[0]
        lam_l = params.landmark_weight * num_pairs / k / (params.energy_weight * energy_scale)
        terms.append(PointTerm(params.sources[rows], params.landmark_targets, lb, lam_l))
    clusters = spec.round_options.linear.num_clusters(m.num_nodes)
    return Problem.of_terms(m.nodes, tuple(terms), clusters, m.sigma)


def _turned_normals(params: _Params, support: _Support, binding, t: RigidTransforms):
    """The rest source normals turned by the blended rotations, unit `(N, 3)`."""
    r = t.rotation_matrix
    idx, phi = binding.indices, binding.weights
    turned = jnp.einsum("nk,nkab,nb->na", phi, r[idx], support.source_normals)
    return turned / jnp.maximum(jnp.linalg.norm(turned, axis=-1, keepdims=True), 1e-12)


def _residuals(spec: _Spec, moved, targets, target_normals, source_normals):
    """The data residual per pair (world units): signed plane distance, or distance."""
    d = moved - targets
    if spec.data == "point_to_point":
        return jnp.sqrt(jnp.sum(d * d, axis=-1))
    p = _projector(spec, target_normals, source_normals)[:, 0, :]
    return jnp.sum(p * d, axis=-1)


def _scale_at(spec: _Spec, support: _Support, k, r, valid, diagonal):
    """The robust scale of round ``k``: geometric from ``scale_start`` (the distance gate,
    at least the final scale) to the final scale over `anneal_rounds`; the final scale is
    `robust_scale`, or adaptive (none given): 2.5 MAD of the round's residuals, floored at
    `_SCALE_FLOOR` of the diagonal."""
    from .._terms.robust import mad_scale

    final = support.scale_final
    start = support.scale_start
    if spec.adaptive_scale:
        final = jnp.maximum(2.5 * mad_scale(r, valid), _SCALE_FLOOR * diagonal)
    # The widest scale that means anything is the distance gate's: a median can be small
    # while a part of the shape is still far off (most of it already fitted).
    return _annealed(spec, k, jnp.maximum(start, final), final)


def _annealed(spec: _Spec, k, start, final):
    """Geometric from `start` at round 0 to `final` at round ``anneal_rounds - 1``."""
    steps = max(spec.anneal_rounds, 1)
    t = jnp.clip(k / max(steps - 1, 1), 0.0, 1.0) if steps > 1 else 1.0
    return jnp.exp((1.0 - t) * jnp.log(start) + t * jnp.log(final))


def _adaptive_gate(spec: _Spec, support: _Support, k, distances, valid, diagonal):
    """Round ``k``'s adaptive distance gate (world units): `distance_gate` times the
    median distance of the pairs that passed the other gates (at least `_SCALE_FLOOR` of
    the diagonal), reached from `max_distance` over `anneal_rounds` as the robust scale
    is: early on, a median is small while a part of the shape is still far off.

    Point-to-plane residuals do not see how far a partner is: a scan point off the
    surface (an outlier) whose plane passes near a source point the scan does not show
    pairs with it at a small residual, which the robust weights then keep."""
    median = jnp.nanmedian(jnp.where(valid, distances, jnp.nan))
    median = jnp.where(jnp.isnan(median), 0.0, median)  # no pair passed
    final = jnp.maximum(spec.distance_gate * median, _SCALE_FLOOR * diagonal)
    return _annealed(spec, k, jnp.maximum(support.max_distance, final), final)


def _associate(params, support, spec, binding, t, k, diagonal):
    """Correspondences and robust weights at pose ``t`` (world): `(_Pairs, scale, info)`."""
    moved = blend(params.model.nodes, t, params.sources, binding)
    sn = _turned_normals(params, support, binding, t)
    corr = closest_points(
        moved, params.targets, source_normals=sn, target_normals=params.normals,
        max_distance=support.max_distance, max_angle=spec.max_angle, oriented=spec.oriented,
        method=spec.search,
    )  # fmt: skip
    tn = params.normals[corr.indices]
    r = _residuals(spec, moved, params.targets[corr.indices], tn, sn)
    valid = corr.valid & jnp.isfinite(r)
    if spec.distance_gate is not None:
        gate = _adaptive_gate(spec, support, k, corr.distances, valid, diagonal)
        valid = valid & (corr.distances <= gate)
    scale = _scale_at(spec, support, k, r, valid, diagonal)
    if spec.robust is None:
        w = jnp.ones_like(r)
    else:
        w = robust_kernel(spec.robust, 1.0).weight(r / scale)
    w = jnp.where(valid, w, 0.0)
    return _Pairs(corr.indices, w, sn), scale, (corr, r, valid)


def _report_row(k, pairs, scale, info, moved_by, energy, steps):
    corr, r, valid = info
    fv = jnp.maximum(jnp.sum(valid, dtype=r.dtype), 1.0)
    return {
        "valid": jnp.mean(valid),
        "distance": jnp.sum(jnp.where(valid, corr.distances, 0.0)) / fv,
        "residual": jnp.sqrt(jnp.sum(jnp.where(valid, r * r, 0.0)) / fv),
        "scale": scale,
        "moved": moved_by,
        "energy": energy,
        "steps": steps.astype(r.dtype),
    }


def _dispatch(fn, k, row):
    fn(int(k), {name: float(v) for name, v in row.items()})


class _Carry(eqx.Module):
    k: Int[Array, ""]
    t: RigidTransforms
    partners: Int[Array, " N"]
    done: Bool[Array, ""]
    report: dict


def _loop(params: _Params, support: _Support, spec: _Spec, init: RigidTransforms):
    """The rounds (no gradient): returns the last `_Carry`."""
    params = jax.lax.stop_gradient(params)
    binding = _bindings(params, support)
    nodes = params.model.nodes
    diagonal = jnp.linalg.norm(jnp.max(params.sources, 0) - jnp.min(params.sources, 0))
    node_diag = jnp.linalg.norm(jnp.max(nodes, 0) - jnp.min(nodes, 0))
    names = ("valid", "distance", "residual", "changed", "scale", "moved", "energy", "steps")
    dtype = nodes.dtype
    report = {name: jnp.full((spec.max_iterations,), jnp.nan, dtype) for name in names}
    n = params.sources.shape[0]
    start = _Carry(jnp.asarray(0), init, jnp.full((n,), -1, jnp.int32), jnp.asarray(False),
                   report)  # fmt: skip

    def stiffness(k):
        # Annealing the energy weight: stiff first, the given weight from `anneal_rounds`.
        frac = jnp.clip(k / max(spec.anneal_rounds - 1, 1), 0.0, 1.0)
        return jnp.where(spec.anneal_rounds > 1, 4.0 ** (1.0 - frac), 1.0)

    # Every round's PCG starts from one preconditioner, built at rest for the first round's
    # pairs and weights (the solver turns it into each pose and rebuilds it where coupled
    # nodes have turned apart): later rounds change the pairs, weights and energy weight
    # by little per node, and a preconditioner needs only to be near. Built per round
    # (its blocks and coarse level inverted) it cost up to a fifth of a warm fit at 150
    # nodes and nearly half at 300 (design.md §9).
    linear = spec.round_options.linear
    rest = None
    if not linear.use_dense(params.model.num_nodes):
        first, _, _ = _associate(params, support, spec, binding, init, 0, diagonal)
        problem0 = _problem(params, support, first, spec, stiffness(0))
        rest = problem0.with_rest_preconditioner(linear.inverse_precision).rest_preconditioner

    def body(c: _Carry) -> _Carry:
        pairs, scale, info = _associate(params, support, spec, binding, c.t, c.k, diagonal)
        changed = jnp.mean(pairs.partners != c.partners)
        problem = _problem(params, support, pairs, spec, stiffness(c.k))
        if rest is not None:
            problem = eqx.tree_at(lambda p: p.rest_preconditioner, problem, rest,
                                  is_leaf=lambda x: x is None)  # fmt: skip
        raw = gauss_newton(problem, problem.to_local(c.t), spec.round_options)
        t = problem.to_world(raw.transforms)
        step = jnp.sum((t.translation - c.t.translation) ** 2, axis=-1)
        moved_by = jnp.sqrt(jnp.mean(step)) / node_diag
        energy = sum_squares(problem.residuals(raw.transforms)) * problem.scale**2
        row = _report_row(c.k, pairs, scale, info, moved_by, energy, raw.num_steps - 1)
        row["changed"] = changed
        if spec.progress is not None:
            jax.debug.callback(lambda k, r: _dispatch(spec.progress, k, r), c.k, row,
                               ordered=True)  # fmt: skip
        report = {name: c.report[name].at[c.k].set(row[name].astype(dtype)) for name in names}
        annealed = c.k + 1 >= spec.anneal_rounds
        settled = (changed <= spec.correspondence_tol) | (moved_by <= spec.round_options.xtol)
        finite = jnp.all(jnp.isfinite(t.translation)) & jnp.all(jnp.isfinite(t.quat_wxyz))
        t = jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), t, c.t)
        done = (annealed & settled & (c.k > 0)) | ~finite
        return _Carry(c.k + 1, t, pairs.partners, done, report)

    cond = lambda c: (c.k < spec.max_iterations) & ~c.done
    return jax.lax.while_loop(cond, body, start), binding, diagonal


class _Builder(eqx.Module):
    """The final round's problem as a function of the parameters (for `_fit_argmin`), with
    what a robust fit's last stage holds fixed: the pairs that passed the gates and the
    kernel's final scale (world units)."""

    support: _Support
    pairs: _Pairs
    spec: _Spec
    valid: Bool[Array, " N"]
    scale: Float[Array, ""]

    def __call__(self, params: _Params) -> Problem:
        return _problem(params, self.support, self.pairs, self.spec)

    def unit(self) -> _Builder:
        """The same with the data weights 1 on the kept pairs, 0 elsewhere: the problem
        whose data residuals `_robust_objective` passes through the kernel."""
        weights = self.valid.astype(self.pairs.weights.dtype)
        return eqx.tree_at(lambda b: b.pairs.weights, self, weights)


def _sizes(e: Float[Array, "N m"]):
    """Per pair of a data term's residuals ``e``: its size (signed for ``m = 1``, else the
    length, with a zero derivative at zero) `(N,)` and the unit direction `(N, m)` it is
    measured along (1 for ``m = 1``, whose sign cancels in ``u u^T``)."""
    if e.shape[-1] == 1:
        return e[:, 0], jnp.ones_like(e)
    sq = jnp.sum(e * e, axis=-1)
    pos = sq > 0
    size = jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
    return size, e / jnp.where(pos, size, 1.0)[:, None]


def _robust_objective(unit: Problem, kind: str, scale, t: RigidTransforms) -> Float[Array, ""]:
    """The robust objective ``G`` in `unit`'s normalised units at pose `t`: every term's
    sum of squares, but the data term's (term 1, its weights 1 on the kept pairs) as
    ``2 lambda sum_i rho(r_i)``, ``r_i`` its residual's size over ``sqrt(lambda)``; `scale`
    the kernel's, in the same units. With the weights ``w(r_i)`` held fixed its gradient is
    that of the reweighted least-squares problem."""
    res = unit.residuals(t)
    data = unit.terms[1]
    size, _ = _sizes(res[1])
    lam = data.weight
    kernel = robust_kernel(kind, 1.0)
    rho = scale**2 * kernel.rho(size / (jnp.sqrt(lam) * scale))
    rest = sum(jnp.sum(r**2) for i, r in enumerate(res) if i != 1)
    return rest + 2.0 * lam * jnp.sum(data.point_weights * rho)


def _robust_hessian(unit: Problem, kind: str, scale, t: RigidTransforms):
    """The exact Hessian of `_robust_objective` at `t`, as a product ``z -> H z`` on
    `(n, 6)` increments, with a PCG preconditioner and the IRLS weights at `t` `(N,)`.

    ``H`` is the reweighted problem's exact Hessian (``w = rho'/r`` on each pair:
    ``2 (J^T W J + curvature)``) plus ``2 sum_i (rho''(r_i) - w_i) J_i^T u_i u_i^T J_i``,
    ``J_i`` the data residual's Jacobian and ``u_i`` its direction (`_sizes`): the two
    differ only in how a pair's size changes along its own direction. The extra term's
    products are a jvp and a transposed jvp of the data residuals."""
    data = unit.terms[1]
    e = data.residuals(unit.nodes, t)
    size, direction = _sizes(e)
    kernel = robust_kernel(kind, 1.0)
    x = size / (jnp.sqrt(data.weight) * scale)
    kept = data.point_weights
    weights = kept * kernel.weight(x)
    coefficient = kept * (kernel.second(x) - kernel.weight(x))
    weighted = unit.with_term(1, eqx.tree_at(lambda d: d.point_weights, data, weights))
    jac = weighted.jacobian(t)
    s = curvature(jac, weighted.residuals(t))
    y0 = jnp.zeros(t.translation.shape[:-1] + (6,), t.translation.dtype)
    _, jvp = jax.linearize(lambda y: data.residuals(unit.nodes, chart(t, y)), y0)
    vjp = jax.linear_transpose(jvp, y0)

    def hvp(z):
        along = jnp.sum(direction * jvp(z), axis=-1, keepdims=True)
        (extra,) = vjp(coefficient[:, None] * along * direction)
        return 2.0 * (jac.normal_mv(z) + rotation_mv(s, z) + extra)

    gauss = normal_preconditioner(jac)
    return hvp, lambda r: 0.5 * gauss(r), weights, jac


_NEWTON_STEPS = 20  # a robust fit's last stage: Newton steps on G at most


class _Newton(eqx.Module):
    t: RigidTransforms
    k: Int[Array, ""]
    size: Float[Array, ""]  # max |x| of the last Newton step proposed
    indefinite: Bool[Array, ""]  # its PCG met non-positive curvature
    stuck: Bool[Array, ""]  # no fraction of it lowered G
    g0: Float[Array, ""]  # |grad G| at the start


def _robust_newton(unit: Problem, spec: _Spec, scale, t: RigidTransforms):
    """Newton's method on `_robust_objective` from `t` (normalised units), with the exact
    Hessian of `_robust_hessian`, a forcing term ``min(1e-2, |g| / |g_0|)`` for its PCG
    (at least 1e-10) and a backtracking of the step (1, 1/2, 1/4, 1/8: the first that does
    not raise ``G``). Where PCG meets non-positive curvature the step is the reweighted
    problem's Gauss-Newton step instead (an IRLS step, which descends ``G`` for every
    kernel here). Returns the pose, whether it is stationary, whether the Hessian there
    looked indefinite to PCG, and the IRLS weights there. A last step of ``s`` leaves about
    ``s^2`` to go where Newton converges quadratically, so a pose whose last step was at
    most ``1e3 xtol`` counts as stationary."""
    objective = lambda t: _robust_objective(unit, spec.robust, scale, t)
    y0 = jnp.zeros(t.translation.shape[:-1] + (6,), t.translation.dtype)
    fractions = 0.5 ** jnp.arange(4, dtype=y0.dtype)
    max_steps = 20 * y0.size

    def body(n: _Newton) -> _Newton:
        g = jax.grad(lambda y: objective(chart(n.t, y)))(y0)
        size = jnp.sqrt(jnp.sum(g * g))
        g0 = jnp.where(n.k == 0, size, n.g0)
        rtol = jnp.clip(size / jnp.maximum(g0, jnp.finfo(y0.dtype).tiny), 1e-10, 1e-2)
        hvp, precondition, _, jac = _robust_hessian(unit, spec.robust, scale, n.t)
        cg = pcg(hvp, -g, precondition, rtol=rtol, max_steps=max_steps)
        gauss = lambda: pcg(lambda z: 2.0 * jac.normal_mv(z), -g, precondition, rtol=rtol,
                            max_steps=max_steps).value  # fmt: skip
        x = jax.lax.cond(cg.indefinite, gauss, lambda: cg.value)
        values = jax.vmap(lambda a: objective(chart(n.t, a * x)))(fractions)
        ok = values <= objective(n.t)
        a = jnp.where(jnp.any(ok), fractions[jnp.argmax(ok)], 0.0)
        return _Newton(chart(n.t, a * x), n.k + 1, jnp.max(jnp.abs(x)), cg.indefinite,
                       ~jnp.any(ok), g0)  # fmt: skip

    xtol = spec.final_options.xtol
    cond = lambda n: (n.k < _NEWTON_STEPS) & (n.size > xtol) & ~n.stuck
    inf, false = jnp.asarray(jnp.inf, y0.dtype), jnp.asarray(False)
    start = _Newton(t, jnp.asarray(0), inf, false, false, inf)
    last = jax.lax.while_loop(cond, body, start)
    stationary = last.size <= 1e3 * xtol
    _, _, weights, _ = _robust_hessian(unit, spec.robust, scale, last.t)
    return last.t, stationary, last.indefinite, weights


def _exact_robust(spec: _Spec) -> bool:
    """Whether the fit's last stage is the robust objective's (a kernel at a given scale):
    with the adaptive scale the scale moves with the answer, so the gradient is not exact
    either way, and the reweighted minimiser is kept (design.md §9)."""
    return spec.robust is not None and not spec.adaptive_scale


@eqx.filter_custom_vjp
def _fit_argmin(params: _Params, builder: _Builder, init: RigidTransforms):
    """The fit's answer (world units) from `init` with the pairs in `builder` held fixed,
    with its implicit gradient w.r.t. `params`: the minimiser of ``builder(params)``
    (least squares, or a kernel at the adaptive scale with the weights held), or for a
    kernel at a given scale a stationary point of the robust objective (`_robust_newton`,
    from that minimiser). Returns it, whether
    it was met, the steps, whether the robust Hessian looked indefinite there, and the
    data weights there `(N,)`."""
    spec = builder.spec
    problem = builder(params)
    raw = gauss_newton(problem, problem.to_local(init), spec.final_options)
    if not _exact_robust(spec):
        t, weights = problem.to_world(raw.transforms), builder.pairs.weights
        return t, raw.converged, raw.num_steps, jnp.asarray(False), weights
    unit = builder.unit()(params)
    t, stationary, indefinite, weights = _robust_newton(
        unit, spec, builder.scale / unit.scale, raw.transforms
    )
    return unit.to_world(t), stationary, raw.num_steps, indefinite, weights


@_fit_argmin.def_fwd
def _fit_argmin_fwd(perturbed, params, builder, init):
    del perturbed
    out = _fit_argmin.fn(params, builder, init)
    return out, out[0]


@_fit_argmin.def_bwd
def _fit_argmin_bwd(solution, grad_out, perturbed, params, builder, init):
    del init
    ct = grad_out[0]
    zeros_like = lambda a, g: jnp.zeros_like(a) if g is None else g
    ct = RigidTransforms(zeros_like(solution.quat_wxyz, ct.quat_wxyz),
                         zeros_like(solution.translation, ct.translation))  # fmt: skip
    robust = _exact_robust(builder.spec)
    of = builder.unit() if robust else builder
    fixed = of(jax.lax.stop_gradient(params))
    base = fixed.to_local(solution)
    y0 = jnp.zeros(base.translation.shape[:-1] + (6,), base.translation.dtype)
    _, pull = jax.vjp(lambda y: fixed.to_world(chart(base, y)), y0)
    (y_bar,) = pull(ct)

    if robust:
        # The stationarity of the robust objective G (design.md §9): its exact Hessian has
        # rho'' where the reweighted problem has w, and so has the cross term, which
        # autodiff takes from G itself. The normalisation carries no gradient.
        scale = builder.scale / fixed.scale
        hvp, precondition, _, _ = _robust_hessian(fixed, builder.spec.robust, scale, base)

        def grad_y(p: _Params):
            unit = of(p)
            f = lambda y: _robust_objective(unit, builder.spec.robust, scale, chart(base, y))
            return jax.grad(f)(y0)
    else:

        def grad_y(p: _Params):
            problem = builder(p)
            return jax.grad(lambda y: sum_squares(problem.residuals(chart(base, y))))(y0)

        # The exact Hessian 2 (J^T J + blockdiag(0, S)), as in `solve`'s implicit gradient.
        jac = fixed.jacobian(base)
        s = curvature(jac, fixed.residuals(base))
        hvp = lambda z: 2.0 * (jac.normal_mv(z) + rotation_mv(s, z))
        gauss = normal_preconditioner(jac)
        precondition = lambda r: 0.5 * gauss(r)
    # An indefinite robust Hessian stops PCG at its first direction of non-positive
    # curvature; the forward pass has then reported it in the fit's result.
    z = pcg(hvp, y_bar, precondition, rtol=1e-12, max_steps=20 * y0.size).value
    _, pull_theta = jax.vjp(grad_y, params)
    (theta_bar,) = pull_theta(-z)
    return jax.tree_util.tree_map(lambda g, p: g if p else None, theta_bar, perturbed)


@jit
def _fit_jit(params: _Params, support: _Support, spec: _Spec, init: RigidTransforms):
    last, binding, diagonal = _loop(params, support, spec, init)
    t0 = jax.lax.stop_gradient(last.t)
    k = jnp.asarray(spec.max_iterations)  # the final scale
    stopped = jax.lax.stop_gradient(params)
    pairs, scale, (corr, _, valid) = _associate(stopped, support, spec, binding, t0, k,
                                                diagonal)  # fmt: skip
    pairs, scale = jax.lax.stop_gradient((pairs, scale))
    builder = _Builder(support, pairs, spec, valid, scale)
    t, solved, _, indefinite, weights = _fit_argmin(params, builder, t0)
    model = params.model
    binding = _bindings(params, support)
    points = blend(model.nodes, t, params.sources, binding)
    finite = jnp.all(jnp.isfinite(points)) & jnp.all(jnp.isfinite(t.quat_wxyz))
    result = jnp.where(
        ~finite, NOT_FINITE,
        jnp.where(~jnp.any(valid), NO_CORRESPONDENCES,
                  jnp.where(indefinite, INDEFINITE,
                            jnp.where(last.done & solved, CONVERGED, MAX_ITERATIONS))),
    )  # fmt: skip
    return FitResult(t, points, result.astype(jnp.int32), last.k, valid, pairs.partners,
                     jax.lax.stop_gradient(weights), last.report)  # fmt: skip


def fit(
    model: ReducedModel,
    source_points: ArrayLike,
    target_points: ArrayLike,
    *,
    target_normals: ArrayLike | None = None,
    source_normals: ArrayLike | None = None,
    data: str = "point_to_plane",
    robust: str | None = None,
    robust_scale: float | None = None,
    landmarks=None,
    energy: str | AbstractEnergy = "generalized",
    energy_weight: float = 0.01,
    landmark_weight: float = 1.0,
    max_iterations: int = 20,
    max_distance: float | None = None,
    max_angle: float | None = 60.0,
    distance_gate: float | None = 3.0,
    oriented: bool = True,
    search: str = "auto",
    anneal_rounds: int = 5,
    correspondence_tol: float = 0.01,
    steps_per_round: int = 2,
    init: RigidTransforms | None = None,
    linear_solver: str = "auto",
    xtol: float = 1e-3,
    progress: Callable | None = None,
) -> FitResult:
    """Fit the model's deformation of `source_points` to a scan `target_points`.

    **Arguments:**
    - `model`: the `ReducedModel` the source points are bound to.
    - `source_points`: `(N, 3)` points at rest (typically the mesh's vertices).
    - `target_points`: `(M, 3)` the scan (a mesh's vertices or a point cloud).
    - `target_normals`: `(M, 3)` the scan's normals; estimated by local PCA when None
      (a host step, so then `target_points` must be concrete). `source_normals`: `(N, 3)`
      likewise for the sources (turned with the deformation, used by the angle gate and
      the symmetric objective).
    - `data`: ``"point_to_plane"`` (default: slides along the surface, converges in few
      rounds), ``"point_to_point"`` or ``"symmetric"`` (the plane of both normals).
    - `robust`: None (least squares) or a kernel name (``"huber"``, ``"welsch"``,
      ``"tukey"``, ``"geman_mcclure"``), run as IRLS; `robust_scale` its final scale in
      world units (default: adaptive, 2.5 MAD of each round's residuals, at least 0.2% of
      the sources' diagonal; exact gradients need a given scale, see **Gradients**). The scale is
      annealed geometrically from `max_distance` over `anneal_rounds`.
    - `landmarks`: None or ``(indices, targets)``: `(K,)` rows of `source_points` and
      their `(K, 3)` target positions; `landmark_weight` their share relative to the data.
    - `energy`: the deformation energy, an object or its name (as for `reddeform_jax.solve`);
      `energy_weight`
      its weight ``alpha`` against the data (larger: stiffer). Over `anneal_rounds` the
      energy weight falls from 4 alpha to alpha.
    - `max_iterations`: rounds at most (re-association + `steps_per_round` Gauss-Newton
      steps each); `correspondence_tol`, `xtol`: once annealed, stop when under this
      fraction of the pairs changed in a round or the nodes moved under `xtol` of their
      diagonal.
    - `max_distance`: pairs farther apart are dropped (world units; default 10% of the
      sources' diagonal); `max_angle`: pairs whose normals differ by more (degrees) are
      dropped (None: no normal gate); `oriented=False` ignores the normals' signs;
      `distance_gate`: with a plane-based data term, pairs farther apart than this many
      times the round's median pair distance (of those that passed the other gates) are
      dropped too: an adaptive gate, at least 0.2% of the sources' diagonal, reached from
      `max_distance` over `anneal_rounds` (None: `max_distance` alone). Plane residuals
      do not see how far off a partner is: without the gate, source points that a
      partial scan does not show pair with outliers whose planes pass near them (the
      bunny's partial scan with 10% outliers: 0.93% -> 0.38% of the diagonal, mean
      vertex error; least squares 4.0% -> 0.77%). Point-to-point residuals are the
      distances, which a robust kernel sees: no gate there.
    - `search`: how each round finds the closest scan points, `closest_points`'
      ``method``: ``"auto"`` (a KD-tree, through a host callback on CPU) or
      ``"brute_force"`` (in the program, O(N M) per round, no host callback: a fit that
      `jax.export` can serialise and JAX's persistent cache can keep, as the command line
      does).
    - `init`: transforms to start from (identity by default).
    - `linear_solver`: as for `reddeform_jax.solve`.
    - `progress`: optional ``progress(round, row)`` called on the host after every
      round with that round's `FitResult.report` entries. Called directly, one
      compilation serves every callable (they report through a `ProgressChannel` kept
      per configuration); under an enclosing trace the callable is part of that program.

    **Returns:** a `FitResult`. Not converging is a result code, never an error.

    **Gradients** (reverse mode) w.r.t. `target_points`, `target_normals`, the landmarks'
    targets, `source_points` and the model's `nodes` and `sigma`: by implicit
    differentiation of the last solve, whose correspondences are held at their final
    values (the indices are piecewise constant). With a robust kernel **at a given
    `robust_scale`** the answer is a stationary point of the robust objective and the
    gradient is exact for it (``rho''`` in the Hessian); a Hessian found indefinite there
    is the result ``indefinite_hessian``. With the adaptive default scale the answer is
    the last reweighted least-squares minimiser and its gradient holds the robust weights
    and the scale as data: an approximation (design.md §9). Works under `jax.jit` (a
    traced scan needs `target_normals`, and the rounds are a `lax.while_loop` up to
    `max_iterations`).
    Bad input (empty or non-finite points, normals of the wrong shape, landmarks out of
    range or of the wrong shape, unknown options) raises `ValueError`.
    """
    check_choice(data, "data", DATA_TERMS)
    check_choice(search, "search", SEARCHES)
    if robust is not None and robust not in KERNELS:
        raise ValueError(f"robust must be None or one of {tuple(KERNELS)}, got {robust!r}")
    if not isinstance(model, ReducedModel):
        raise TypeError(f"model must be a ReducedModel, got {type(model).__name__}")
    energy = as_energy(energy, argument="energy")
    energy.for_model(model)  # a combination without meaning fails here, not in the trace
    dtype = model.nodes.dtype
    for name, value in (("max_iterations", max_iterations), ("anneal_rounds", anneal_rounds),
                        ("steps_per_round", steps_per_round)):  # fmt: skip
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    sources = _points(source_points, "source_points", dtype)
    targets = _points(target_points, "target_points", dtype)
    target_normals = _normals(target_normals, targets, "target_normals", dtype, target_points)
    source_normals = _normals(source_normals, sources, "source_normals", dtype, source_points)
    for name, value in (("energy_weight", energy_weight), ("landmark_weight", landmark_weight)):
        _positive(value, name)
    if max_distance is not None:
        _positive(max_distance, "max_distance")
    if distance_gate is not None and (isinstance(distance_gate, bool)
                                      or not isinstance(distance_gate, numbers.Real)
                                      or not np.isfinite(distance_gate) or distance_gate < 1):
        raise ValueError(f"distance_gate must be None or a number >= 1, got {distance_gate!r}")
    if robust_scale is not None:
        _positive(robust_scale, "robust_scale")

    diagonal = _diagonal(sources)
    lm_rows = lm_targets = None
    if landmarks is not None:
        lm_rows, lm_targets = _landmarks(landmarks, sources.shape[0], dtype)

    if max_distance is None:
        max_distance = 0.1 * diagonal
    scale_final = robust_scale if robust_scale is not None else 1.0
    linear = LinearSolverConfig(linear_solver)
    floor = 100 * float(jnp.finfo(dtype).eps)
    # A round's few steps aim at a minimiser that the next association moves: Gauss-Newton
    # steps serve, where the exact Hessian, often indefinite at an early round's large
    # residuals, cost a refused CG solve before the fallback (bunny, 150 nodes: the warm
    # fit 0.87 s -> 0.65 s, the same error). For the same reason their PCG stops at a
    # relative residual of `ROUND_CG_RTOL` (the fit suite's scenes: the same rounds and
    # errors, 2-11% less time than at 1e-3).
    round_linear = linear
    if isinstance(linear, (CG, Auto)):
        round_linear = as_linear_solver(linear, cg_rtol=max(linear.cg_rtol, ROUND_CG_RTOL))
    # optimistix's first step only evaluates the start: a round of `steps_per_round`
    # steps is one more of its steps, the last computing no direction (`budget`).
    round_options = SolverOptions(max_steps=steps_per_round + 1, rtol=max(1e-6, floor),
                                  xtol=max(xtol, floor), linear=round_linear,
                                  exact_hessian=False, budget=True)  # fmt: skip
    # The last solve is the one differentiated: its minimiser must be met closely (with
    # exact Newton steps, which converge quadratically where Gauss-Newton's are linear).
    final_options = SolverOptions(max_steps=50, rtol=max(1e-12, floor), xtol=max(1e-10, floor),
                                  linear=linear)  # fmt: skip
    # Point-to-point residuals are the distances, which the kernel sees: no gate there
    # (on the tests' bent bar it took point-to-point's mean error 0.08 -> 0.14).
    gate = None if distance_gate is None or data == "point_to_point" else float(distance_gate)
    spec = _Spec(data, robust, robust_scale is None, max_iterations, anneal_rounds, max_angle,
                 gate, oriented, search, correspondence_tol, round_options,
                 final_options)  # fmt: skip
    # The points as the caller gave them: inside a trace `sources` is a tracer even for
    # a closed-over constant.
    indices, slots, surface = _support_indices(
        model, sources if is_traced(source_points) else np.asarray(source_points, dtype))
    support = _Support(
        indices, lm_rows, source_normals,
        jnp.asarray(max_distance, dtype),
        jnp.asarray(max_distance, dtype), jnp.asarray(scale_final, dtype), slots, surface,
    )  # fmt: skip
    weights = jnp.asarray(energy_weight, dtype), jnp.asarray(landmark_weight, dtype)
    params = _Params(model, sources, targets, target_normals, lm_targets, *weights, energy)
    if init is None:
        init = RigidTransforms.identity(model.num_nodes, dtype)
    elif not isinstance(init, RigidTransforms) or init.quat_wxyz.shape != (model.num_nodes, 4):
        raise ValueError(f"init must be RigidTransforms of the model's {model.num_nodes} nodes")
    return run_with_progress(
        lambda p: _fit_jit(params, support, dataclasses.replace(spec, progress=p), init),
        progress, lambda: fit_channel(spec), lambda: is_concrete(params, support, init),
    )  # fmt: skip


def fit_channel(spec: _Spec) -> ProgressChannel:
    """The `ProgressChannel` that eager fits of static configuration `spec` report
    through: one per configuration, kept in `SETUP_CACHE` (host code alone reads it), so
    that a new callable reuses the compiled fit."""
    from .solve import SETUP_CACHE

    key = ("fit_channel", spec, bool(jax.config.jax_enable_x64))
    try:
        hash(key)
    except TypeError:  # an unhashable option: a channel for this call alone
        return ProgressChannel()
    found = SETUP_CACHE.get(key)
    if found is None:
        found = ProgressChannel()
        SETUP_CACHE.put(key, found)
    return found


def _points(points, name, dtype):
    """Points `(N, 3)`, N >= 1, finite when concrete. Traced points pass as they are."""
    if is_traced(points):
        if points.ndim != 2 or points.shape[-1] != 3 or points.shape[0] == 0:
            raise ValueError(f"{name} must have shape (N, 3) with N >= 1, got {points.shape}")
        return points.astype(dtype)
    a = np.asarray(points)
    if a.ndim != 2 or a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{name} is empty")
    if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has NaN or infinite coordinates")
    return jnp.asarray(points, dtype)


def _normals(normals, points, name, dtype, given=None):
    """Unit normals `(N, 3)` of `points`, estimated by PCA (host) when None from the points
    as the caller `given` them (inside a trace `points`, a jnp array, is a tracer even for
    a closed-over constant). Given normals are divided by their length here,
    differentiably (a traced or concrete array alike)."""
    if normals is None:
        source = points if given is None else given
        if not is_concrete(source):
            raise ValueError(f"{name} must be given when the points are traced "
                             "(estimating normals is a host step)")  # fmt: skip
        return jnp.asarray(estimate_normals(np.asarray(source, np.float64)), dtype)
    shape = tuple(normals.shape) if is_traced(normals) else np.shape(normals)
    if shape != tuple(points.shape):
        raise ValueError(f"{name} must have shape {tuple(points.shape)}, got {shape}")
    if not is_traced(normals) and not is_traced(points):
        as_scan(np.asarray(points, np.float64), np.asarray(normals), name=name)  # raises:
        # non-finite normals, zero rows
    n = jnp.asarray(normals).astype(dtype)
    return n / jnp.linalg.norm(n, axis=-1, keepdims=True)


def _positive(value, name):
    if is_traced(value):
        return
    v = np.asarray(value)
    if v.ndim != 0 or not np.isfinite(v) or not v > 0:
        raise ValueError(f"{name} must be a positive number, got {value!r}")


def _diagonal(points):
    if is_traced(points):
        return jax.lax.stop_gradient(jnp.linalg.norm(jnp.max(points, 0) - jnp.min(points, 0)))
    p = np.asarray(points)
    d = float(np.linalg.norm(p.max(0) - p.min(0)))
    if not d > 0:
        raise ValueError("source_points all coincide: nothing to fit")
    return d


def _landmarks(landmarks, num: int, dtype):
    """``(indices (K,), targets (K, 3))`` checked: rows in range, shapes, finite."""
    try:
        rows, goals = landmarks
    except (TypeError, ValueError):
        raise ValueError(
            "landmarks must be a pair (indices (K,), target positions (K, 3))"
        ) from None
    r = np.asarray(rows)
    if r.ndim != 1 or r.shape[0] == 0 or not np.issubdtype(r.dtype, np.integer):
        raise ValueError(f"landmark indices must be a non-empty 1-d integer array, got {r!r}")
    if np.any(r < 0) or np.any(r >= num):
        bad = int(r[(r < 0) | (r >= num)][0])
        raise ValueError(f"landmark index {bad} is out of range for {num} source points")
    goals = _points(goals, "landmark targets", dtype)
    if goals.shape[0] != r.shape[0]:
        raise ValueError(f"{r.shape[0]} landmark indices but {goals.shape[0]} target positions")
    return jnp.asarray(r, jnp.int32), goals


def _support_indices(model: ReducedModel, sources) -> tuple:
    """The sources' nodes (host, when concrete), fixed for the whole fit, how many of
    their columns are weight slots, and a mesh model's `SurfaceSupport` (else None).
    Concrete, for ball supports, only as many slots as some source has nodes of positive
    weight (`compacted_support`; the bunny's 3,485 vertices on 150 Gaussian nodes: 9 of
    12), which every product of the data term runs over."""
    slots = min(model.slots, model.num_nodes)
    if is_traced(sources) or is_traced(model.nodes):
        indices, surface = model.support(jax.lax.stop_gradient(sources))
        return jax.lax.stop_gradient(indices), slots, surface
    with jax.ensure_compile_time_eval():
        indices, surface = model.support(sources)
        if has_ball_support(model.family) and not is_traced(model.sigma):
            indices, positive, *rest = compacted_support(
                model.family, model.nodes, model.sigma, sources, model.slots, indices,
                surface)  # fmt: skip
            surface = rest[0] if rest else None
            slots = positive.shape[1]
    return indices, slots, surface
