"""What every solver is, takes and returns."""

from __future__ import annotations

import abc
import contextlib
import functools
import math
import numbers
import threading
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Int

from .._geometry.rigid import RigidTransforms
from .._linear.linear_solvers import AbstractLinearSolver, Auto
from .results import RESULTS

# The solvers' CG solves a step no further than to about this fraction of `xtol` in the
# max norm (`reddeform_jax._linear.cg.pcg`'s `atol`), whatever its relative tolerance: the
# 10k-node scaling solve's last step took 206 CG iterations to meet its relative
# tolerance, 57 at 0.01 xtol, for the same answer (the whole solve: 6.5 s -> 5.5 s); at
# 0.1 xtol the whole solve is another ~8% faster and its answer still within 1e-10 of the
# minimiser (xtol = 1e-9; `Solution` errors measured against a solve at xtol = 1e-12).
STEP_ATOL = 0.1


class SolverOptions(eqx.Module):
    """Static options of one run of a solver, as its loop reads them: the solver's own
    (`AbstractSolver.options` fills them in) with the linear solver and the progress
    callback of the call."""

    max_steps: int = eqx.field(static=True, default=100)
    rtol: float = eqx.field(static=True, default=1e-10)
    xtol: float = eqx.field(static=True, default=1e-9)
    damping: float = eqx.field(static=True, default=0.0)  # `LinearizeProject`'s
    linear: AbstractLinearSolver = Auto()
    # ``progress(step, energy, max_handle_error)``, called from the compiled loop; part of
    # the static configuration, so the compiled program is specific to it.
    progress: Callable | None = eqx.field(static=True, default=None)
    exact_hessian: bool = eqx.field(static=True, default=True)  # `GaussNewton`'s
    # A fixed budget of steps whose iterate alone is read (a fit's rounds): the last
    # step's query computes no direction, which no step would take. Its cost: a point
    # found stationary at the very last step reports `max_steps` instead.
    budget: bool = eqx.field(static=True, default=False)

    @property
    def step_atol(self) -> float:
        """`pcg`'s `atol` for every step: `STEP_ATOL` of `xtol`."""
        return STEP_ATOL * self.xtol


class RawResult(eqx.Module):
    """What a solver returns: its last iterate, why it stopped, and its step count."""

    transforms: RigidTransforms  # normalised coordinates
    result: RESULTS
    num_steps: Int[Array, ""]

    @property
    def converged(self) -> Bool[Array, ""]:
        return self.result == RESULTS.successful


class AbstractSolver(eqx.Module):
    """A solver of the least-squares problem over node transforms, with its options.

    Every option is static configuration (`eqx.field(static=True)`): two equal solver
    objects give the same compiled program. Each solver has

    - `max_steps`: outer iterations at most;
    - `rtol`: relative decrease of the objective below which it has converged;
    - `xtol`: step size, in units of the node bounding-box diagonal, below which it has
      converged (both raised to ``100 eps`` of the model's dtype when below it),

    and options of its own. `minimise` runs it on a problem, from transforms in the
    problem's normalised coordinates.
    """

    max_steps: eqx.AbstractVar[int]
    rtol: eqx.AbstractVar[float]
    xtol: eqx.AbstractVar[float]

    def __check_init__(self):
        if not (isinstance(self.max_steps, numbers.Integral) and self.max_steps >= 1):
            raise ValueError(f"max_steps must be a positive int, got {self.max_steps!r}")
        for name in ("rtol", "xtol"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")

    def options(
        self, linear: AbstractLinearSolver, progress: Callable | None = None
    ) -> SolverOptions:
        """The options its loop reads: its own, with `linear` and `progress`."""
        return SolverOptions(
            max_steps=self.max_steps, rtol=self.rtol, xtol=self.xtol, linear=linear,
            progress=progress,
        )  # fmt: skip

    @property
    def uses_rest_preconditioner(self) -> bool:
        """Whether its undamped PCG steps start from a preconditioner built at rest
        (`reddeform_jax._solvers.problem.Problem.with_rest_preconditioner`)."""
        return False

    @abc.abstractmethod
    def minimise(self, problem, init: RigidTransforms, options: SolverOptions) -> RawResult:
        """Minimise `problem`'s objective from `init` (normalised coordinates)."""


class ProgressChannel:
    """A compiled loop's progress reports, forwarded to whichever callable listens now.

    A compiled program keeps its host callback for good, so a callable baked into it
    would compile the solve again for every new callable (a fresh ``lambda`` per call).
    A `PreparedSolve` owns one channel and bakes it in instead, and `fit` keeps one per
    static configuration (`fit_channel`); each eager call lends it the user's callable
    for its duration (`listening`). One call listens at a time."""

    def __init__(self):
        self._lock = threading.Lock()
        self._listener: Callable | None = None

    def __call__(self, *report) -> None:
        """Forward one report (a solve's ``(step, energy, handle_error)``, a fit's
        ``(round, row)``) to the listener, if any."""
        listener = self._listener
        if listener is not None:
            listener(*report)

    @contextlib.contextmanager
    def listening(self, fn: Callable):
        """Forward reports to ``fn`` inside the block (the caller waits there for its
        result, so that every report has arrived)."""
        with self._lock:
            self._listener = fn
            try:
                yield
            finally:
                self._listener = None


def run_with_progress(
    run: Callable[[Callable | None], object],
    progress: Callable | None,
    channel: Callable[[], ProgressChannel | None],
    concrete: Callable[[], bool],
):
    """``run(reporter)``, the compiled program with `reporter` as its progress callable,
    chosen for the user's `progress`:

    - none: ``run(None)``;
    - under an enclosing trace (``concrete()`` false) or without a channel: `progress`
      itself, since its reports come when the enclosing program runs, after this call;
    - otherwise the lasting ``channel()``, lent `progress` until the result is ready, so
      that a new callable reuses the compiled program and every report has arrived.

    `channel` and `concrete` are called only when needed."""
    if progress is None:
        return run(None)
    if not callable(progress):
        raise TypeError(f"progress must be callable, got {type(progress).__name__}")
    lasting = channel() if concrete() else None
    if lasting is None:
        return run(progress)
    with lasting.listening(progress):
        return jax.block_until_ready(run(lasting))


def _call(fn, step, energy, handle_error):
    fn(int(step), float(energy), float(handle_error))


def report_progress(options: SolverOptions, problem, step, objective, residuals):
    """Report ``(step, energy, max handle error)`` (world units) to the host from inside the
    compiled loop through `jax.debug.callback`, when the solve was given a callback."""
    if options.progress is None:
        return
    s = problem.scale
    handle = jnp.max(jnp.linalg.norm(residuals[1], axis=-1)) * s / jnp.sqrt(problem.handles.weight)
    callback = functools.partial(_call, options.progress)
    jax.debug.callback(callback, step, objective * s**2, handle, ordered=True)
