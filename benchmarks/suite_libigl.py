"""reddeform_jax vs libigl ARAP (``igl.arap_precomputation`` / ``igl.arap_solve``).

Same meshes, same handle index sets (fixed base, rotated + moved top), same targets. For
each side: set-up, cold solve (reddeform_jax: with compilation), full solve from the rest
pose, warm interactive re-solve (targets nudged, warm start from the previous result, all
vertices deformed), handle error, and quality of the full-solve output by one shared
function (ARAP spokes energy, RMS edge strain; `benchmarks._common`). reddeform_jax runs at
300 nodes (with two more configurations on the armadillo) and at 1000, where the quality
target is set (``arap_ratio_vs_igl``: its ARAP energy over libigl's), each in two
configurations: the library's defaults (a model of the points, the generalized energy's
closed form over all of space) and the mesh route that ``reddeform deform`` takes by
default (``ReducedModel.from_mesh``, geodesic, with the energy integrated over the
surface, ``PointSet.from_mesh``).
"""

from __future__ import annotations

import time

import numpy as np

from . import _common as C

TITLE = "reddeform_jax vs libigl ARAP"
COLUMNS = [
    "mesh", "vertices", "handles", "side", "config", "setup_median_s", "cold_solve_s",
    "full_solve_median_s", "interactive_median_s", "interactive_min_s", "interactive_max_s",
    "interactive_ratio_vs_igl", "full_ratio_vs_igl", "handle_error_rel", "arap_energy",
    "edge_strain_rms", "iterations", "interactive_iterations_median",
    "interactive_handle_error_rel", "interactive_energy_excess", "arap_ratio_vs_igl",
]
MESHES = ("bunny.off", "armadillo.obj", "skull.obj")
# Interactive updates: rounds of blocks of consecutive timed updates per side (`_interleaved`;
# quick runs: one round of ctx.repeats).
INTERACTIVE_ROUNDS, INTERACTIVE_BLOCK = 3, 5
# The quality target: the ARAP spokes energy of the full solve at this many nodes, against
# libigl's (the goal and the ambition, ours / libigl's).
QUALITY_NODES, QUALITY_GOAL, QUALITY_AMBITION = 1000, 2.0, 1.5
# The mesh route's configuration label, and the configurations whose set-up and full solve
# are timed.
SURFACE = "from_mesh, surface energy"
FULL = ("defaults", SURFACE)


def run(ctx: C.Context):
    try:
        import igl
    except ImportError:
        return [], [C.target("libigl present", "import igl", "libigl not installed", None)], (
            "libigl is not installed (pip install -e '.[bench]'): suite skipped.")
    num_nodes = ctx.pick(300, 60, 30)
    scenes = [C.bar_scene(edge=ctx.pick(0.1, 0.2, 0.3))]
    if not ctx.quick:
        for name in MESHES:
            s = C.mesh_scene(name)
            if s is None:
                ctx.log(f"libigl suite: {name} not found under {C.MESH_DIR}, skipped")
            else:
                scenes.append(s)
    # (label, solve options, nodes, every scene or only the armadillo); the full
    # configurations (`FULL`) have their set-up and full solve timed too.
    configs = [("defaults", {}, num_nodes, True), (SURFACE, {}, num_nodes, True)]
    if not ctx.quick:
        configs.append(("rtol=1e-6, xtol=1e-5", {"rtol": 1e-6, "xtol": 1e-5}, num_nodes, False))
        # A fixed budget per frame, as arap_solve's fixed iteration count: not converged
        # (the row says so), its handle error and quality are reported beside it.
        configs.append(("max_steps=2 per update", {"max_steps": 2}, num_nodes, False))
        # The quality target's node count.
        configs += [("defaults", {}, QUALITY_NODES, True), (SURFACE, {}, QUALITY_NODES, True)]
    rows, targets = [], []
    rounds, block = ctx.pick(INTERACTIVE_ROUNDS, 1), ctx.pick(INTERACTIVE_BLOCK, ctx.repeats)
    for scene in scenes:
        ctx.advance(scene.name)
        igl_row, igl_update = _igl(ctx, igl, scene)
        sides = []  # (label, row, update, finish) of each reddeform_jax configuration
        for label, kw, nodes, everywhere in configs:
            if not everywhere and scene.name != "armadillo.obj":
                continue  # the looser tolerance only where the target is set
            ctx.advance(f"{scene.name} reddeform_jax {nodes} nodes, {label}")
            full = label in FULL
            sides.append((label, *_rd(ctx, scene, nodes, kw, label, full=full)))
        ctx.advance(f"{scene.name} interactive updates")
        timings = _interleaved(ctx, [igl_update] + [update for _, _, update, _ in sides])
        igl_row.update(**C.stats_row("interactive", timings[0]))
        rows.append(igl_row)
        for (label, row, _, finish), t in zip(sides, timings[1:]):
            row.update(**C.stats_row("interactive", t))
            finish(t["out"])
            row["interactive_ratio_vs_igl"] = (
                row["interactive_median_s"] / igl_row["interactive_median_s"])
            if row.get("full_solve_median_s") is not None:
                row["full_ratio_vs_igl"] = row["full_solve_median_s"] / igl_row[
                    "full_solve_median_s"]
                row["arap_ratio_vs_igl"] = row["arap_energy"] / igl_row["arap_energy"]
            rows.append(row)
            nodes = row["nodes"]
            if scene.name == "armadillo.obj" and nodes == num_nodes:
                r = row["interactive_ratio_vs_igl"]
                targets.append(C.target(
                    f"interactive re-solve, {num_nodes} nodes, armadillo ({label})",
                    "<= 0.05 x libigl arap_solve",
                    f"{C.fmt_ratio(r, 0.05)} x ({C.fmt_t(row['interactive_median_s'])} vs "
                    f"{C.fmt_t(igl_row['interactive_median_s'])})", r <= 0.05))
            if nodes == QUALITY_NODES and scene.name in MESHES:
                r = row["arap_ratio_vs_igl"]
                targets.append(C.target(
                    f"ARAP spokes energy, {nodes} nodes, {scene.name} ({row['config']})",
                    f"<= {QUALITY_GOAL:g} x libigl (ambition {QUALITY_AMBITION:g} x)",
                    f"{C.fmt_ratio(r, QUALITY_GOAL)} x ({row['arap_energy']:.3g} vs "
                    f"{igl_row['arap_energy']:.3g})",
                    r <= QUALITY_GOAL))
    if not any(r["mesh"] == "armadillo.obj" for r in rows):
        targets.append(C.target(f"interactive re-solve, {num_nodes} nodes, armadillo",
                                "<= 0.05 x libigl arap_solve",
                                "not measured (quick run or mesh absent)", None))
    notes = (f"libigl arap_solve with its default max_iter={igl.ARAPData().max_iter} "
             "(ARAP_ENERGY_TYPE_DEFAULT); reddeform_jax with the library defaults "
             "(energy='generalized', solver='gauss_newton', linear_solver='auto') and, on the "
             "armadillo, a looser-tolerance row; and the mesh route of `reddeform deform` "
             f"({SURFACE!r}: ReducedModel.from_mesh, geodesic, and the generalized energy "
             "integrated over the surface, rd.PointSet.from_mesh). Its set-up (like "
             "arap_precomputation) builds the model, binds the vertices and calls "
             "rd.prepare once, and every solve is PreparedSolve.solve. handle_error_rel = "
             "max handle miss / bounding-box diagonal; arap_ratio_vs_igl = arap_energy / "
             f"libigl's (full solves; the {QUALITY_NODES}-node rows are the quality "
             "target's). "
             "Interactive: each timed call moves the top handles by 1% of the diagonal from "
             "the previous call's targets, warm-started from the previous result, and deforms "
             "all vertices; every configuration starts that loop from a converged solve. "
             f"The updates are timed in {rounds} interleaved rounds; per round each side "
             f"runs {block + 1} consecutive updates, the first untimed (it re-warms the "
             "caches), so that every side sees the same swings of the machine's load. "
             "interactive_handle_error_rel / interactive_energy_excess: the last update's "
             "handle miss (of the diagonal) and its objective above a converged solve of the "
             "same update (relative). The max_steps=2 row is a fixed budget per update, like "
             "arap_solve's fixed iteration count: not converged, judged by those two columns.")
    return rows, targets, notes


def _quality(scene, out):
    idx = scene.handle_indices
    return {
        "handle_error_rel": float(np.max(np.linalg.norm(out[idx] - scene.targets, axis=1))
                                  / scene.extent),
        "arap_energy": C.arap_spokes_energy(scene.vertices, out, scene.faces),
        "edge_strain_rms": C.rms_edge_strain(scene.vertices, out, scene.faces),
    }


def _timed_np(fn, repeats):
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return {"median": float(np.median(times)), "min": min(times), "max": max(times),
            "n": len(times), "out": out}


def _igl(ctx, igl, scene):
    v, f = scene.vertices, scene.faces
    b = scene.handle_indices.astype(np.int32)

    def setup():
        data = igl.ARAPData()
        igl.arap_precomputation(v, f, 3, b, data)
        return data

    setup_t = _timed_np(setup, ctx.repeats)
    data = setup_t["out"]
    t = time.perf_counter()
    out = igl.arap_solve(scene.targets, data, v.copy())
    cold = time.perf_counter() - t
    full = _timed_np(lambda: igl.arap_solve(scene.targets, data, v.copy()), ctx.repeats)
    out = full["out"]
    state = {"u": out, "step": 0}

    def interactive():
        state["step"] += 1
        state["u"] = igl.arap_solve(scene.nudged(state["step"]), data, state["u"])
        return state["u"]

    row = {
        "mesh": scene.name, "vertices": len(v), "handles": len(b), "side": "libigl",
        "config": f"arap, max_iter={data.max_iter}",
        **C.stats_row("setup", setup_t), "cold_solve_s": cold,
        **C.stats_row("full_solve", full), **_quality(scene, out), "iterations": data.max_iter,
    }
    return row, interactive


def _rd(ctx, scene, num_nodes, kw, label, full=True):
    import jax
    import jax.numpy as jnp

    import reddeform_jax as rd

    v = jnp.asarray(scene.vertices)
    src = jnp.asarray(scene.sources)

    # The counterpart of arap_precomputation: the model, the vertices' binding, and
    # `rd.prepare` (everything of a solve that does not depend on the targets).
    def setup():
        if label == SURFACE:
            model = rd.ReducedModel.from_mesh(scene.vertices, scene.faces, num_nodes, seed=0)
            rule = rd.PointSet.from_mesh(scene.vertices, scene.faces)
            options = dict(kw, energy=rd.Generalized(method="quadrature", quadrature=rule))
        else:
            model = rd.ReducedModel.from_points(scene.vertices, num_nodes=num_nodes, seed=0)
            options = kw
        return model, model.bind(v), rd.prepare(model, src, **options), options

    # Every timed set-up builds afresh: `rd.prepare` would answer a model and sources of
    # the same content from its cache.
    setup_t = C.timed(C.without_setup_cache(setup), repeats=ctx.repeats if full else 1,
                      warmup=1)
    model, binding, prepared, options = setup_t["out"]

    # The prepared solve compiles itself (once per shape and setting), so it is called
    # directly. (An enclosing jax.jit was once several times slower: under a trace the
    # binding fell back to a brute-force top_k search, which XLA's CPU backend runs
    # slowly; the search is now a host KD-tree there too.) Deforming all vertices is one
    # more jitted call.
    deform = jax.jit(lambda t: rd.deform(model, t, v, binding=binding))

    def solve_and_deform(targets, init):
        sol = prepared.solve(targets, init=init)
        return sol, deform(sol.transforms)

    ident = rd.RigidTransforms.identity(model.num_nodes, v.dtype)
    tg = jnp.asarray(scene.targets)
    t = time.perf_counter()
    sol, out = jax.block_until_ready(solve_and_deform(tg, ident))
    cold = time.perf_counter() - t
    row = {"mesh": scene.name, "vertices": len(scene.vertices), "handles": len(src),
           "side": "reddeform_jax", "config": f"{num_nodes} nodes, {label}",
           "nodes": num_nodes, "k_support": model.k_support}
    if full:
        full_t = C.timed(lambda: solve_and_deform(tg, ident), repeats=ctx.repeats, warmup=0)
        sol, out = full_t["out"]
        row.update(**C.stats_row("setup", setup_t), cold_solve_s=cold,
                   **C.stats_row("full_solve", full_t))
    row.update(_quality(scene, np.asarray(out)))
    row.update(iterations=int(sol.num_steps), converged=bool(sol.converged),
               solution_energy=float(sol.energy))
    # The interactive loop starts from a converged solve whatever the configuration.
    start = sol.transforms if full else rd.solve(model, src, tg).transforms
    state = {"t": start, "step": 0, "steps": []}

    def interactive():
        state["step"] += 1
        state["prev"] = state["t"]
        s, o = solve_and_deform(jnp.asarray(scene.nudged(state["step"])), state["t"])
        state["t"] = s.transforms
        state["steps"].append(s.num_steps)
        return s, o

    def finish(last):
        """The row's interactive columns from the last update (``(solution, vertices)``),
        against a converged solve of the same update from the same start."""
        steps = state["steps"]  # every update, the untimed ones of each round included
        row["interactive_iterations_median"] = float(np.median([int(s) for s in steps]))
        sol, out = last
        goal = scene.nudged(state["step"])
        ref = rd.solve(model, src, jnp.asarray(goal), init=state["prev"],
                       energy=options.get("energy", "generalized"))
        miss = np.max(np.linalg.norm(np.asarray(out)[scene.handle_indices] - goal, axis=1))
        row.update(
            interactive_converged=bool(sol.converged),
            interactive_handle_error_rel=float(miss / scene.extent),
            interactive_energy_excess=float(sol.energy / ref.energy - 1.0),
        )

    return row, interactive, finish


def _interleaved(ctx, updates):
    """Time interactive updates of several sides in interleaved rounds: per round, each
    side runs a block of consecutive updates, as an interactive session would, the first
    of them untimed (it re-warms the caches the other sides used). Minute-scale swings of
    a shared machine's speed then fall on every side alike. Returns one `C.timed`-like
    dict (with the last output) per update."""
    import jax

    rounds, block = ctx.pick(INTERACTIVE_ROUNDS, 1), ctx.pick(INTERACTIVE_BLOCK, ctx.repeats)
    times: list[list[float]] = [[] for _ in updates]
    outs = [None] * len(updates)
    for _ in range(rounds):
        for i, update in enumerate(updates):
            outs[i] = jax.block_until_ready(update())
            for _ in range(block):
                t = time.perf_counter()
                outs[i] = jax.block_until_ready(update())
                times[i].append(time.perf_counter() - t)
    return [{"median": float(np.median(ts)), "min": min(ts), "max": max(ts), "n": len(ts),
             "out": out} for ts, out in zip(times, outs)]  # fmt: skip
