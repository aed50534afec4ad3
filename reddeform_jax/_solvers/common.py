"""What every solver takes and returns."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Int

from .._geometry.rigid import RigidTransforms
from .._linear.cg import LinearSolverConfig
from .results import RESULTS

# The solvers' CG solves a step no further than to about this fraction of `xtol` in the
# max norm (`reddeform_jax._linear.cg.pcg`'s `atol`), whatever its relative tolerance: the
# 10k-node scaling solve's last step took 206 CG iterations to meet its relative
# tolerance, 57 at 0.01 xtol, for the same answer (the whole solve: 6.5 s -> 5.5 s); at
# 0.1 xtol the whole solve is another ~8% faster and its answer still within 1e-10 of the
# minimiser (xtol = 1e-9; `Solution` errors measured against a solve at xtol = 1e-12).
STEP_ATOL = 0.1


class SolverOptions(eqx.Module):
    """Static options shared by the solvers (see `reddeform_jax.solve`)."""

    max_steps: int = eqx.field(static=True, default=100)
    rtol: float = eqx.field(static=True, default=1e-10)
    xtol: float = eqx.field(static=True, default=1e-9)
    damping: float = eqx.field(static=True, default=0.0)
    linear: LinearSolverConfig = LinearSolverConfig()
    progress: bool = eqx.field(static=True, default=False)
    exact_hessian: bool = eqx.field(static=True, default=True)  # gauss_newton's steps

    @property
    def step_atol(self) -> float:
        """`pcg`'s `atol` for every step: `STEP_ATOL` of `xtol`."""
        return STEP_ATOL * self.xtol


class RawResult(eqx.Module):
    """What a solver returns: its last iterate, why it stopped, and its step count."""

    transforms: RigidTransforms  # normalised coordinates
    result: RESULTS
    num_steps: Int[Array, ""]


# The user's progress callback lives here, not in the compiled program, so that any callback
# reuses one compilation; `reddeform_jax.solve` sets it around a call and waits for the
# result before clearing it.
PROGRESS: list = [None]


def _dispatch(step, energy, handle_error):
    fn = PROGRESS[0]
    if fn is not None:
        fn(int(step), float(energy), float(handle_error))


def report_progress(options: SolverOptions, problem, step, objective, residuals):
    """Report ``(step, energy, max handle error)`` (world units) to the host from inside the
    compiled loop, when the solve was asked for progress."""
    if not options.progress:
        return
    s = problem.scale
    handle = jnp.max(jnp.linalg.norm(residuals[1], axis=-1)) * s / jnp.sqrt(problem.handles.weight)
    jax.debug.callback(_dispatch, step, objective * s**2, handle, ordered=True)
