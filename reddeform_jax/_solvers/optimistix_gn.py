"""Gauss–Newton and Levenberg–Marquardt through optimistix, with structured linear algebra.

optimistix drives the iteration (`optx.least_squares`, its trust region, its termination)
on a flat chart ``y`` of the rigid transforms (`reddeform_jax._solvers.problem.chart`). What it
would normally do with a generic Jacobian operator — QR of a materialised matrix — is
replaced by a *descent* that knows the structure: at the current ``y`` it builds the
block-sparse Jacobian from hand-derived blocks, solves the normal equations with block-
Jacobi PCG (or dense Cholesky for small n), and maps the node-centred increment back to a
chart step. This is where optimistix lets a solver choose its linear algebra; a lineax
solver would receive only a matrix-free operator and no preconditioner (lineax #236).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from equinox.internal import ω
from jaxtyping import Array, Bool, Float, Int

from .._geometry.rigid import RigidTransforms
from .._linear.cg import normal_preconditioner, rotated_preconditioner, solve_normal
from .._linear.jacobian import BlockJacobian, curvature
from .._terms.term import over_filled
from .common import AbstractSolver, RawResult, SolverOptions, report_progress
from .problem import Problem, chart, sum_squares, tangent_to_chart, without_free_motions
from .results import from_optimistix

# A preconditioner turned along is rebuilt once more than REBUILD_SHARE of the coupled
# node pairs have turned against each other by more than REBUILD_ANGLE radians
# (`is_stale`; 1k nodes: 0.3 rad rebuilt three times for no fewer CG steps).
REBUILD_ANGLE = 0.6
REBUILD_SHARE = 0.05


class _State(eqx.Module):
    y: Float[Array, "n 6"]
    eta: Float[Array, ""]  # the last CG forcing term
    jac: BlockJacobian | None  # for the damped steps only (`step` solves with it)
    grad: Float[Array, "n 6"]
    newton: Float[Array, "n 6"]
    newton_size: Float[Array, ""]  # max |newton| of the last solve (inf before any)
    final: Bool[Array, ""]  # once taken in full, `newton` leaves less than `xtol` to go
    stationary: Bool[Array, ""]
    step: Int[Array, ""]
    objective: Float[Array, ""]  # at the last accepted point
    stalled: Int[Array, ""]  # accepted steps in a row that changed it by < rtol
    precondition: object  # the undamped PCG preconditioner (a `Partial`), or None
    built_at: Float[Array, "n 3 3"]  # the node rotations it was built at
    refused: Bool[Array, ""]  # the last step tried the exact Hessian and fell back
    result: optx.RESULTS


class StructuredNewtonDescent(optx.AbstractDescent):
    """Newton step (``damped=False``: with the exact Hessian where it is positive
    definite, when `GaussNewton.exact_hessian`; Gauss–Newton's ``J^T J`` otherwise) or
    damped Gauss–Newton step ``(J^T J + I / step_size)`` (``damped=True``, for a trust
    region) from the problem's block Jacobian."""

    problem: Problem
    base: RigidTransforms
    options: SolverOptions
    damped: bool = eqx.field(static=True)

    def _linearise(self, y, residual):
        """The Jacobian, the gradient ``J^T r``, the terms' curvature sums (None where a
        term computed none; `Problem.gradient`) and the node rotations at ``y``."""
        t = chart(self.base, y)
        jac = self.problem.jacobian(t)
        grad, sums = self.problem.gradient(jac, t, residual)
        return jac, grad, sums, t.rotation_matrix

    def init(self, y, f_info_struct):
        # optimistix queries the start before any step, so nothing is linearised here:
        # zeros of the right shapes hold the places (`_cg_rtol` ignores them at step 0).
        zero = jnp.zeros_like(y)
        shapes = eqx.filter_eval_shape(self._linearise, y, f_info_struct.residual)
        jac, grad, _, rotation = _zeros(shapes)
        kept = jac if self.damped else None
        eta = jnp.asarray(self.options.linear.cg_rtol, y.dtype)
        inf = jnp.asarray(jnp.inf, y.dtype)
        false = jnp.array(False)
        precondition, built_at = self._preconditioner(jac, rotation)
        return _State(
            y, eta, kept, grad, zero, inf, false, false, jnp.array(0), inf, jnp.array(0),
            precondition, built_at, false, optx.RESULTS.successful,
        )  # fmt: skip

    def _preconditioner(self, jac, rotation):
        """The undamped PCG preconditioner to start from and the node rotations it was
        built at: the problem's own, built at rest, when it has one; else a placeholder
        "built at" zero matrices, which no pose is near, so the first query builds one."""
        if self.damped or self.options.linear.use_dense(jac.num_nodes):
            return None, rotation
        if self.problem.rest_preconditioner is not None:
            eye = jnp.broadcast_to(jnp.eye(3, dtype=rotation.dtype), rotation.shape)
            return self.problem.rest_preconditioner, eye
        precision = self.options.linear.inverse_precision
        return _zeros(eqx.filter_eval_shape(preconditioner_of, jac, precision)), rotation

    def _refresh(self, jac, rotation, state):
        """The preconditioner at node rotations `rotation`: the last one built, turned
        along (`rotated_preconditioner`), until some coupled pair of nodes has turned
        against each other by more than `REBUILD_ANGLE` since it was built; then one built
        anew (its dense blocks inverted). A re-solve from a smooth pose builds none.
        Returns it with the rotations it was built at, and the one to apply now."""
        if state.precondition is None:
            return None, state.built_at, None
        turn = jnp.einsum("nab,ncb->nac", rotation, state.built_at)
        stale = is_stale(jac, turn)
        precision = self.options.linear.inverse_precision
        precondition = jax.lax.cond(
            stale, lambda: preconditioner_of(jac, precision), lambda: state.precondition
        )
        built_at = jnp.where(stale, rotation, state.built_at)
        turn = jnp.where(stale, jnp.eye(3, dtype=turn.dtype), turn)
        return precondition, built_at, rotated_preconditioner(precondition, turn)

    def _cg_rtol(self, state, grad, residual):
        # Inexact Newton with Eisenstat and Walker's forcing term (their choice 2): solve
        # as accurately as the last step's gradient reduction says Newton's local
        # convergence can use, and no more.
        tiny = jnp.finfo(grad.dtype).tiny
        ratio = jnp.linalg.norm(grad) / jnp.maximum(jnp.linalg.norm(state.grad), tiny)
        eta = 0.9 * ratio**2
        guard = 0.9 * state.eta**2
        eta = jnp.where(guard > 0.1, jnp.maximum(eta, guard), eta)
        # No tighter than sqrt(rtol): the objective is quadratic in a step's error, so
        # the termination test cannot see more. (After the first step of a warm start the
        # stiff handles make the gradient ratio tiny and the unfloored term over-solved;
        # a floor of 0.1 sqrt(rtol) cost the armadillo re-solve ~10 more CG iterations per
        # update, ~10%, for the same answer to 1e-10.)
        eta = jnp.clip(eta, self.options.rtol**0.5, self.options.linear.cg_rtol)
        return jnp.where(state.step == 0, self._first_cg_rtol(residual), eta)

    def _first_cg_rtol(self, residual):
        """The first step's forcing term. From rest the first steps are far from Newton's
        local convergence and a loose solve (`cg_rtol`) serves. A warm start is presumably
        near a minimiser, and its first right-hand side is mostly the handles' jump to new
        targets: in the energy norm the energy's own modes are about ``sqrt(E_energy / E)``
        of it, so they are solved to `cg_rtol` only if the whole is solved that much
        tighter (armadillo re-solve after a nudge: the share is 7e-3; at ``rtol = 1e-6``
        the update took 7 steps with 1e-3 there, 3 with this). A solve from rest starts at
        the handles' fitted start (`reddeform_jax._terms.handles.fitted_start`), whose
        handle residuals are small: the share is about 1 there, and the term `cg_rtol`."""
        base, cg_rtol = self.base, self.options.linear.cg_rtol
        rest = base.is_identity()
        energy, total = self.problem.energy_share(residual)
        share = jnp.sqrt(energy / jnp.maximum(total, jnp.finfo(total.dtype).tiny))
        warm = jnp.clip(cg_rtol * share, 1e-3 * cg_rtol, cg_rtol)
        return jnp.where(rest, cg_rtol, warm).astype(total.dtype)

    def query(self, y, f_info, state):
        objective = sum_squares(f_info.residual)
        report_progress(self.options, self.problem, state.step, objective, f_info.residual)
        # The last step, a converging Newton step, was taken in full and left less than
        # `xtol` to go: this point is the answer, and nothing is linearised at it.
        taken = jnp.max(jnp.abs(y - state.y - tangent_to_chart(state.y, state.newton)))
        done = state.final & (taken <= 1e-3 * state.newton_size)
        answer = lambda: eqx.tree_at(
            lambda s: (s.y, s.newton, s.newton_size, s.stationary, s.step, s.objective),
            state,
            (y, jnp.zeros_like(y), jnp.zeros_like(objective), jnp.array(True), state.step + 1,
             objective),
        )  # fmt: skip
        if self.options.budget:
            # Query k (from 0) comes at optimistix's step k + 1 at the earliest (from 1),
            # and its direction is tried at the step after it: query `max_steps - 1`'s
            # never is, and only its point is kept.
            unused = state.step >= self.options.max_steps - 1
            kept = lambda: eqx.tree_at(
                lambda s: (s.y, s.newton, s.step, s.objective), state,
                (y, jnp.zeros_like(y), state.step + 1, objective),
            )  # fmt: skip
            done = done | unused
            answer = lambda a=answer: jax.lax.cond(unused, kept, a)
        return jax.lax.cond(done, answer, lambda: self._newton(y, f_info, state, objective))

    def _newton(self, y, f_info, state, objective):
        jac, grad, sums, rotation = self._linearise(y, f_info.residual)
        # An inexact Newton step is still a descent step, so CG running out is no failure.
        rtol = self._cg_rtol(state, grad, f_info.residual)
        precondition, built_at, turned = self._refresh(jac, rotation, state)
        # The first step's Hessian takes the curvature of the energy's residuals only. The
        # other terms' residuals there are mostly the jump of their targets (the handles'),
        # which this step removes: their curvature describes the start, not the minimiser
        # the step aims at, and made it indefinite (a re-solve after a nudge fell back to
        # Gauss–Newton every time, and its next step was 5x larger: one more solve per
        # update).
        first = state.step == 0
        drop = lambda term, x: x if term.regularises else jnp.where(first, 0.0, x)
        terms = self.problem.terms
        curved = tuple(drop(term, r) for term, r in zip(terms, f_info.residual, strict=True))
        sums = tuple(None if s is None else drop(term, s)
                     for term, s in zip(terms, sums, strict=True))  # fmt: skip
        newton, exact, refused = self._direction(
            jac, grad, curved, rtol, turned, ~state.refused, sums
        )
        exact = exact & ~first
        newton = without_free_motions(
            self.problem, chart(self.base, y), f_info.residual, jac.regularisation(), newton
        )
        size = jnp.max(jnp.abs(newton))
        # A Newton step below `xtol` is the answer: stop there
        # (`_StructuredGaussNewton.terminate`), rather than let a search shrink it.
        # So is an objective that several accepted steps in a row changed by less than
        # `rtol`: where the residual's curvature dominates, Gauss-Newton hovers at the
        # minimiser with steps that never shrink (its local convergence needs small
        # residuals).
        flat = jnp.abs(objective - state.objective) <= self.options.rtol * objective
        stalled = jnp.where(flat, state.stalled + 1, 0)
        stationary = (size <= self.options.xtol) | (stalled >= 3)
        # In inexact Newton's quadratic regime the step after this one is about
        # ``((size / last)^2 + rtol) size + step_atol`` (the last two terms: what
        # CG's tolerances leave): once that is below `xtol`, with a margin of ten on the
        # estimated part (`step_atol` is CG's own stopping rule), this step is the last.
        last = state.newton_size
        quadratic = exact & (size <= 0.1 * last)
        after = ((size / last) ** 2 + rtol) * size
        final = quadratic & (10 * after + self.options.step_atol <= self.options.xtol)

        kept = jac if self.damped else None
        return _State(
            y, rtol, kept, grad, newton, size, final, stationary, state.step + 1, objective,
            stalled, precondition, built_at, refused, _step_result(objective, grad, newton),
        )  # fmt: skip

    def _direction(self, jac, grad, residual, rtol, precondition, try_exact, sums=None):
        """The Newton direction with the exact Hessian when it is positive definite along
        the CG iterates and points downhill; the Gauss–Newton direction otherwise (far
        from a minimiser the residual curvature can make the Hessian indefinite), or
        at once when not `try_exact`. Also whether it is the exact Newton direction,
        solved to the requested tolerance, and whether the exact Hessian was tried and
        refused. `sums`: the terms' curvature sums (`Problem.gradient`), where known.

        A refused attempt is the dearest CG solve of its step (it runs until the negative
        curvature shows), so after one the next step does not try (10k nodes from the
        fitted start: the second step's attempt took 120 CG iterations, its fallback 48;
        the whole solve 3.3 s -> 2.8 s); the step after that tries again."""
        linear = self.options.linear
        solve = lambda s=None, normal=None: solve_normal(
            jac, -grad, jac.regularisation(), linear, rtol=rtol, curvature=s,
            precondition=precondition,
            normal=normal, atol=self.options.step_atol,
        )  # fmt: skip
        false = jnp.array(False)
        if not self.options.exact_hessian or self.damped:
            return solve().value, false, false
        # One assembly for the Newton solve and its fallback (PCG's blocks; the dense
        # path assembles its matrix in each attempt).
        normal = None if linear.use_dense(jac.num_nodes) else jac.assembled()
        blocks = curvature(jac, residual, sums)

        # Both attempts run through one PCG loop: a Gauss–Newton attempt is the Newton
        # system with its curvature blocks zeroed. (Two calls compiled two copies of PCG
        # and its products, about a tenth of a solve's program.)
        def attempt(carry):
            _, _, _, newton, tries = carry
            sol = solve(jnp.where(newton, blocks, 0.0), normal)
            downhill = jnp.sum(sol.value * grad) < 0
            fine = ~sol.indefinite & jnp.all(jnp.isfinite(sol.value)) & downhill
            usable = ~newton | fine
            # A refused Newton attempt leaves `usable` False: the next one is Gauss–Newton.
            return sol.value, usable, newton & fine & sol.converged, false, tries + 1

        init = (jnp.zeros_like(grad), false, false, try_exact, jnp.array(0))
        value, _, exact, _, tries = jax.lax.while_loop(lambda c: ~c[1], attempt, init)
        return value, exact, try_exact & (tries > 1)

    def step(self, step_size, state):
        if self.damped:
            lam = jnp.where(step_size > 0, 1.0 / jnp.where(step_size > 0, step_size, 1.0), jnp.inf)
            lam = jnp.minimum(lam, jnp.finfo(state.grad.dtype).max / 1e8)
            increment = solve_normal(
                state.jac, -state.grad, lam + state.jac.regularisation(), self.options.linear,
                rtol=state.eta,
                atol=self.options.step_atol,
            ).value
            result = _step_result(state.objective, state.grad, increment, state.result)
        else:
            increment, result = step_size * state.newton, state.result
        return tangent_to_chart(state.y, increment), result


def _step_result(objective, grad, step, result=optx.RESULTS.successful) -> optx.RESULTS:
    """`result`, unless the objective or gradient at an accepted point is not finite (NaN
    in traced inputs: optimistix's `nonfinite`), or the step solved from finite ones is not
    (a failed linear solve: lineax's `breakdown`). Either ends the loop: optimistix stops at
    the first unsuccessful result, at the last accepted (finite) point."""
    finite = jnp.isfinite(objective) & jnp.all(jnp.isfinite(grad))
    solved = optx.RESULTS.where(jnp.all(jnp.isfinite(step)), result, optx.RESULTS.breakdown)
    return optx.RESULTS.where(finite, solved, optx.RESULTS.nonfinite)


def is_stale(jac: BlockJacobian, turn: Float[Array, "n 3 3"]) -> Bool[Array, ""]:
    """Whether a preconditioner built where every node has since turned by `turn` is
    stale: more than `REBUILD_SHARE` of the node pairs the terms couple have turned
    against each other by more than `REBUILD_ANGLE`.

    Turned along, the preconditioner is exact for the diagonal blocks and off by the
    relative turn in each coupling; CG absorbs a few bad couplings in a few iterations
    (a low-rank error), while a rebuild inverts every dense block again. A share, not
    the largest turn: from the handles' fitted start the few pairs at the edge of the
    handles turn by the handles' whole rotation (1k tapered nodes, handles turned by 90
    degrees: the largest turn as the test rebuilt three times, 75 ms each, 0.41 s and
    168 CG iterations; this test none, 0.15-0.18 s and 177; 4k nodes 1.28 -> 0.64 s)."""
    pairs = [p for p in (t.coupled() for t in jac.terms) if p is not None]
    limit = np.cos(REBUILD_ANGLE)

    def turned(a, b):  # cos of the angle of turn_a^T turn_b is (tr(turn_a^T turn_b) - 1) / 2
        cos = (jnp.sum(turn[a] * turn[b], axis=(-2, -1)) - 1.0) / 2.0
        return jnp.sum(cos < limit)

    # Of a padded table, its filled pairs alone (`over_filled`).
    count = sum(turned(a, b) if f is None else
                over_filled(lambda s, a=a, b=b: turned(a[:s], b[:s]), f, a.shape[0])
                for a, b, f in pairs)  # fmt: skip
    total = sum(a.shape[0] if f is None else f for a, b, f in pairs)
    dtype = turn.dtype
    return jnp.asarray(count, dtype) > REBUILD_SHARE * jnp.asarray(total, dtype)


def preconditioner_of(jac: BlockJacobian, precision: str):
    """The undamped steps' PCG preconditioner: of ``J^T J`` with its regularisation."""
    return normal_preconditioner(jac, jac.regularisation(), precision)


def _zeros(shapes):
    return jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def _run(problem: Problem, init: RigidTransforms, options: SolverOptions, damped: bool):
    descent = StructuredNewtonDescent(problem, init, options, damped)
    # Gauss–Newton keeps its full Newton direction and backtracks along it (Armijo), which
    # is what makes it converge from a far start (large rotations); LM adapts its damping.
    if damped:
        search = _UntilRoundoff(optx.ClassicalTrustRegion(), reset=False)
    else:
        search = _UntilRoundoff(optx.BacktrackingArmijo(), reset=True)
    solver = _StructuredGaussNewton(options.rtol, options.xtol, optx.max_norm, descent, search)
    fn = lambda y, problem: problem.residuals(chart(init, y))
    y0 = jnp.zeros(init.translation.shape[:-1] + (6,), init.translation.dtype)
    sol = optx.least_squares(
        fn,
        solver,
        y0,
        args=problem,
        max_steps=options.max_steps,
        throw=False,
        adjoint=optx.RecursiveCheckpointAdjoint(),
    )
    return RawResult(chart(init, sol.value), from_optimistix(sol.result), sol.stats["num_steps"])


class _UntilRoundoff(optx.AbstractSearch):
    """An optimistix search (Armijo backtracking, or the classical trust region), except
    that a step whose predicted decrease is at the round-off level of the objective is
    always accepted.

    Near a minimiser both tests compare two numbers below the objective's round-off and
    reject good Newton steps at random, so the search would stall about ``sqrt(eps)`` away
    from the solution; there Gauss–Newton's local convergence needs no safeguard.
    `reset`: restart the backtracking from a full step after such an acceptance.
    """

    inner: optx.AbstractSearch
    reset: bool = eqx.field(static=True)

    def init(self, y, f_info_struct):
        return self.inner.init(y, f_info_struct)

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        step_size, accept, result, state = self.inner.step(
            first_step, y, y_eval, f_info, f_eval_info, state
        )
        predicted = f_info.compute_grad_dot((y_eval**ω - y**ω).ω)
        f = f_info.as_min()
        roundoff = jnp.abs(predicted) <= 100 * jnp.finfo(f.dtype).eps * jnp.abs(f)
        if self.reset:
            step_size = jnp.where(roundoff & ~accept, self.inner.step_init, step_size)
            state = eqx.tree_at(lambda s: s.step_size, state, step_size)
        return step_size, accept | roundoff, result, state


def _quiet(**kwargs) -> None:
    del kwargs


class _StructuredGaussNewton(optx.AbstractGaussNewton):
    rtol: float
    atol: float
    norm: Callable
    descent: StructuredNewtonDescent
    search: optx.AbstractSearch
    verbose: Callable = eqx.field(static=True, default=_quiet)

    def terminate(self, fn, y, args, options, state, tags):
        # A point the descent found stationary (its Newton step below `xtol`, the
        # predicted last step taken in full, a stalled objective) is the answer: the loop
        # stops there, and the step computed after it is never evaluated.
        done, result = super().terminate(fn, y, args, options, state, tags)
        return done | state.descent_state.stationary, result


class GaussNewton(AbstractSolver):
    """Gauss–Newton through optimistix: the structured Newton direction with an Armijo
    backtracking search (the default solver).

    - `max_steps`, `rtol`, `xtol`: see `AbstractSolver`.
    - `exact_hessian`: take Newton steps with the exact Hessian (``J^T J`` plus the
      residual's curvature, which converges quadratically although the residual is not
      zero at the optimum) wherever it is positive definite, and Gauss–Newton steps
      elsewhere; `False`: Gauss–Newton steps only. On both linear paths: PCG reports
      negative curvature along its iterates, the dense path a failed factorisation.
    """

    max_steps: int = eqx.field(static=True, default=100)
    rtol: float = eqx.field(static=True, default=1e-10)
    xtol: float = eqx.field(static=True, default=1e-9)
    exact_hessian: bool = eqx.field(static=True, default=True)

    def options(self, linear, progress=None) -> SolverOptions:
        options = super().options(linear, progress)
        return dataclasses.replace(options, exact_hessian=self.exact_hessian)

    @property
    def uses_rest_preconditioner(self) -> bool:
        return True

    def minimise(self, problem, init, options) -> RawResult:
        return gauss_newton(problem, init, options)


class LevenbergMarquardt(AbstractSolver):
    """Levenberg–Marquardt through optimistix: damped Gauss–Newton steps, the damping set
    by its classical trust region. Options: see `AbstractSolver`."""

    max_steps: int = eqx.field(static=True, default=100)
    rtol: float = eqx.field(static=True, default=1e-10)
    xtol: float = eqx.field(static=True, default=1e-9)

    def minimise(self, problem, init, options) -> RawResult:
        return levenberg_marquardt(problem, init, options)


def gauss_newton(problem: Problem, init: RigidTransforms, options: SolverOptions) -> RawResult:
    """`GaussNewton`'s loop with the options of one run."""
    return _run(problem, init, options, damped=False)


def levenberg_marquardt(problem, init, options) -> RawResult:
    """`LevenbergMarquardt`'s loop with the options of one run."""
    return _run(problem, init, options, damped=True)
