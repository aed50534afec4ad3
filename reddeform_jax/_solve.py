"""`solve`: node transforms from handle constraints, with exact gradients through the solve.

The objective is ``E(T) = E_energy(T) + lambda sum_l |D(u_l) - u'_l|^2`` (paper eq. 6-8),
a sum of squares of the energy's pair residuals and the handle residuals. Four solvers
minimise it (one module each under `_solvers/`).

Gradients (DESIGN §6). At a minimiser ``T*`` of ``F(y, theta) = E(chart(T*, y); theta)``
(``y`` a chart about ``T*``, ``theta`` = the model's ``nodes`` and ``sigma``, the sources,
the targets, ``lambda``), ``grad_y F(0, theta) = 0``, so by the implicit function theorem

    theta_bar = -(d/dtheta grad_y F)^T z,   with   H z = y_bar,   H = hess_y F(0, theta).

``H`` is the *true* Hessian (Hessian-vector products by forward-over-reverse AD), not the
Gauss–Newton ``J^T J``, because the residual is not zero at the optimum; the system is
solved matrix-free by CG preconditioned with the Gauss–Newton 6x6 blocks.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._constraints import Handles
from ._linalg import LinearSolverConfig, block_jacobi, pcg
from ._model import ReducedModel
from ._problem import Problem, chart, sum_squares
from ._rigid import RigidTransforms
from ._solvers._common import RawResult, SolverOptions
from ._validate import check_choice, check_points, is_traced
from ._weights import bind, nearest_nodes, support_size

SOLVERS = ("gauss_newton", "levenberg_marquardt", "linearize_project", "jaxopt_lm")


def _solver_fn(name: str) -> Callable:
    if name == "linearize_project":
        from ._solvers.linearize_project import linearize_project

        return linearize_project
    if name == "jaxopt_lm":
        from ._solvers.jaxopt_lm import jaxopt_lm

        return jaxopt_lm
    from ._solvers import optimistix_gn

    return getattr(optimistix_gn, name)


class Solution(eqx.Module):
    """What `solve` returns.

    **Fields:**
    - `transforms`: the solved `RigidTransforms` (differentiable, see `solve`).
    - `converged`: bool, the solver met its tolerance within `max_steps` and the result is
      finite.
    - `num_steps`: int, outer iterations taken.
    - `energy`: scalar, deformation energy + constraint energy at the solution.
    - `energy_terms`: ``{"deformation": ..., "constraint": ...}``, the split of `energy`.
    - `max_handle_error`: scalar, ``max_l |D(u_l) - u'_l|`` (world units).
    """

    transforms: RigidTransforms
    converged: Bool[Array, ""]
    num_steps: Int[Array, ""]
    energy: Float[Array, ""]
    energy_terms: dict
    max_handle_error: Float[Array, ""]


class _Spec(eqx.Module):
    """Static description of a solve (hashable: strings, numbers, callables)."""

    kind: str = eqx.field(static=True)
    method: str = eqx.field(static=True)
    pair_weight: object = eqx.field(static=True)
    solver: str = eqx.field(static=True)
    options: SolverOptions


class _Params(eqx.Module):
    """Everything the solution depends on differentiably."""

    model: ReducedModel
    sources: Float[Array, "L 3"]
    targets: Float[Array, "L 3"]
    weight: Float[Array, ""]
    quadrature: object


def _problem(params: _Params, indices, spec: _Spec) -> Problem:
    from ._energy import energy_moments

    m = params.model
    moments = energy_moments(
        m,
        kind=spec.kind,
        method=spec.method,
        pair_weight=spec.pair_weight,
        quadrature=params.quadrature,
    )
    binding = bind(m.weight, m.nodes, m.sigma, params.sources, m.k_support, indices)
    handles = Handles(params.sources, params.targets, binding, params.weight)
    return Problem.build(m.nodes, moments, handles)


@eqx.filter_custom_vjp
def _argmin(params: _Params, indices, init: RigidTransforms, spec: _Spec) -> RawResult:
    problem = _problem(jax.lax.stop_gradient(params), indices, spec)
    raw = _solver_fn(spec.solver)(problem, problem.to_local(init), spec.options)
    t = problem.to_world(raw.transforms)
    finite = jnp.all(jnp.isfinite(t.quat_wxyz)) & jnp.all(jnp.isfinite(t.translation))
    return RawResult(t, raw.converged & finite, raw.num_steps)


@_argmin.def_fwd
def _argmin_fwd(perturbed, params, indices, init, spec):
    del perturbed
    out = _argmin.fn(params, indices, init, spec)
    return out, out.transforms


@_argmin.def_bwd
def _argmin_bwd(solution, grad_out, perturbed, params, indices, init, spec):
    del init
    ct = grad_out.transforms
    zeros_like = lambda a, g: jnp.zeros_like(a) if g is None else g
    ct = RigidTransforms(
        zeros_like(solution.quat_wxyz, ct.quat_wxyz),
        zeros_like(solution.translation, ct.translation),
    )
    fixed = _problem(jax.lax.stop_gradient(params), indices, spec)
    base = fixed.to_local(solution)
    y0 = jnp.zeros(base.translation.shape[:-1] + (6,), base.translation.dtype)

    # Cotangent of the chart coordinates at y = 0.
    _, pull = jax.vjp(lambda y: fixed.to_world(chart(base, y)), y0)
    (y_bar,) = pull(ct)

    def grad_y(p: _Params):
        problem = _problem(p, indices, spec)
        return jax.grad(lambda y: sum_squares(problem.residuals(chart(base, y))))(y0)

    hvp = lambda z: jax.jvp(
        lambda y: jax.grad(lambda yy: sum_squares(fixed.residuals(chart(base, yy))))(y), (y0,), (z,)
    )[1]
    precondition = block_jacobi(2.0 * fixed.jacobian(base).block_diagonal())
    z = pcg(hvp, y_bar, precondition, rtol=1e-12, max_steps=20 * y0.size).value

    _, pull_theta = jax.vjp(grad_y, params)
    (theta_bar,) = pull_theta(-z)
    return jax.tree_util.tree_map(lambda g, p: g if p else None, theta_bar, perturbed)


def default_constraint_weight(num_terms: int, num_handles: int) -> float:
    """``lambda = 1e4 * max(1, T / L)``: in normalised units every pair term and every
    handle residual is O(1), so this makes the handles win by about four orders of
    magnitude whatever the counts (on the demo's 90-degree bend the handles land within
    1e-4 of the bounding-box diagonal)."""
    return 1e4 * max(1.0, num_terms / max(num_handles, 1))


def solve(
    model: ReducedModel,
    sources: Float[Array, "L 3"],
    targets: Float[Array, "L 3"],
    energy: str = "generalized",
    solver: str = "gauss_newton",
    constraint_weight: float | None = None,
    init: RigidTransforms | None = None,
    *,
    method: str = "analytic",
    pair_weight: str | None = None,
    quadrature=None,
    max_steps: int = 100,
    rtol: float = 1e-10,
    xtol: float = 1e-9,
    linear_solver: str = "auto",
    cg_rtol: float = 1e-3,
    cg_max_steps: int = 300,
    damping: float = 0.0,
    progress: Callable | None = None,
) -> Solution:
    """Solve for the node transforms that move handle points ``sources`` to ``targets``.

    **Arguments:**
    - `model`: the `ReducedModel`.
    - `sources`, `targets`: `(L, 3)` handle points ``u_l`` in the rest pose and their goals.
    - `energy`: the deformation energy's kind (see `reddeform_jax.energy`), with `method`,
      `pair_weight` and `quadrature` passed on to it.
    - `solver`: `"gauss_newton" | "levenberg_marquardt" | "linearize_project" | "jaxopt_lm"`.
    - `constraint_weight`: ``lambda`` of eq. 8; default `default_constraint_weight`.
    - `init`: transforms to start from (a warm start); identity by default.
    - `max_steps`, `rtol`, `xtol`: outer iterations and tolerances (relative objective
      decrease; step size in units of the node bounding-box diagonal).
    - `linear_solver`: `"auto" | "cg" | "cholesky"` for the normal equations
      (`cg_rtol`, `cg_max_steps` for PCG); `damping`: initial LM damping of
      `linearize_project`.
    - `progress`: optional ``progress(step, energy, max_handle_error)`` called from inside
      the compiled loop (host callback).

    **Returns:** a `Solution`. Non-convergence is a value (`converged`), never an error.

    Differentiable in reverse mode (`jax.grad`, `jax.vjp`) w.r.t. `targets`, `sources`,
    `constraint_weight` and the model's `nodes` and `sigma`, by implicit differentiation;
    forward mode (`jax.jvp`) is not supported. Works under `jax.jit` (moving targets does
    not re-trace) and `jax.vmap`. Outside a trace, bad input raises `ValueError`.
    """
    check_choice(solver, "solver", SOLVERS)
    sources = check_points(sources, "sources")
    targets = check_points(targets, "targets")
    if sources.shape != targets.shape:
        raise ValueError(f"sources {sources.shape} and targets {targets.shape} must match")
    if init is None:
        init = RigidTransforms.identity(model.num_nodes, model.nodes.dtype)
    elif init.quat_wxyz.shape != (model.num_nodes, 4):
        raise ValueError(
            f"init has transforms of shape {init.quat_wxyz.shape[:-1]}, the model has "
            f"{model.num_nodes} nodes"
        )
    from ._energy import energy_moments

    num_terms = jax.eval_shape(
        lambda m: energy_moments(
            m, kind=energy, method=method, pair_weight=pair_weight, quadrature=quadrature
        ),
        model,
    ).mass.shape[0]
    if constraint_weight is None:
        constraint_weight = default_constraint_weight(num_terms, sources.shape[0])
    if not is_traced(constraint_weight) and not (
        np.isfinite(constraint_weight) and constraint_weight > 0
    ):
        raise ValueError(
            f"constraint_weight must be positive and finite, got {constraint_weight!r}"
        )

    k = support_size(model.weight, model.k_support, model.num_nodes)
    indices = nearest_nodes(model.nodes, sources, k)
    if not is_traced(sources) and not is_traced(model.nodes):
        model.bind(sources)  # refuses handles outside every node's support

    options = SolverOptions(
        max_steps=max_steps,
        rtol=rtol,
        xtol=xtol,
        damping=damping,
        linear=LinearSolverConfig(linear_solver, cg_rtol, cg_max_steps),
        progress=None if progress is None else _as_python(progress),
    )
    spec = _Spec(energy, method, pair_weight, solver, options)
    params = _Params(
        model, sources, targets, jnp.asarray(constraint_weight, model.nodes.dtype), quadrature
    )
    return _solve_jit(params, indices, init, spec)


@eqx.filter_jit
def _solve_jit(params: _Params, indices, init: RigidTransforms, spec: _Spec) -> Solution:
    raw = _argmin(params, indices, jax.lax.stop_gradient(init), spec)
    problem = _problem(params, indices, spec)
    pair_res, handle_res = problem.residuals(problem.to_local(raw.transforms))
    s2 = problem.scale**2
    terms = {"deformation": s2 * jnp.sum(pair_res**2), "constraint": s2 * jnp.sum(handle_res**2)}
    handle_error = (
        jnp.max(jnp.linalg.norm(handle_res, axis=-1)) * problem.scale / jnp.sqrt(params.weight)
    )
    return Solution(
        raw.transforms,
        raw.converged,
        raw.num_steps,
        terms["deformation"] + terms["constraint"],
        terms,
        handle_error,
    )


def _as_python(progress: Callable) -> Callable:
    def call(step, energy, handle_error):
        progress(int(step), float(energy), float(handle_error))

    return call
