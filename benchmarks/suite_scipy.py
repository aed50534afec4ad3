"""reddeform_jax vs scipy.optimize.least_squares(method="trf", jac_sparsity=...) on the
identical reduced problem.

Both minimise the same sum of squares: reddeform_jax's own `Problem` residuals (pair terms
+ handle terms, normalised units) through the flat chart of `reddeform_jax._solvers.problem.chart`
about the identity pose. scipy gets them as a jitted function and the Jacobian's sparsity
from the pair/handle structure (finite differences with column grouping, its LSMR
trust-region solver); reddeform_jax runs `rd.solve` with its defaults. Both start from the
identity and stop at the same relative objective decrease, 1e-8 (scipy's default ftol; its
xtol and gtol at their defaults, 1e-8; reddeform_jax rtol=1e-8, its other settings default).
A tighter tolerance is not reachable by scipy here: its finite-difference Jacobians are
accurate to about 1e-8.
"""

from __future__ import annotations

import time

import numpy as np

from . import _common as C

TITLE = "reddeform_jax vs scipy least_squares (trf, jac_sparsity)"
COLUMNS = [
    "nodes", "handles", "unknowns", "residuals", "side", "time_median_s", "time_min_s",
    "time_max_s", "time_runs", "speedup_vs_scipy", "iterations", "function_evals",
    "energy", "energy_rel_diff", "max_handle_error",
]


def _timed_np(fn, repeats, budget_s=40.0):
    t = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t
    runs = int(min(repeats, max(1, budget_s // max(first, 1e-9))))
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return {"median": float(np.median(times)), "min": min(times), "max": max(times),
            "n": runs, "out": out, "first": first}


def run(ctx: C.Context):
    import jax
    import jax.numpy as jnp
    import scipy.optimize

    import reddeform_jax as rd

    sizes = ctx.pick([30, 100], [30], [10])
    scene = C.bar_scene(edge=ctx.pick(0.1, 0.2, 0.3))
    rows, targets = [], []
    for n in sizes:
        ctx.advance(f"{n} nodes")
        model = rd.ReducedModel.from_points(scene.vertices, num_nodes=n, seed=0)
        src, tg = jnp.asarray(scene.sources), jnp.asarray(scene.targets)
        problem = C.reduced_problem(model, src, tg)
        residual, _ = C.flat_residual_fn(problem)
        res_jit = jax.jit(residual)
        sparsity = C.jac_sparsity(problem)
        y0 = np.zeros(6 * n)
        fun = lambda y: np.asarray(res_jit(jnp.asarray(y)))
        fun(y0)  # compile outside the timing

        # Set-up included, as scipy's time includes all of its work.
        tm_rd = C.timed(C.without_setup_cache(lambda: rd.solve(model, src, tg, rtol=1e-8)),
                        repeats=ctx.repeats)
        sol = tm_rd["out"]
        e_rd = float(sol.energy)

        def scipy_solve():
            return scipy.optimize.least_squares(
                fun, y0, jac_sparsity=sparsity, method="trf", ftol=1e-8, xtol=1e-8,
                gtol=1e-8, max_nfev=1000)

        tm_sp = _timed_np(scipy_solve, ctx.repeats, budget_s=ctx.pick(60.0, 10.0, 1.0))
        res = tm_sp["out"]
        e_sp = float(np.sum(res.fun**2) * float(problem.scale) ** 2)
        # The same handle error measure for both: from the handle residual rows.
        h_rows = res.fun[12 * problem.moments.mass.shape[0]:].reshape(-1, 3)
        h_err_sp = float(np.max(np.linalg.norm(h_rows, axis=1)) * float(problem.scale)
                         / np.sqrt(float(problem.handles.weight)))
        common = {"nodes": n, "handles": int(src.shape[0]), "unknowns": 6 * n,
                  "residuals": int(sparsity.shape[0]), "jac_nonzeros": int(sparsity.nnz)}
        speedup = tm_sp["median"] / tm_rd["median"]
        e_ref = min(e_rd, e_sp)
        rows.append({**common, "side": "scipy trf", **C.stats_row("time", tm_sp),
                     "iterations": None, "function_evals": int(res.nfev),
                     "jacobian_evals": int(res.njev), "status": int(res.status),
                     "energy": e_sp, "energy_rel_diff": (e_sp - e_ref) / e_ref,
                     "max_handle_error": h_err_sp})
        rows.append({**common, "side": "reddeform_jax", **C.stats_row("time", tm_rd),
                     "speedup_vs_scipy": speedup, "iterations": int(sol.num_steps),
                     "converged": bool(sol.converged), "energy": e_rd,
                     "energy_rel_diff": (e_rd - e_ref) / e_ref,
                     "max_handle_error": float(sol.max_handle_error),
                     "cold_s": tm_rd["first"]})
        ctx.log(f"  {n} nodes: rd {C.fmt_t(tm_rd['median'])}, scipy "
                f"{C.fmt_t(tm_sp['median'])} ({speedup:.1f}x); energies {e_rd:.6g} / {e_sp:.6g}")
        targets.append(C.target(
            f">= 10x faster than scipy least_squares, {n} nodes", ">= 10x",
            f"{speedup:.1f}x ({C.fmt_t(tm_rd['median'])} vs {C.fmt_t(tm_sp['median'])}); "
            f"energies differ by {abs(e_rd - e_sp) / e_ref:.1e} (relative)", speedup >= 10))
    notes = (f"Bar scene {scene.name}, handles = lowest/highest 5% in y (top rotated 30 deg). "
             "energy is the objective in world units (as Solution.energy reports it); "
             "energy_rel_diff is relative to the lower of the two. scipy's time includes its "
             "finite-difference Jacobians (the residual function is jitted and compiled "
             "before timing); reddeform_jax's time is a warm rd.solve call, its set-up "
             "included (the set-up cache is emptied before each timed call). status is scipy's "
             "(1-4 converged, 0 hit max_nfev=1000).")
    return rows, targets, notes
