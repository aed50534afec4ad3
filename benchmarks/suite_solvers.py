"""The four solvers of `rd.solve` on the same problems: iterations, time, final energy."""

from __future__ import annotations

import time

from . import _common as C

TITLE = "Solver comparison"
COLUMNS = ["problem", "nodes", "handles", "solver", "cold_s", "time_median_s", "time_min_s",
           "time_max_s", "time_runs", "iterations", "converged", "energy", "energy_rel_diff",
           "max_handle_error"]
SOLVERS = ("gauss_newton", "levenberg_marquardt", "linearize_project", "jaxopt_lm")


def run(ctx: C.Context):
    import jax
    import jax.numpy as jnp

    import reddeform_jax as rd

    problems = [("bar", C.bar_scene(edge=ctx.pick(0.1, 0.2, 0.3)), n)
                for n in ctx.pick([50], [30], [10])]
    if not ctx.quick:
        s = C.mesh_scene("bunny.off")
        if s is not None:
            problems.append(("bunny.off", s, 100))
    rows = []
    for label, scene, n in problems:
        model = rd.ReducedModel.from_points(scene.vertices, num_nodes=n, seed=0)
        src, tg = jnp.asarray(scene.sources), jnp.asarray(scene.targets)
        group = []
        for solver in SOLVERS:
            ctx.advance(f"{label} {n} nodes {solver}")
            t = time.perf_counter()
            jax.block_until_ready(rd.solve(model, src, tg, solver=solver).transforms)
            cold = time.perf_counter() - t
            # Full solves, set-up included (not a cache hit).
            tm = C.timed(C.without_setup_cache(
                lambda solver=solver: rd.solve(model, src, tg, solver=solver)),
                repeats=ctx.repeats, warmup=0)
            s = tm["out"]
            group.append({"problem": f"{label} ({len(scene.vertices)} v)", "nodes": n,
                          "handles": int(src.shape[0]), "solver": solver, "cold_s": cold,
                          **C.stats_row("time", tm), "iterations": int(s.num_steps),
                          "converged": bool(s.converged), "energy": float(s.energy),
                          "max_handle_error": float(s.max_handle_error)})
        e_min = min(r["energy"] for r in group)
        for r in group:
            r["energy_rel_diff"] = (r["energy"] - e_min) / e_min
        rows += group
    notes = ("Library defaults for every solver (rtol=1e-10, xtol=1e-9, max_steps=100, "
             "linear_solver='auto'); each starts from the identity. energy_rel_diff is "
             "relative to the lowest energy of the group.")
    return rows, [], notes
