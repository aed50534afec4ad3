"""jaxopt's Levenberg–Marquardt as a second backend (jaxopt is unmaintained upstream, so it
is confined to this module and imported only when this solver is asked for).

jaxopt works on a flat vector, so the chart ``y`` (`reddeform_jax._solvers.problem.chart`) is
flattened; its normal equations are solved matrix-free by its own CG (``J^T J v`` through
``jvp``/``vjp``, no materialised Jacobian), without our structured preconditioner.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._geometry.rigid import RigidTransforms
from .common import AbstractSolver, RawResult, SolverOptions
from .problem import Problem, chart
from .results import RESULTS


class JaxoptLM(AbstractSolver):
    """jaxopt's Levenberg–Marquardt on the flattened chart, with its own matrix-free CG
    (no structured preconditioner) and Madsen–Nielsen's stopping rule; `rtol` is its
    `tol` and `gtol`. It reports no progress (jaxopt's loop has no hook). Options: see
    `AbstractSolver`."""

    max_steps: int = eqx.field(static=True, default=100)
    rtol: float = eqx.field(static=True, default=1e-10)
    xtol: float = eqx.field(static=True, default=1e-9)

    def minimise(self, problem, init, options) -> RawResult:
        return jaxopt_lm(problem, init, options)


#: The largest dense residual Jacobian, in bytes, that `jaxopt_lm` lets jaxopt build.
MAX_DENSE_JACOBIAN_BYTES = 64 * 2**20


def jaxopt_lm(problem: Problem, init: RigidTransforms, options: SolverOptions) -> RawResult:
    """`JaxoptLM`'s run with the options of one run."""
    try:
        import jaxopt
    except ImportError as e:  # pragma: no cover - jaxopt is a declared dependency
        raise ImportError("solver='jaxopt_lm' needs the jaxopt package") from e
    n = init.translation.shape[0]

    def residual(flat):
        res = problem.residuals(chart(init, flat.reshape(n, 6)))
        return jnp.concatenate([r.reshape(-1) for r in jax.tree_util.tree_leaves(res)])

    y0 = jnp.zeros(6 * n, init.translation.dtype)
    rows = jax.eval_shape(residual, y0).shape[0]
    lm = jaxopt.LevenbergMarquardt(
        residual_fun=residual,
        # jaxopt builds J^T J either from the dense J (one batched `jacfwd`) or column by
        # column through jvp and vjp, which was 13x slower per step on a 40-node bar. The
        # dense J is `(rows, 6n)`: kept where it is small, matrix-free beyond.
        materialize_jac=rows * 6 * n * y0.dtype.itemsize <= MAX_DENSE_JACOBIAN_BYTES,
        maxiter=options.max_steps,
        tol=options.rtol,
        xtol=options.xtol,
        gtol=options.rtol,
        stop_criterion="madsen-nielsen",
        implicit_diff=False,
        jit=True,
    )
    with jax.numpy_dtype_promotion("standard"):  # jaxopt mixes int and float internally
        out = lm.run(y0)
    steps = out.state.iter_num
    # jaxopt's loop has no failure codes: a non-finite answer or residual is reported as
    # such, running to `maxiter` as the step limit.
    finite = jnp.all(jnp.isfinite(out.params)) & jnp.all(jnp.isfinite(out.state.residual))
    result = RESULTS.where(steps < options.max_steps, RESULTS.successful,
                           RESULTS.max_steps_reached)  # fmt: skip
    result = RESULTS.where(finite, result, RESULTS.nonfinite)
    return RawResult(chart(init, out.params.reshape(n, 6)), result, steps)
