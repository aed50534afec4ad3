"""What the structured linear algebra buys: naive optimistix (``optx.LevenbergMarquardt``
with its default linear solver, a dense QR of the materialised Jacobian) on the same
flat-chart residuals as the scipy suite, against `rd.solve` (gauss_newton and
levenberg_marquardt), at small n only."""

from __future__ import annotations

import time

from . import _common as C

TITLE = "Naive optimistix (dense QR) vs reddeform_jax's structured solve"
COLUMNS = ["nodes", "unknowns", "side", "cold_s", "time_median_s", "time_min_s", "time_max_s",
           "time_runs", "ratio_vs_rd_gauss_newton", "iterations", "energy", "converged"]


def run(ctx: C.Context):
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    import reddeform_jax as rd

    sizes = ctx.pick([10, 25, 50], [10], [8])
    scene = C.bar_scene(edge=ctx.pick(0.1, 0.2, 0.3))
    rows, targets = [], []
    for n in sizes:
        ctx.advance(f"{n} nodes")
        model = rd.ReducedModel.from_points(scene.vertices, num_nodes=n, seed=0)
        src, tg = jnp.asarray(scene.sources), jnp.asarray(scene.targets)
        problem = C.reduced_problem(model, src, tg)
        residual, _ = C.flat_residual_fn(problem)
        scale2 = float(problem.scale) ** 2
        solver = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-9)

        @jax.jit
        def naive(y0):
            sol = optx.least_squares(lambda y, _: residual(y), solver, y0, max_steps=200,
                                     throw=False)
            return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]

        y0 = jnp.zeros(6 * n)
        t = time.perf_counter()
        jax.block_until_ready(naive(y0))
        cold = time.perf_counter() - t
        tm = C.timed(lambda: naive(y0), repeats=ctx.repeats, warmup=0)
        y, ok, steps = tm["out"]
        e = float(jnp.sum(residual(y) ** 2)) * scale2
        base = {"nodes": n, "unknowns": 6 * n}
        side_rows = [{**base, "side": "optx.LevenbergMarquardt (dense QR)", "cold_s": cold,
                      **C.stats_row("time", tm), "iterations": int(steps), "energy": e,
                      "converged": bool(ok)}]
        for name in ("gauss_newton", "levenberg_marquardt"):
            t = time.perf_counter()
            jax.block_until_ready(rd.solve(model, src, tg, solver=name).transforms)
            cold_rd = time.perf_counter() - t
            # Set-up included (not a cache hit), as the naive side's time includes its own.
            tr = C.timed(C.without_setup_cache(
                lambda name=name: rd.solve(model, src, tg, solver=name)),
                repeats=ctx.repeats, warmup=0)
            s = tr["out"]
            side_rows.append({**base, "side": f"rd.solve {name}", "cold_s": cold_rd,
                              **C.stats_row("time", tr), "iterations": int(s.num_steps),
                              "energy": float(s.energy), "converged": bool(s.converged)})
        t_gn = side_rows[1]["time_median_s"]
        for r in side_rows:
            r["ratio_vs_rd_gauss_newton"] = r["time_median_s"] / t_gn
        rows += side_rows
        ctx.log(f"  {n} nodes: naive {C.fmt_t(tm['median'])} vs rd {C.fmt_t(t_gn)}")
    notes = (f"Bar scene {scene.name}. The naive solver materialises the (residuals x 6n) "
             "Jacobian and QR-factorises it every step; reddeform_jax assembles block-sparse "
             "normal equations (dense Cholesky up to 64 nodes, PCG above). Energies in world "
             "units. No target: this suite shows the gap, it is not a goal.")
    return rows, targets, notes
