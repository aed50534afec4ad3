"""`solve`: node transforms from handle constraints, with exact gradients through the solve.

The objective is ``E(T) = E_energy(T) + lambda sum_l |D(u_l) - u'_l|^2`` (paper eq. 6-8),
a sum of squares of the energy's pair residuals and the handle residuals. Four solvers
minimise it (one module each under `_solvers/`).

Gradients (design.md §6). At a minimiser ``T*`` of ``F(y, theta) = E(chart(T*, y); theta)``
(``y`` a chart about ``T*``, ``theta`` = the model's ``nodes`` and ``sigma``, the sources,
the targets, ``lambda``), ``grad_y F(0, theta) = 0``, so by the implicit function theorem

    theta_bar = -(d/dtheta grad_y F)^T z,   with   H z = y_bar,   H = hess_y F(0, theta).

``H`` is the *true* Hessian, not the Gauss–Newton ``J^T J``, because the residual is not
zero at the optimum: ``J^T J`` plus the residual-curvature blocks of
`reddeform_jax._linear.jacobian.curvature`, exact for this chart. The system is solved
matrix-free by CG preconditioned like the forward solve.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import threading
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._energy.abstract import AbstractEnergy
from .._energy.registry import as_energy
from .._geometry.compiled import jit
from .._geometry.remembered import Memo, one_at_a_time, remembered
from .._geometry.rigid import RigidTransforms
from .._geometry.static import StaticArray
from .._geometry.validate import check_choice, check_points, is_concrete, is_traced, outside_traces
from .._linear.cg import normal_preconditioner, pcg, rotated_preconditioner, rotation_mv
from .._linear.jacobian import curvature
from .._linear.linear_solvers import AbstractLinearSolver, as_linear_solver
from .._model.model import ReducedModel
from .._terms.cliques import (
    CliquePairs,
    HandleGram,
    clique_tables,
    handle_groups,
)
from .._terms.handles import Handles, fitted_start
from .._weights.binding import bind, compacted_support, has_ball_support
from .common import (
    AbstractSolver,
    ProgressChannel,
    RawResult,
    SolverOptions,
    run_with_progress,
)
from .jaxopt_lm import JaxoptLM
from .linearize_project import LinearizeProject
from .optimistix_gn import GaussNewton, LevenbergMarquardt, is_stale, preconditioner_of
from .problem import Problem, chart, sum_squares
from .results import RESULTS, final_result

# The solvers' string aliases.
SOLVER_CLASSES = {
    "gauss_newton": GaussNewton,
    "levenberg_marquardt": LevenbergMarquardt,
    "linearize_project": LinearizeProject,
    "jaxopt_lm": JaxoptLM,
}
SOLVERS = tuple(SOLVER_CLASSES)


def as_solver(solver: str | AbstractSolver = "gauss_newton", **given) -> AbstractSolver:
    """The solver object for `solver`, an `AbstractSolver` or one of the strings of
    `SOLVERS`, with the options in `given` that are not None (the keyword form of
    `solve`: ``max_steps``, ``rtol``, ``xtol``, ``damping``, ``exact_hessian``). A
    string's solver takes those it has and ignores the others' (``damping`` with
    ``"gauss_newton"``), as the keyword form always did; an object refuses an option it
    does not have."""
    given = {k: v for k, v in given.items() if v is not None}
    if isinstance(solver, str):
        check_choice(solver, "solver", SOLVERS)
        cls = SOLVER_CLASSES[solver]
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in given.items() if k in names})
    if not isinstance(solver, AbstractSolver):
        raise TypeError(
            f"solver must be a string or an AbstractSolver, got {type(solver).__name__}"
        )
    names = {f.name for f in dataclasses.fields(solver)}
    unknown = sorted(set(given) - names)
    if unknown:
        raise ValueError(f"{type(solver).__name__} has no option {', '.join(unknown)}")
    return dataclasses.replace(solver, **given) if given else solver


class Solution(eqx.Module):
    """What `solve` returns.

    **Fields:**
    - `transforms`: the solved `RigidTransforms` (differentiable, see `solve`); where the
      solve failed, its last iterate (which may hold NaN when `result` is `nonfinite`).
    - `result`: why the solve stopped, a `RESULTS` code (a traced value: batched under
      `jax.vmap`, usable inside `jax.jit`); ``RESULTS[sol.result]`` is its message.
    - `converged` (property): bool array, ``result == RESULTS.successful``.
    - `num_steps`: int, outer iterations taken.
    - `energy`: scalar, deformation energy + constraint energy at the solution.
    - `energy_terms`: ``{"deformation": ..., "constraint": ...}``, the split of `energy`.
    - `max_handle_error`: scalar, ``max_l |D(u_l) - u'_l|`` (world units).
    """

    transforms: RigidTransforms
    result: RESULTS
    num_steps: Int[Array, ""]
    energy: Float[Array, ""]
    energy_terms: dict
    max_handle_error: Float[Array, ""]

    @property
    def converged(self) -> Bool[Array, "*batch"]:
        """Whether the solve succeeded: ``result == RESULTS.successful``."""
        return self.result == RESULTS.successful


class _Spec(eqx.Module):
    """Static description of a solve (hashable: flags, callables, and the solver objects,
    whose options are static fields)."""

    solver: AbstractSolver
    linear: AbstractLinearSolver
    pinned: bool = eqx.field(static=True, default=False)  # `Problem.pinned`
    progress: Callable | None = eqx.field(static=True, default=None)

    @property
    def options(self) -> SolverOptions:
        """What the solver's loop reads."""
        return self.solver.options(self.linear, self.progress)


class _Params(eqx.Module):
    """Everything the solution depends on differentiably (the energy's options are static
    fields of `energy`; a `PointSet` rule's points are its leaves)."""

    model: ReducedModel
    sources: Float[Array, "L 3"]
    targets: Float[Array, "L 3"]
    weight: Float[Array, ""]
    energy: AbstractEnergy


def _problem(params: _Params, support, spec: _Spec) -> Problem:
    m = params.model
    moments = params.energy.moments(m)
    indices, cliques, surface = support
    # The slots the cliques were found for: `slots`, or fewer for a concrete set-up of
    # ball supports (`_prepare`).
    slots = cliques.index.shape[-1]
    binding = bind(m.family, m.nodes, m.sigma, params.sources, slots, indices, surface)
    handles = Handles(params.sources, params.targets, binding, params.weight, cliques)
    num_clusters = spec.linear.num_clusters(m.num_nodes)
    return Problem.build(m.nodes, moments, handles, num_clusters, m.sigma, spec.pinned)


@eqx.filter_custom_vjp
def _argmin(params: _Params, support, init: RigidTransforms, spec: _Spec, problem) -> RawResult:
    """The solver's minimiser of ``problem`` (which is ``_problem(params, support, spec)``,
    built by the caller, without gradients) with its implicit gradient w.r.t. ``params``,
    from `init`; from rest (every transform the identity) its first step is to the
    handles' fitted start."""
    return one_at_a_time(_minimise, problem, init, spec)


def _minimise(problem, init: RigidTransforms, spec: _Spec) -> RawResult:
    start = problem.to_local(init)
    fitted = lambda: fitted_start(problem.handles, problem.nodes)
    start = jax.lax.cond(start.is_identity(), fitted, lambda: start)
    raw = spec.solver.minimise(problem, start, spec.options)
    t = problem.to_world(raw.transforms)
    finite = jnp.all(jnp.isfinite(t.quat_wxyz)) & jnp.all(jnp.isfinite(t.translation))
    return RawResult(t, final_result(raw.result, finite, True), raw.num_steps)


@_argmin.def_fwd
def _argmin_fwd(perturbed, params, support, init, spec, problem):
    del perturbed
    out = _argmin.fn(params, support, init, spec, problem)
    return out, out.transforms


@_argmin.def_bwd
def _argmin_bwd(solution, grad_out, perturbed, params, support, init, spec, problem):
    del init
    ct = grad_out.transforms
    zeros_like = lambda a, g: jnp.zeros_like(a) if g is None else g
    ct = RigidTransforms(
        zeros_like(solution.quat_wxyz, ct.quat_wxyz),
        zeros_like(solution.translation, ct.translation),
    )
    # This solve's own problem (`_solve_jit`: prepared, with its targets, no gradients):
    # building it again here was a second set-up per gradient.
    fixed = problem
    base = fixed.to_local(solution)
    y0 = jnp.zeros(base.translation.shape[:-1] + (6,), base.translation.dtype)

    # Cotangent of the chart coordinates at y = 0.
    _, pull = jax.vjp(lambda y: fixed.to_world(chart(base, y)), y0)
    (y_bar,) = pull(ct)

    def grad_y(p: _Params):
        problem = _problem(p, support, spec)
        return jax.grad(lambda y: sum_squares(problem.residuals(chart(base, y))))(y0)

    # The chart at y = 0 is the exponential update, so the Hessian of the objective is
    # 2 (J^T J + blockdiag(0, S)) exactly (`reddeform_jax._linear.jacobian.curvature`; checked
    # against autodiff in the tests): products with it cost two block-sparse passes.
    jac = fixed.jacobian(base)
    s = curvature(jac, fixed.residuals(base))
    hvp = lambda z: 2.0 * (jac.normal_mv(z) + rotation_mv(s, z))
    gauss_newton = _gauss_newton_inverse(fixed, jac, base, spec.linear.inverse_precision)
    precondition = lambda r: 0.5 * gauss_newton(r)  # H ~ 2 J^T J
    # The true Hessian is positive definite at a strict minimiser; where handles leave a
    # motion free (null space) CG returns the minimum-norm-like solution in the range.
    z = pcg(hvp, y_bar, precondition, rtol=1e-12, max_steps=20 * y0.size).value

    _, pull_theta = jax.vjp(grad_y, params)
    (theta_bar,) = pull_theta(-z)
    return jax.tree_util.tree_map(lambda g, p: g if p else None, theta_bar, perturbed)


def _gauss_newton_inverse(problem: Problem, jac, pose: RigidTransforms, precision: str):
    """An approximate inverse of ``J^T J`` at `pose` (local units) for the gradient's CG:
    the problem's rest preconditioner turned into `pose` as the forward solve turns it
    (`rotated_preconditioner`; no factorisation), unless coupled nodes have turned
    against each other too far for it (`is_stale`), then one built at `pose`; without a
    rest preconditioner, one built at `pose`.

    Building one per gradient factorised the handle groups and the coarse level every
    time (armadillo, 300 nodes: two 318-row blocks and a 210-row coarse level, 13-30 ms;
    under load jaxlib's LAPACK calls also stalled for up to a second)."""
    if problem.rest_preconditioner is None:
        return normal_preconditioner(jac, 0.0, precision)
    turn = pose.rotation_matrix
    stale = is_stale(jac, turn)
    precondition = jax.lax.cond(stale, lambda: preconditioner_of(jac, precision),
                                lambda: problem.rest_preconditioner)  # fmt: skip
    eye = jnp.broadcast_to(jnp.eye(3, dtype=turn.dtype), turn.shape)
    return rotated_preconditioner(precondition, jnp.where(stale, eye, turn))


def default_constraint_weight(num_terms: int, num_handles: int) -> float:
    """``lambda = 1e4 * max(1, T / L)``: in normalised units every pair term and every
    handle residual is O(1), so this makes the handles win by about four orders of
    magnitude whatever the counts (on the demo's 90-degree bend the handles land within
    1e-4 of the bounding-box diagonal)."""
    return 1e4 * max(1.0, num_terms / max(num_handles, 1))


def solve(
    model: ReducedModel,
    sources: ArrayLike,
    targets: ArrayLike,
    energy: str | AbstractEnergy = "generalized",
    solver: str | AbstractSolver = "gauss_newton",
    constraint_weight: float | None = None,
    init: RigidTransforms | None = None,
    *,
    progress: Callable | None = None,
    **options,
) -> Solution:
    """Solve for the node transforms that move handle points ``sources`` to ``targets``.

    ``solve(model, sources, targets, energy, solver, constraint_weight, init, progress=f,
    **options)`` is ``prepare(model, sources, energy, solver, constraint_weight,
    **options).solve(targets, init, progress=f)``: the arguments of the set-up are
    `prepare`'s, documented there once.

    **Arguments:**
    - `model`, `sources`, `energy`, `solver`, `constraint_weight`: see `prepare` (the model,
      the `(L, 3)` handle points ``u_l`` at rest, the energy, the solver, ``lambda``).
    - `targets`: `(L, 3)` the handle points' goals ``u'_l``.
    - `init`: transforms to start from (a warm start); identity by default. From the
      identity the iteration begins at the handles' fitted start: each node that supports
      handles at the rigid motion that best fits them, every other node at the identity
      (`reddeform_jax._terms.handles.fitted_start`).
    - `progress`: optional ``progress(step, energy, max_handle_error)`` called on the host
      at every accepted iteration (world units), through `jax.debug.callback`; `solve`
      returns once every call is made. Also under an enclosing `jax.jit` (and once per
      batch element under `jax.vmap`). Called directly, one compilation serves every
      callable (the prepared solve's `ProgressChannel` is compiled in, and forwards to
      the callable of the call); under an enclosing trace the callable itself is part of
      that program, so a new one compiles it again. A program with a callback is never
      written to JAX's persistent compilation cache. `JaxoptLM` reports nothing (jaxopt's loop
      has no hook).
    - `options`: `prepare`'s keyword options (`method`, `pair_weight`, `quadrature`,
      `linear_solver`, `max_steps`, `rtol`, `xtol`, `cg_rtol`, `cg_max_steps`, `damping`,
      `exact_hessian`).

    **Returns:** a `Solution`. Failure is a value, never an error: `Solution.result` says
    why the solve stopped (`reddeform_jax.RESULTS`), and `converged` is
    ``result == RESULTS.successful``. The codes: `successful`; `max_steps_reached`;
    `nonfinite` (NaN or inf in traced inputs, such as targets, or in the iteration; the
    solvers stop at once, and the transforms may then hold NaN); `linear_solver_failed` (a
    step's linear solve came back non-finite from a finite objective);
    `handles_outside_support` (traced sources that no node's support reaches; concrete
    ones raise `ValueError`). Where several apply, `handles_outside_support` is reported
    before `nonfinite`, and both before the solver's own code.

    Differentiable in reverse mode (`jax.grad`, `jax.vjp`) w.r.t. `targets`, `sources`,
    `constraint_weight` and the model's `nodes` and `sigma`, by implicit differentiation;
    forward mode (`jax.jvp`) is not supported. Works under `jax.jit` (moving targets does
    not re-trace) and `jax.vmap`. Outside a trace, bad input raises `ValueError`.

    Speed: `solve` is `prepare` (the set-up that does not depend on the targets: handle
    neighbour search, clique pairs, energy moments, the rest preconditioner) followed by
    `PreparedSolve.solve`, each compiled by itself once per shapes and settings. With a
    concrete model and sources — called directly, or closed over by an enclosing
    `jax.jit`, `jax.vmap` or `jax.grad` — the set-up is done at once, outside any trace,
    and remembered by content (`reddeform_jax._solvers.solve.SETUP_CACHE`): a repeated call with
    the same model and sources costs about what `PreparedSolve.solve` does, and an
    enclosing program holds only the iterations. With the model or the sources traced
    (arguments of the enclosing jit), the set-up is part of the traced program and runs on
    every call: the handles' clique structure is found on the host and padded to static
    sizes (the same steps; every pass over a padded table runs over its filled part,
    `traced_cliques`), and its dearest parts (the host work, the handles' Gram sums, the
    rest preconditioner's factorisations) are remembered on the host by content, so a
    call with the same model and sources as the last skips them (the armadillo at 300
    nodes: about 3x `PreparedSolve.solve`). For an interactive loop, `prepare` once and
    `PreparedSolve.solve` per update is the plainest.
    """
    prepared = prepare(model, sources, energy, solver, constraint_weight, **options)
    # The caller's `init`, checked here as at every entry point.
    return prepared.solve(targets, _check_init(init, model), progress=progress)


class PreparedSolve(eqx.Module):
    """`solve` for one model and one set of handle points, with everything that does not
    depend on the targets done once (`prepare`): the neighbour search and energy moments,
    the handles' Gram blocks, the preconditioner's coarse clusters and, for
    `GaussNewton` with PCG, the preconditioner itself, built at rest and turned with the
    nodes by every solve — what libigl's `arap_precomputation` is to `arap_solve`. A
    pytree: pass it through `jax.jit` and `jax.vmap` like any other argument.

    `solve(targets, init=None, progress=None)` is `reddeform_jax.solve` with this model,
    these sources and these settings (`progress` as there: called directly, one
    compilation serves every callable). Gradients w.r.t. the targets are exact;
    w.r.t. the model, sources or constraint weight they are too when `prepare` is called
    inside the differentiated function (`reddeform_jax.solve` does exactly that).
    """

    params: _Params
    support: tuple
    spec: _Spec
    problem: Problem
    # Rows of the sources that repeat an earlier row, and those rows `(2, R)`: their
    # targets must agree (`_repeated_sources`).
    repeated: StaticArray | None = eqx.field(static=True, default=None)
    # What the compiled loop reports progress to in eager calls (`ProgressChannel`).
    channel: ProgressChannel | None = eqx.field(static=True, default=None)

    def solve(
        self,
        targets: ArrayLike,
        init: RigidTransforms | None = None,
        progress: Callable | None = None,
    ) -> Solution:
        """Node transforms that move the prepared sources to `targets` `(L, 3)`, from
        `init` (identity by default). See `reddeform_jax.solve`."""
        targets = check_points(targets, "targets", dtype=self.params.sources.dtype)
        if targets.shape != self.params.sources.shape:
            raise ValueError(
                f"sources {self.params.sources.shape} and targets {targets.shape} must match"
            )
        _check_repeated(self.repeated, targets)
        init = _check_init(init, self.params.model)
        params = eqx.tree_at(lambda p: p.targets, self.params, targets)
        return run_with_progress(
            lambda p: _solve_jit(
                params, self.support, init, dataclasses.replace(self.spec, progress=p),
                self.problem,
            ),
            progress, lambda: self.channel, lambda: is_concrete(params, init),
        )  # fmt: skip


def prepare(
    model: ReducedModel,
    sources: ArrayLike,
    energy: str | AbstractEnergy = "generalized",
    solver: str | AbstractSolver = "gauss_newton",
    constraint_weight: float | None = None,
    *,
    method: str | None = None,
    pair_weight: str | None = None,
    quadrature=None,
    linear_solver: str | AbstractLinearSolver = "auto",
    max_steps: int | None = None,
    rtol: float | None = None,
    xtol: float | None = None,
    cg_rtol: float | None = None,
    cg_max_steps: int | None = None,
    damping: float | None = None,
    exact_hessian: bool | None = None,
) -> PreparedSolve:
    """Everything of `solve` that does not depend on the targets, done once for repeated
    solves with the same model and handle points (an interactive drag): returns a
    `PreparedSolve`, whose ``solve(targets, init)`` then costs only the iterations.

    **Arguments** (also those of `solve`):
    - `model`: the `ReducedModel`.
    - `sources`: `(L, 3)` handle points ``u_l`` in the rest pose.
    - `energy`: the deformation energy, an object — `Generalized(pair_weight, method,
      quadrature)` (the default), `GeneralizedNeighbor(...)`, `Sumner(...)`,
      `Botsch(form, ...)` or a subclass of `AbstractEnergy` — or its name,
      `"generalized" | "generalized_neighbor" | "sumner" | "botsch"` (see
      `reddeform_jax.energy`).
    - `solver`: a solver object with its options — `GaussNewton(max_steps, rtol, xtol,
      exact_hessian)` (the default), `LevenbergMarquardt(...)`,
      `LinearizeProject(..., damping)`, `JaxoptLM(...)` — or its name,
      `"gauss_newton" | "levenberg_marquardt" | "linearize_project" | "jaxopt_lm"`.
    - `constraint_weight`: ``lambda`` of eq. 8; default `default_constraint_weight`.
    - `linear_solver`: how each step's normal equations are solved: `Auto()` (the
      default: `Cholesky()` up to 64 nodes, PCG above), `CG(rtol, max_steps, ...)` or
      `Cholesky()`, or their names `"auto" | "cg" | "cholesky"`. No step is solved
      further than about ``xtol / 10`` in the max norm.
    - The keyword form of the options, kept as aliases: `method` (default
      ``"analytic"``), `pair_weight` and `quadrature` set the energy's options of those
      names (with an energy given by name; an object has its own, and a keyword that
      differs from them raises `ValueError`); `max_steps`, `rtol`, `xtol`, `damping`,
      `exact_hessian` set the solver's options of those names (a solver given by name
      takes those it has and ignores the others; an object refuses one it does not have),
      `cg_rtol`, `cg_max_steps` the `rtol`, `max_steps` of the linear solver's CG.
      ``solve(..., energy="sumner", solver="gauss_newton", max_steps=50,
      linear_solver="cg", cg_rtol=1e-4)`` is ``solve(..., energy=Sumner(),
      solver=GaussNewton(max_steps=50), linear_solver=CG(rtol=1e-4))``. Tolerances below
      ``100 eps`` of the model's dtype are raised to it.

    Outside a trace, bad input raises `ValueError`, as does a handle point that no node's
    support reaches.

    When the model, sources, constraint weight and energy are concrete (not tracers;
    also when a `jax.jit`, `jax.vmap` or `jax.grad` closes over them), the set-up is
    computed at once, even inside a trace, so an enclosing program holds only the
    iterations, and it is remembered by content in `SETUP_CACHE` (so `solve` called again
    with the same model and sources skips it). With any of them traced, the set-up is
    part of the traced program (see `solve`: padded clique structure, the dear parts
    remembered on the host by content).

    ```python
    prepared = rd.prepare(model, sources)
    for targets in drag:
        sol = prepared.solve(targets, init=sol.transforms)
    ```
    """
    energy = as_energy(energy, argument="energy", method=method, pair_weight=pair_weight,
                       quadrature=quadrature)  # fmt: skip
    solver = as_solver(solver, max_steps=max_steps, rtol=rtol, xtol=xtol, damping=damping,
                       exact_hessian=exact_hessian)  # fmt: skip
    linear = as_linear_solver(linear_solver, cg_rtol, cg_max_steps)
    args = (model, sources, energy, solver, constraint_weight, linear)
    if not is_concrete(model, sources, constraint_weight, energy):
        return _prepare(*args)
    key = _content_key((model, sources, constraint_weight, energy), (solver, linear))
    found = SETUP_CACHE.get(key)
    if found is not None:
        return found
    prepared = outside_traces(_prepare, *args)  # concrete in, concrete out
    SETUP_CACHE.put(key, prepared)
    return prepared


def _prepare(model, sources, energy: AbstractEnergy, solver: AbstractSolver, constraint_weight,
             linear: AbstractLinearSolver) -> PreparedSolve:  # fmt: skip
    """`prepare` without its cache, from the objects."""
    sources = check_points(sources, "sources", dtype=model.nodes.dtype)
    if constraint_weight is None:
        num_terms = _num_terms(model, energy)
        constraint_weight = default_constraint_weight(num_terms, sources.shape[0])
    if not is_traced(constraint_weight) and not (
        np.isfinite(constraint_weight) and constraint_weight > 0
    ):
        raise ValueError(
            f"constraint_weight must be positive and finite, got {constraint_weight!r}"
        )

    indices, cliques, surface = _handle_support(model, sources)
    sources_value = _primal(sources)

    # Tolerances below the working precision cannot be met (float32 has eps ~ 1e-7).
    floor = 100 * float(jnp.finfo(model.nodes.dtype).eps)
    if solver.rtol < floor or solver.xtol < floor:
        solver = dataclasses.replace(
            solver, rtol=max(solver.rtol, floor), xtol=max(solver.xtol, floor)
        )
    pinned = sources_value is not None and _spans_plane(sources_value)
    spec = _Spec(solver, linear, pinned)
    weight = jnp.asarray(constraint_weight, model.nodes.dtype)
    # The targets are filled in by each solve; nothing prepared depends on them.
    params = _Params(model, sources, sources, weight, energy)
    support = (indices, cliques, surface)
    if is_traced(indices):  # a jit-traced model or sources
        problem, support_min = _prepare_traced(params, support, spec, Memo())
    else:
        problem, support_min = _prepare_jit(params, support, spec)
    if not is_traced(support_min) and not float(support_min) > 0:
        raise ValueError(
            "some handle points (sources) lie outside every node's support; add nodes or "
            "widen sigma"
        )
    repeated = None if sources_value is None else _repeated_sources(sources_value)
    return PreparedSolve(params, support, spec, problem, repeated, ProgressChannel())


def _handle_support(model: ReducedModel, sources) -> tuple:
    """The handles' `support`: the nodes `(L, k)` they bind to (their slots, then the
    budget column of ball supports), their `CliquePairs`, and for a model of a mesh their
    `SurfaceSupport` (else None). Concrete where the model's nodes and widths and the
    sources are (also their primals under eager autodiff); else traced, with the cliques
    found by a host callback (`traced_cliques`)."""
    # The indices are piecewise constant: under eager autodiff they come from the values
    # being differentiated, and the clique structure with them. A `from_mesh` model binds
    # along the surface (`ReducedModel.support`); its shares stay differentiable.
    nodes_value, sources_value = _primal(model.nodes), _primal(sources)
    if nodes_value is not None and sources_value is not None:
        with jax.ensure_compile_time_eval():
            primal = eqx.tree_at(lambda m: m.nodes, model, nodes_value)
            indices, surface = primal.support(sources_value)
    else:
        indices, surface = model.support(sources)
    clique_columns = min(model.slots, model.num_nodes)
    # Handles sharing node pairs are summed per pair; entries of weight 0 couple nothing
    # (ball supports, whose weights vanish with their derivatives: `clique_tables`).
    ball = has_ball_support(model.family)
    positive = None
    if not is_traced(indices):
        sigma_value = _primal(model.sigma)
        if ball and not any(v is None for v in (nodes_value, sigma_value, sources_value)):
            # Only as many slots as some handle has nodes of positive weight, as a
            # concrete `ReducedModel.bind` keeps; the budget column stays last.
            with jax.ensure_compile_time_eval():
                indices, positive, *rest = compacted_support(
                    model.family, nodes_value, sigma_value, sources_value, model.slots,
                    indices, surface)  # fmt: skip
                surface = rest[0] if rest else None
            clique_columns = positive.shape[1]
        cliques = CliquePairs.from_indices(np.asarray(indices)[:, :clique_columns], positive)
    else:
        if ball:
            w = bind(model.family, model.nodes, model.sigma, sources, model.slots, indices,
                     surface)  # fmt: skip
            positive = jax.lax.stop_gradient(w.weights) > 0
        cliques = traced_cliques(indices[:, :clique_columns], model.num_nodes, positive)
    return indices, cliques, surface


# The width of a traced set-up's table of handle groups (`traced_cliques`).
TRACED_GROUP_WIDTH = 32


def traced_cliques(indices: Int[Array, "L K"], num_nodes: int,
                   positive: Bool[Array, "L K"] | None = None) -> CliquePairs:
    """`CliquePairs.from_indices` of traced handle indices, found on the host by a
    `jax.pure_callback`, in arrays of static sizes: the bounds the indices' shape and the
    node count allow, padded; `positive`, where given, as for `CliquePairs.from_indices`.

    - `pairs` `(Q_max, 2)`, ``Q_max = min(n (n + 1) / 2, L K (K + 1) / 2)``: the real pairs
      first, then ``(0, 0)``, which no entry of `index` refers to, so that its Gram blocks
      are zero and every product is the unpadded one;
    - `index` `(L, K, K)` as is; `nodes` `(h_max,)`, ``h_max = min(n, L K)``, padded with -1;
    - `groups` `(G_max, m)`, ``m = min(TRACED_GROUP_WIDTH, h_max)``, ``G_max = 2 h_max //
      m + 1``, padded with -1: the concrete groups row by row when they fit (the same
      preconditioner), each cut into pieces of at most ``m`` neighbours where it is wider,
      and those rows packed first-fit, largest first, into rows of ``m`` where they are too
      many (first fit leaves at most one row half empty, hence ``G_max``);
    - `filled` and `groups_filled`: the real pairs, and the rows and columns the groups
      fill. The products, the gradient's sums and the groups' solves run over those
      (`reddeform_jax._terms.term.over_filled`): over the whole padded tables, the
      armadillo's 319 pairs padded to 45,150 and its three groups of 20 nodes to five of
      128 made the traced solve's steps 3 to 5 times dearer.

    The table is narrower than the concrete groups may be (`MAX_HANDLE_BLOCK`): its
    inverses are part of the solver's state, which XLA copies at every branch of a step,
    and at the armadillo's 128 columns those copies made the traced solve 2.5 times the
    concrete one; at 32, 1.1 times.

    Without this the traced set-up had no clique structure, and its solve used neither
    the handles' Gram sums nor their exact preconditioner blocks (armadillo, 300 nodes: 9
    Newton steps and 9 s per re-solve against 4 steps and 27 ms).
    """
    num, k = indices.shape
    q_max = min(num_nodes * (num_nodes + 1) // 2, num * k * (k + 1) // 2)
    h_max = min(num_nodes, num * k)
    m = max(1, min(TRACED_GROUP_WIDTH, h_max))
    g_max = 2 * h_max // m + 1

    def host(idx, *positive):
        found, index, distinct = clique_tables(idx, *positive)  # numpy: no jax in a callback
        pairs = np.zeros((q_max, 2), np.int32)
        pairs[: len(found)] = found
        index = index.astype(np.int32)
        nodes = np.full(h_max, -1, np.int32)
        nodes[: len(distinct)] = distinct
        rows = [r[r >= 0] for r in handle_groups(found, distinct)]
        # Rows wider than the table are cut into pieces of neighbours (reverse
        # Cuthill-McKee order), as `handle_groups` cuts sets too large to invert whole.
        rows = [piece for r in rows for piece in np.array_split(r, -(-len(r) // m) or 1)]
        if len(rows) > g_max or any(len(r) > m for r in rows):  # pack rows into rows of m
            packed: list[list] = []
            for r in sorted(rows, key=len, reverse=True):
                fits = [p for p in packed if len(p) + len(r) <= m]
                fits[0].extend(r) if fits else packed.append(list(r))
            rows = packed
        groups = np.full((g_max, m), -1, np.int32)
        for i, r in enumerate(rows):
            groups[i, : len(r)] = r
        filled = np.array([len(rows), max(map(len, rows), default=0)], np.int32)
        return pairs, index, nodes, groups, np.int32(len(found)), filled

    shapes = (jax.ShapeDtypeStruct((q_max, 2), jnp.int32),
              jax.ShapeDtypeStruct((num, k, k), jnp.int32),
              jax.ShapeDtypeStruct((h_max,), jnp.int32),
              jax.ShapeDtypeStruct((g_max, m), jnp.int32),
              jax.ShapeDtypeStruct((), jnp.int32),
              jax.ShapeDtypeStruct((2,), jnp.int32))  # fmt: skip
    given = () if positive is None else (positive,)
    out = jax.pure_callback(_Remembered(host), shapes, jax.lax.stop_gradient(indices), *given,
                            vmap_method="sequential")  # fmt: skip
    return CliquePairs(*out)


class _Remembered:
    """A host function of arrays that answers a repeated query from its memory of the
    last one (a copy of its inputs and outputs), as the traced neighbour search does: a
    compiled solve called again with the same traced model and sources skips the host
    work (the armadillo's cliques: ~30 ms per call). One instance per traced call site.
    It keeps copies of what it is handed (views of XLA's buffers) and hands out its own
    arrays as they are: XLA copies a callback's answer into a buffer of its own."""

    def __init__(self, fn: Callable):
        self.fn = fn
        self.calls = 0  # how many queries were computed, not remembered
        self._last = None  # (inputs, outputs), replaced whole

    def __call__(self, *args):
        last = self._last
        if last is not None and len(last[0]) == len(args) and all(
            np.array_equal(a, b) for a, b in zip(last[0], args)
        ):
            return last[1]
        out = tuple(np.asarray(x) for x in self.fn(*args))
        self.calls += 1
        self._last = (tuple(np.array(a) for a in args), tuple(x.copy() for x in out))
        return out


def _primal(x):
    """`x`'s value where one is known: `x` itself when concrete, the primal under eager
    forward or reverse autodiff (`jax.jvp`, `jax.grad` outside a jit); else None."""
    while is_traced(x) and hasattr(x, "primal"):
        x = x.primal
    return None if is_traced(x) else x


def _spans_plane(sources) -> bool:
    """Whether concrete `sources` `(L, 3)` span a plane (are not all on one line), to
    round-off of their extent: then handles pin every global rigid motion."""
    if is_traced(sources):
        return False
    points = np.asarray(sources, np.float64)
    spread = np.linalg.svd(points - points.mean(0), compute_uv=False)
    return len(spread) > 1 and bool(spread[1] > 1e-6 * spread[0])


def _repeated_sources(sources) -> StaticArray | None:
    """``(2, R)`` pairs (row, earlier row) of `sources` that are the same point, or None
    (also for traced sources, which cannot be compared)."""
    if is_traced(sources):
        return None
    points = np.asarray(sources)
    # A stable sort of the rows keeps equal ones in their order, so a run's first is the
    # earliest (`np.unique(axis=0)` took 2 ms for 2k rows).
    order = np.lexsort(points.T[::-1])
    ranked = points[order]
    repeat = np.zeros(len(points), bool)
    repeat[1:] = np.all(ranked[1:] == ranked[:-1], axis=1)
    if not repeat.any():
        return None
    start = np.maximum.accumulate(np.where(repeat, 0, np.arange(len(points))))
    return StaticArray(np.stack([order[repeat], order[start][repeat]]))


def _check_repeated(repeated, targets) -> None:
    """A handle point listed twice must have one target: the solve cannot meet two."""
    if repeated is None or is_traced(targets):
        return
    rows, earlier = repeated.array
    t = np.asarray(targets)
    differ = np.flatnonzero(np.any(t[rows] != t[earlier], axis=1))
    if len(differ):
        i = differ[0]
        raise ValueError(
            f"sources {earlier[i]} and {rows[i]} are the same point with different targets "
            f"({len(differ)} such pairs); a point can be sent to one place only"
        )


def _check_init(init: object, model: ReducedModel) -> RigidTransforms:
    """`init` (whatever the caller passed) as the model's transforms, identity for None."""
    if init is None:
        return RigidTransforms.identity(model.num_nodes, model.nodes.dtype)
    if not isinstance(init, RigidTransforms):
        raise TypeError(f"init must be RigidTransforms, got {type(init).__name__}")
    if init.quat_wxyz.shape != (model.num_nodes, 4):
        raise ValueError(
            f"init has transforms of shape {init.quat_wxyz.shape[:-1]}, the model has "
            f"{model.num_nodes} nodes"
        )
    dtype = model.nodes.dtype
    return RigidTransforms(init.quat_wxyz.astype(dtype), init.translation.astype(dtype))


@jit
def _prepare_jit(params: _Params, support, spec: _Spec):
    problem = _problem(params, support, spec)
    dense = spec.linear.use_dense(params.model.num_nodes)
    if spec.solver.uses_rest_preconditioner and not dense:
        problem = problem.with_rest_preconditioner(spec.linear.inverse_precision)
    return problem, jnp.min(problem.handles.binding.raw_sum)


def _prepare_traced(params: _Params, support, spec: _Spec, memo: Memo):
    """`_prepare_jit` inside a trace of traced inputs, with its dearest parts remembered
    on the host by the content of what they depend on (`remembered`): the handles' Gram
    sums (a segment sum over every clique entry) and the rest preconditioner (its
    factorisations: the padded handle groups, the coarse level). The enclosing program,
    called again with the same model and sources, fetches them instead of building them
    again (armadillo, 300 nodes: the Gram sums 30-60 ms per call; the factorisations five
    768-row groups, 0.4 s and more)."""
    problem = _problem(params, support, spec)
    dense = spec.linear.use_dense(params.model.num_nodes)
    rest = spec.solver.uses_rest_preconditioner and not dense
    i = problem.handle_index
    if problem.handles.gram is None and not rest:
        return problem, jnp.min(problem.handles.binding.raw_sum)
    precision = spec.linear.inverse_precision

    def structure_of(fixed, key):  # under `jax.vmap`, once per element (a cond each)
        def build():
            handles = fixed.handles
            if handles.gram is not None:  # built here, so that a remembered one costs nothing
                gram = HandleGram.build(handles, fixed.nodes)
                handles = eqx.tree_at(lambda h: h.gram, handles, gram)
            built = fixed.with_term(i, handles)
            pre = built.with_rest_preconditioner(precision).rest_preconditioner if rest else None
            return handles.gram, pre

        return remembered(build, key, memo)

    # The support is a function of the model and the sources: not part of the key.
    key = (params.model, params.sources, params.weight, params.energy)
    key = jax.lax.stop_gradient(eqx.filter(key, eqx.is_array))
    gram, pre = one_at_a_time(structure_of, jax.lax.stop_gradient(problem), key)
    handles = problem.handles
    if gram is not None:
        handles = eqx.tree_at(lambda h: h.gram, handles, gram)
    problem = eqx.tree_at(lambda p: p.rest_preconditioner, problem.with_term(i, handles), pre,
                          is_leaf=lambda x: x is None)  # fmt: skip
    return problem, jnp.min(problem.handles.binding.raw_sum)


def _num_terms(model, energy: AbstractEnergy) -> int:
    """Number of energy terms (for the default constraint weight): it depends on shapes
    and static fields only (the energy's options are in its tree structure), so it is
    traced once per those and remembered in `SETUP_CACHE`."""
    leaves, treedef = jax.tree_util.tree_flatten((model, energy))
    key = ("num_terms", treedef, tuple((np.shape(x), jnp.result_type(x)) for x in leaves))
    found = SETUP_CACHE.get(key)
    if found is not None:
        return found
    num = jax.eval_shape(lambda m, e: e.moments(m), model, energy).mass.shape[0]
    SETUP_CACHE.put(key, num)
    return num


def _content_key(trees, settings) -> tuple | None:
    """A key for concrete `trees` by content: their structure (static fields included,
    compared by value), and per leaf its shape, dtype and a digest of its bytes; None when
    something cannot be keyed (then nothing is cached)."""
    try:
        leaves, treedef = jax.tree_util.tree_flatten(trees)
        parts = []
        for x in leaves:
            a = np.asarray(x)
            if a.dtype == object:
                return None
            digest = hashlib.blake2b(np.ascontiguousarray(a).view(np.uint8), digest_size=16)
            parts.append((a.shape, a.dtype.str, digest.digest()))
        key = ("prepare", treedef, tuple(parts), settings, bool(jax.config.jax_enable_x64))
        hash(key)
    except (TypeError, ValueError):
        return None
    return key


class SetupCache:
    """A bounded host-side memory of set-ups by content, least recently used out.

    `prepare` keeps here the `PreparedSolve` of concrete inputs, keyed by the bytes of the
    model, the sources, the constraint weight and the energy (its rule's points), and by every
    setting (`_content_key`), and the energy's term count per model shape. Only Python
    code at the call boundary reads it, never traced code: a compiled program holds the
    values it was traced with. ``maxsize`` entries at most (0 turns it off); `clear`
    empties it; ``hits`` and ``misses`` count look-ups. Entries hold device arrays (a
    `PreparedSolve` is about the size of its model's energy terms and handle bindings).
    """

    def __init__(self, maxsize: int = 8):
        self.maxsize = maxsize
        self.hits = 0
        self.misses = 0
        self._entries: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()

    def get(self, key):
        """The entry for `key` (None: absent, `key` is None, or the cache is off)."""
        if key is None or self.maxsize <= 0:
            return None
        with self._lock:
            found = self._entries.get(key)
            if found is None:
                self.misses += 1
                return None
            self._entries.move_to_end(key)
            self.hits += 1
            return found

    def put(self, key, value) -> None:
        if key is None or self.maxsize <= 0:
            return
        with self._lock:
            self._entries[key] = value
            self._entries.move_to_end(key)
            while len(self._entries) > self.maxsize:
                self._entries.popitem(last=False)

    def clear(self, kind: str | None = None) -> None:
        """Empty the cache (and its counters), or drop only the entries of one ``kind``:
        ``"prepare"`` (set-ups), ``"num_terms"`` (term counts per model shape) or
        ``"fit_channel"`` (`fit`'s progress channels)."""
        with self._lock:
            if kind is None:
                self._entries.clear()
                self.hits = self.misses = 0
                return
            for key in [k for k in self._entries if k[0] == kind]:
                del self._entries[key]

    def __len__(self) -> int:
        return len(self._entries)


SETUP_CACHE = SetupCache()


@jit
def _solve_jit(params: _Params, support, init: RigidTransforms, spec: _Spec, problem) -> Solution:
    problem = problem.with_targets(params.targets)
    fixed = jax.lax.stop_gradient(problem)
    raw = _argmin(params, support, jax.lax.stop_gradient(init), spec, fixed)
    pair_res, handle_res = problem.residuals(problem.to_local(raw.transforms))
    s2 = problem.scale**2
    terms = {"deformation": s2 * jnp.sum(pair_res**2), "constraint": s2 * jnp.sum(handle_res**2)}
    handle_error = (
        jnp.max(jnp.linalg.norm(handle_res, axis=-1)) * problem.scale / jnp.sqrt(params.weight)
    )
    # Sources outside every support (possible only when traced: `prepare` refuses
    # concrete ones) have no deformation to move: the solve has failed, whatever it says.
    supported = jnp.all(problem.handles.binding.raw_sum > 0)
    energy = terms["deformation"] + terms["constraint"]
    finite = jnp.isfinite(energy) & jnp.isfinite(handle_error)
    result = final_result(raw.result, finite, supported)
    return Solution(raw.transforms, result, raw.num_steps, energy, terms, handle_error)
