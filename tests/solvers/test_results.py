"""`rd.RESULTS`: every solver says why it stopped; one test per code that forces it."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import lifted_bar

import reddeform_jax as rd
from reddeform_jax._linear import cg as _cg

# jaxopt's programs take long to compile: its cases run with the slow tests.
SOLVERS = ["gauss_newton", "levenberg_marquardt", "linearize_project",
           pytest.param("jaxopt_lm", marks=pytest.mark.slow)]  # fmt: skip


@pytest.fixture(scope="module")
def bar():
    return lifted_bar(20)


def test_a_solve_that_converges_is_successful(bar):
    model, sources, targets = bar
    sol = rd.solve(model, sources, targets)
    assert sol.result == rd.RESULTS.successful
    assert bool(sol.converged) and rd.RESULTS[sol.result] == ""


@pytest.mark.parametrize("solver", SOLVERS)
def test_one_step_reaches_max_steps(bar, solver):
    model, sources, targets = bar
    sol = rd.solve(model, sources, targets, solver=solver, max_steps=1)
    assert sol.result == rd.RESULTS.max_steps_reached, rd.RESULTS[sol.result]
    assert not bool(sol.converged)
    assert np.all(np.isfinite(np.asarray(sol.transforms.translation)))


@pytest.mark.parametrize("solver", SOLVERS)
def test_a_traced_nan_target_is_nonfinite(bar, solver):
    """A NaN cannot be refused inside jit: the solve reports it, and stops early instead of
    running to `max_steps`."""
    model, sources, targets = bar
    solve = jax.jit(lambda tg: rd.solve(model, sources, tg, solver=solver))
    bad = targets.copy()
    bad[0, 1] = np.nan
    sol = solve(bad)
    assert sol.result == rd.RESULTS.nonfinite, rd.RESULTS[sol.result]
    assert not bool(sol.converged)
    if solver != "jaxopt_lm":  # jaxopt's loop has no test for it and runs on
        assert int(sol.num_steps) <= 1
    assert solve(targets).result == rd.RESULTS.successful


def test_traced_sources_outside_every_support(bar):
    model, sources, targets = bar
    solve = jax.jit(lambda src, tg: rd.solve(model, src, tg))
    outside = sources.copy()
    outside[0] = [1e4, 0.0, 0.0]
    sol = solve(outside, targets)
    assert sol.result == rd.RESULTS.handles_outside_support, rd.RESULTS[sol.result]
    assert not bool(sol.converged)
    assert solve(sources, targets).result == rd.RESULTS.successful


@pytest.mark.parametrize("solver", ["gauss_newton", "levenberg_marquardt", "linearize_project"])
def test_a_failing_linear_solve(bar, solver, monkeypatch):
    """The dense path's Cholesky made to return NaN (as it does for a matrix that is not
    positive definite) while the objective stays finite. The compiled solves are dropped
    before and after, so that no program traced with the broken solve outlives the test."""
    original = _cg.cholesky_solve
    broken = lambda matrix, b: eqx.tree_at(
        lambda r: r.value, original(matrix, b), jnp.full_like(b, jnp.nan)
    )
    jax.clear_caches()
    monkeypatch.setattr(_cg, "cholesky_solve", broken)
    try:
        model, sources, targets = bar
        sol = rd.solve(model, sources, targets, solver=solver, max_steps=17)
    finally:
        monkeypatch.undo()
        jax.clear_caches()
    assert sol.result == rd.RESULTS.linear_solver_failed, rd.RESULTS[sol.result]
    assert np.all(np.isfinite(np.asarray(sol.transforms.translation)))


def test_results_under_vmap(bar):
    """One code per batch element; `converged` follows it."""
    model, sources, targets = bar
    bad = targets.copy()
    bad[0, 1] = np.nan
    batch = jnp.stack([jnp.asarray(targets), jnp.asarray(bad)])
    sol = jax.vmap(lambda tg: rd.solve(model, sources, tg))(batch)
    assert sol.result._value.shape == (2,)
    assert list(np.asarray(sol.converged)) == [True, False]
    assert bool((sol.result == rd.RESULTS.nonfinite)[1])


def test_every_failure_has_a_message():
    codes = [rd.RESULTS.max_steps_reached, rd.RESULTS.nonfinite,
             rd.RESULTS.linear_solver_failed, rd.RESULTS.handles_outside_support]  # fmt: skip
    messages = [rd.RESULTS[c] for c in codes]
    assert all(m and "\n" not in m for m in messages) and len(set(messages)) == len(codes)
