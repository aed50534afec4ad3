"""The paper's solver (§5): linearise, solve the exact quadratic, project to rigid.

Each iteration linearises every ``T_j`` by a left increment ``(v_j, omega_j)``, which makes
the whole objective exactly quadratic (design.md §4); solves its normal equations (with
Levenberg–Marquardt damping when a step would raise the objective); and projects
``A_j`` back to a rigid motion with Horn's quaternion (`RigidTransforms.retract_twist`).
A step is kept only if it does not increase the objective, so the objective never rises.
The loop stops, with its reason (`RESULTS`), once converged, at `max_steps`, at a
non-finite objective or gradient (NaN in traced inputs), or at a non-finite linear solve.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

from .._geometry.rigid import RigidTransforms
from .._linear.cg import solve_normal
from .common import AbstractSolver, RawResult, SolverOptions, report_progress
from .problem import Problem, sum_squares, without_free_motions
from .results import RESULTS


class LinearizeProject(AbstractSolver):
    """The paper's solver: linearise every transform, solve the exact quadratic, project
    back to rigid motions; a step is kept only if the objective does not rise.

    - `max_steps`, `rtol`, `xtol`: see `AbstractSolver`.
    - `damping`: the initial Levenberg–Marquardt damping of its normal equations (it
      grows when a step is refused and decays once steps succeed).
    """

    max_steps: int = eqx.field(static=True, default=100)
    rtol: float = eqx.field(static=True, default=1e-10)
    xtol: float = eqx.field(static=True, default=1e-9)
    damping: float = eqx.field(static=True, default=0.0)

    def __check_init__(self):
        if not self.damping >= 0:
            raise ValueError(f"damping must be >= 0, got {self.damping!r}")

    def options(self, linear, progress=None) -> SolverOptions:
        return dataclasses.replace(super().options(linear, progress), damping=self.damping)

    def minimise(self, problem, init, options) -> RawResult:
        return linearize_project(problem, init, options)


def linearize_project(problem: Problem, init: RigidTransforms, options: SolverOptions):
    """`LinearizeProject`'s loop with the options of one run."""
    res0 = problem.residuals(init)
    f0 = sum_squares(res0)
    g0 = jnp.linalg.norm(problem.jacobian(init).rmv(res0))
    dtype = f0.dtype

    def cond(state):
        *_, step, done, result = state
        return (~done) & (step < options.max_steps) & (result == RESULTS.successful)

    def body(state):
        t, res, f, lam, warm, stalled, step, _, _ = state
        jac = problem.jacobian(t)
        g = jac.rmv(res)
        gnorm = jnp.linalg.norm(g)
        # Inexact Newton: solve more accurately as the gradient shrinks.
        eta = jnp.clip(
            gnorm / jnp.maximum(g0, jnp.finfo(dtype).tiny), 1e-10, options.linear.cg_rtol
        )
        # ... and no further than a step's accuracy can matter (`SolverOptions.step_atol`).
        sol = solve_normal(
            jac, -g, lam + jac.regularisation(), options.linear, x0=warm, rtol=eta,
            atol=options.step_atol,
        )
        increment = without_free_motions(problem, t, res, jac.regularisation(), sol.value)
        t_new = t.retract_twist(increment)
        res_new = problem.residuals(t_new)
        f_new = sum_squares(res_new)
        # Accept ties up to round-off, or the iteration would stall at the minimum; values
        # below eps * f0 count as zero (a zero-residual optimum).
        eps = jnp.finfo(dtype).eps
        floor = jnp.maximum(f, eps * f0)
        accept = jnp.isfinite(f_new) & (f_new <= f + 8 * eps * floor)
        diag = jnp.mean(jnp.trace(jac.block_diagonal(), axis1=-2, axis2=-1)) / 6.0
        # Damping only rescues a failed step and decays once steps succeed; convergence is
        # judged on undamped steps alone, since a damped step is small for another reason.
        lam_new = jnp.where(accept, lam / 3.0, jnp.maximum(lam * 4.0, 1e-6 * diag))
        lam_new = jnp.where(lam_new < 1e-7 * diag, 0.0, lam_new)
        # Converged when an undamped step is both short and changes the objective no more
        # than its tolerance (or round-off): the objective alone cannot resolve positions
        # below sqrt(eps), the step length can.
        ftol = jnp.maximum(options.rtol, 8 * eps) * floor
        flat = jnp.abs(f - f_new) <= ftol
        small = (jnp.max(jnp.abs(increment)) <= options.xtol) & flat
        # Several iterations in a row that change the objective only by round-off also end
        # it: the damping cycle can otherwise keep it at the minimiser until `max_steps`.
        stalled = jnp.where(flat, stalled + 1, 0)
        done = (small & (lam == 0)) | (stalled >= 5)
        keep = lambda new, old: jax.tree_util.tree_map(
            lambda a, b: jnp.where(accept, a, b), new, old
        )
        t, res, f = keep((t_new, res_new, f_new), (t, res, f))
        report_progress(options, problem, step + 1, f, res)
        warm = jnp.where(accept, jnp.zeros_like(sol.value), sol.value)
        # A rejected step leaves the point as it was, so a failure ends the loop there.
        solved = RESULTS.where(
            jnp.all(jnp.isfinite(sol.value)), RESULTS.successful, RESULTS.linear_solver_failed
        )
        result = RESULTS.where(jnp.isfinite(gnorm), solved, RESULTS.nonfinite)
        return t, res, f, lam_new, warm, stalled, step + 1, done, result

    lam0 = jnp.asarray(options.damping, dtype)
    warm0 = jnp.zeros(init.translation.shape[:-1] + (6,), dtype)
    start = RESULTS.where(jnp.isfinite(f0) & jnp.isfinite(g0), RESULTS.successful,
                          RESULTS.nonfinite)  # fmt: skip
    state = (init, res0, f0, lam0, warm0, jnp.array(0), jnp.array(0), jnp.array(False), start)
    t, _, _, _, _, _, steps, done, result = jax.lax.while_loop(cond, body, state)
    result = RESULTS.where(done | (result != RESULTS.successful), result,
                           RESULTS.max_steps_reached)  # fmt: skip
    return RawResult(t, result, steps)
