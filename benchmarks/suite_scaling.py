"""Scaling: solve time per outer iteration and in full vs nodes, peak memory, deform
throughput vs points, energy + gradient at 10k nodes, cold compile time, and the number of
re-compilations when only the targets change (must be 0).

The shape is a jittered grid of points filling a 1 x 8 x 1 box (y up), 3 points per node
(at least 20k); handles are its lowest and highest 5% in y (the top rotated by 30 degrees
about x and moved), as in the libigl suite.
"""

from __future__ import annotations

import time

import numpy as np

from . import _common as C

TITLE = "Scaling"
COLUMNS = [
    "case", "nodes", "points", "handles", "iterations", "converged", "compile_s",
    "solve_median_s", "solve_min_s", "solve_max_s", "solve_runs", "per_iteration_s",
    "peak_rss_delta_bytes", "points_per_s", "time_median_s",
    "recompilations",
]


def _model(n, min_points=20000):
    import reddeform_jax as rd

    pts = C.volume_points(max(min_points, 3 * n))
    t = time.perf_counter()
    model = rd.ReducedModel.from_points(pts, num_nodes=n, seed=0)
    setup = time.perf_counter() - t
    scene = C.make_scene(f"box {n}", pts, np.zeros((0, 3), np.int64))
    return model, scene, setup


def run(ctx: C.Context):
    import jax
    import jax.numpy as jnp

    import reddeform_jax as rd

    sizes = ctx.pick([250, 500, 1000, 2000, 4000, 10000, 16000], [100], [50])
    min_points = ctx.pick(20000, 4000, 2000)
    budget_s = 30.0  # per size: fewer timed runs when one solve takes long (reported)
    one_iteration_only = {16000}
    rows, targets = [], []
    compile_at, solve_at = {}, {}
    for n in sizes:
        ctx.advance(f"solve, {n} nodes")
        model, scene, setup = _model(n, min_points)
        src, tg = jnp.asarray(scene.sources), jnp.asarray(scene.targets)
        ident = rd.RigidTransforms.identity(n, src.dtype)
        kw = {"max_steps": 2} if n in one_iteration_only else {}
        # rd.solve is called directly (it compiles itself once per shape and setting). A
        # full solve includes its set-up, so the set-up cache is emptied before each call.
        # (An enclosing jax.jit was once 2.8x slower at 1k nodes: under a trace the binding
        # fell back to a brute-force top_k search; it is now a host KD-tree there too.)
        solve = C.without_setup_cache(lambda tg, init, model=model, src=src, kw=kw: rd.solve(
            model, src, tg, init=init, **kw))
        with C.PeakRSS() as mem:
            t = time.perf_counter()
            first = jax.block_until_ready(solve(tg, ident))
            cold_s = time.perf_counter() - t
        first_s = time.perf_counter()
        jax.block_until_ready(solve(tg, ident))
        first_s = time.perf_counter() - first_s
        runs = int(min(ctx.repeats, max(1, budget_s // max(first_s, 1e-9))))
        tm = C.timed(lambda: solve(tg, ident), repeats=runs, warmup=0)
        sol = tm["out"]
        compile_s = max(cold_s - tm["median"], 0.0)  # tracing + compilation
        steps = int(sol.num_steps)
        row = {
            "case": "solve (one outer iteration timing)" if kw else "full solve",
            "nodes": n, "points": len(scene.vertices), "handles": int(src.shape[0]),
            "pairs": model.num_pairs, "setup_s": setup, "iterations": steps,
            "converged": bool(sol.converged), "energy": float(sol.energy),
            "max_handle_error": float(sol.max_handle_error), "compile_s": compile_s,
            **C.stats_row("solve", tm), "per_iteration_s": tm["median"] / max(steps, 1),
            "peak_rss_delta_bytes": mem.delta,
        }
        del first
        rows.append(row)
        compile_at[n], solve_at[n] = compile_s, row
        ctx.log(f"  {n} nodes: {steps} steps, {C.fmt_t(tm['median'])}, compile "
                f"{compile_s:.1f} s")

    # Re-compilations when only the targets change, through the public rd.solve.
    n_rc = ctx.pick(1000, sizes[0], sizes[0])
    ctx.advance(f"re-compilations, {n_rc} nodes")
    model, scene, _ = _model(n_rc, min_points)
    src = jnp.asarray(scene.sources)
    jax.block_until_ready(rd.solve(model, src, jnp.asarray(scene.targets)).transforms)
    with C.CompileCounter() as counter:
        for step in range(1, 6):
            sol = rd.solve(model, src, jnp.asarray(scene.nudged(step)))
            jax.block_until_ready(sol.transforms)
    fn = jax.jit(lambda tg: rd.solve(model, src, tg).transforms)
    jax.block_until_ready(fn(jnp.asarray(scene.targets)))
    with C.CompileCounter() as counter_jit:
        for step in range(1, 6):
            jax.block_until_ready(fn(jnp.asarray(scene.nudged(step))))
    rows.append({"case": "re-compilations over 5 new target sets (rd.solve)", "nodes": n_rc,
                 "recompilations": counter.count})
    rows.append({"case": "re-compilations over 5 new target sets (jax.jit(rd.solve))",
                 "nodes": n_rc, "recompilations": counter_jit.count})

    # Deform throughput.
    n_deform = ctx.pick(1000, 100, 50)
    model, _, _ = _model(n_deform, min_points)
    rng = np.random.default_rng(1)
    rot = C.rotation_x(0.2)
    t_def = rd.RigidTransforms.from_matrices(
        jnp.asarray(np.broadcast_to(rot, (n_deform, 3, 3)).copy()),
        jnp.asarray(rng.normal(scale=0.01, size=(n_deform, 3))))
    deform = jax.jit(lambda t, p, b: rd.deform(model, t, p, binding=b))
    for num in ctx.pick([10_000, 100_000, 1_000_000], [10_000, 100_000], [10_000]):
        ctx.advance(f"deform {num} points")
        pts = jnp.asarray(C.volume_points(num, seed=2))
        binding = model.bind(pts)
        tm = C.timed(lambda p=pts, b=binding: deform(t_def, p, b), repeats=ctx.repeats)
        rows.append({"case": "deform", "nodes": n_deform, "points": num,
                     **C.stats_row("time", tm), "points_per_s": num / tm["median"]})
        pts = binding = None

    # Energy + gradient.
    n_e = ctx.pick(10000, 1000, 50)
    ctx.advance(f"energy + gradient, {n_e} nodes")
    model, _, _ = _model(n_e, min_points)
    t0 = rd.RigidTransforms.from_matrices(
        jnp.asarray(np.broadcast_to(C.rotation_x(0.1), (n_e, 3, 3)).copy()),
        jnp.asarray(rng.normal(scale=0.01, size=(n_e, 3))))
    vg = jax.jit(jax.value_and_grad(lambda t: rd.energy(model, t)))
    tm = C.timed(lambda: vg(t0), repeats=ctx.repeats)
    rows.append({"case": "energy + gradient", "nodes": n_e, "pairs": model.num_pairs,
                 **C.stats_row("time", tm), "compile_s": tm["first"] - tm["median"]})

    # Targets.
    def solve_target(n, limit):
        if n not in solve_at:
            return C.target(f"full solve, {n} nodes", f"<= {limit} s", "not measured", None)
        r = solve_at[n]
        return C.target(f"full solve, {n} nodes", f"<= {limit} s",
                        f"{C.fmt_t(r['solve_median_s'])} ({r['iterations']} iterations)",
                        r["solve_median_s"] <= limit)

    targets.append(solve_target(1000, 0.3))
    targets.append(solve_target(10000, 3.0))
    per = [(n, solve_at[n]["per_iteration_s"]) for n in sizes]
    if len(per) >= 2:
        ns, ts = np.log([p[0] for p in per]), np.log([p[1] for p in per])
        slope = float(np.polyfit(ns, ts, 1)[0])
        targets.append(C.target("per-iteration cost vs nodes", "~ linear (log-log slope ~1)",
                                f"slope {slope:.2f} over {sizes[0]}-{sizes[-1]} nodes",
                                slope <= 1.3))
    n_c = 1000 if 1000 in compile_at else sizes[0]
    targets.append(C.target(f"cold compile ({n_c} nodes)", "<= 10 s",
                            f"{compile_at[n_c]:.1f} s", compile_at[n_c] <= 10))
    rc = counter.count + counter_jit.count
    targets.append(C.target("re-compilations when only targets change", "0",
                            f"{counter.count} (rd.solve), {counter_jit.count} (jax.jit)",
                            rc == 0))
    gpu_note = "GPU not lent to this task: open" if ctx.device == "cpu" else None
    big = [r for r in rows if r["case"] == "deform" and r["points"] == 1_000_000]
    targets.append(C.target(
        "GPU: 1M-point deform", "<= 1 ms",
        (f"{C.fmt_t(big[0]['time_median_s'])} on {ctx.device}" if big else "not measured")
        + (f" ({gpu_note})" if gpu_note else ""),
        None if ctx.device == "cpu" or not big else big[0]["time_median_s"] <= 1e-3))
    top = solve_at.get(16000)
    targets.append(C.target(
        "GPU: 16k-node outer iteration", "<= 5 ms",
        (f"{C.fmt_t(top['per_iteration_s'])} on {ctx.device}" if top else "not measured")
        + (f" ({gpu_note})" if gpu_note else ""),
        None if ctx.device == "cpu" or not top else top["per_iteration_s"] <= 5e-3))
    notes = ("Library defaults (generalized energy, gauss_newton, linear_solver='auto': dense "
             "Cholesky up to 64 nodes, block-Jacobi PCG above). per_iteration_s = solve "
             "median / iterations; at 16k nodes the solve is capped at max_steps=2 and only "
             "the per-iteration figure is meaningful. Sizes whose single solve exceeds 6 s "
             "get fewer than 5 timed runs (solve_runs says how many). rd.solve is called "
             "directly (no enclosing jax.jit); compile_s = first call minus the warm median "
             "(tracing + compilation). peak_rss_delta_bytes: "
             "process RSS above its level before "
             "compile + first solve (psutil, 5 ms sampling). Re-compilations counted with "
             "jax.monitoring's backend-compile events.")
    return rows, targets, notes
