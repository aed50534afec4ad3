"""Why a solve stopped: `RESULTS`, an `equinox.Enumeration` (as optimistix's `RESULTS`).

A result is a traced value: it passes through `jax.jit` and `jax.vmap` like an integer
array, compares with ``==`` to give a boolean array, and ``RESULTS[result]`` gives its
message outside a trace. A solve reports exactly one code; where several apply, the one
that names the cause wins (`final_result`).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Int


class RESULTS(eqx.Enumeration):
    """Why a solve stopped (`Solution.result`).

    - `successful`: the solver met its tolerances.
    - `max_steps_reached`: it took `max_steps` steps without meeting them.
    - `nonfinite`: NaN or inf appeared, in traced inputs (targets, sources, weights) or in
      the iteration; the transforms returned are the last finite iterate.
    - `linear_solver_failed`: a step's linear solve returned non-finite values although
      the objective and its gradient were finite.
    - `handles_outside_support`: some handle points (traced sources; concrete ones are
      refused with a `ValueError`) lie outside every node's support, so no node moves them.
    """

    __module__ = "reddeform_jax"  # where users find it: its repr is `reddeform_jax.RESULTS<...>`

    successful = ""
    max_steps_reached = "the solver took max_steps steps without meeting its tolerances"
    nonfinite = "NaN or inf appeared (in traced inputs or during the iteration)"
    linear_solver_failed = "the linear solve of a step returned non-finite values"
    handles_outside_support = (
        "some handle points lie outside every node's support (add nodes or widen sigma)"
    )


def from_optimistix(result: optx.RESULTS) -> RESULTS:
    """The code of an optimistix result: its step limit and non-finite values map to ours;
    every other failure optimistix can report for a least-squares solve comes from a
    linear solve (lineax's codes, which optimistix's extend)."""
    out = RESULTS.where(
        result == optx.RESULTS.successful, RESULTS.successful, RESULTS.linear_solver_failed
    )
    out = RESULTS.where(
        result == optx.RESULTS.nonlinear_max_steps_reached, RESULTS.max_steps_reached, out
    )
    nonfinite = (result == optx.RESULTS.nonfinite) | (result == optx.RESULTS.nonfinite_input)
    return RESULTS.where(nonfinite, RESULTS.nonfinite, out)


def final_result(solver: RESULTS, finite, supported) -> RESULTS:
    """One code from the solver's own and the checks made after it: sources outside every
    support first (the cause of whatever the solver saw), then non-finite values in the
    answer, then the solver's code. `finite`, `supported`: scalar booleans."""
    out = RESULTS.where(jnp.asarray(finite), solver, RESULTS.nonfinite)
    return RESULTS.where(jnp.asarray(supported), out, RESULTS.handles_outside_support)


def result_code(result: RESULTS) -> Int[Array, "*batch"]:
    """`result` as its integer code, for a boundary that carries only arrays (the outputs
    of a stored program); `result_of_code` is its inverse."""
    return jnp.asarray(result._value)


def result_of_code(code) -> RESULTS:
    """The result whose integer code is ``code`` (from `result_code`)."""
    return eqx.tree_at(lambda r: r._value, RESULTS.successful, jnp.asarray(code, jnp.int32))
