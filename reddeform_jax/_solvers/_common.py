"""What every solver takes and returns."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Int

from .._linalg import LinearSolverConfig
from .._rigid import RigidTransforms


class SolverOptions(eqx.Module):
    """Static options shared by the solvers (see `reddeform_jax.solve`)."""

    max_steps: int = eqx.field(static=True, default=100)
    rtol: float = eqx.field(static=True, default=1e-10)
    xtol: float = eqx.field(static=True, default=1e-9)
    damping: float = eqx.field(static=True, default=0.0)
    linear: LinearSolverConfig = LinearSolverConfig()
    progress: object = eqx.field(static=True, default=None)


class RawResult(eqx.Module):
    transforms: RigidTransforms  # normalised coordinates
    converged: Bool[Array, ""]
    num_steps: Int[Array, ""]


def report_progress(options: SolverOptions, problem, step, objective, residuals):
    """Call ``options.progress(step, energy, max handle error)`` (world units) from inside
    the compiled loop: a host callback, only when a callback is set."""
    if options.progress is None:
        return
    s = problem.scale
    handle = jnp.max(jnp.linalg.norm(residuals[1], axis=-1)) * s / jnp.sqrt(problem.handles.weight)
    jax.debug.callback(options.progress, step, objective * s**2, handle)
