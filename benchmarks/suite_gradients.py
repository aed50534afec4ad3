"""Gradients through the solve: ``jax.grad`` of a loss of the deformed points with respect
to the handle targets (implicit differentiation) against the forward solve alone."""

from __future__ import annotations

from . import _common as C

TITLE = "Gradients through the solve"
COLUMNS = ["nodes", "points", "handles", "case", "time_median_s", "time_min_s", "time_max_s",
           "time_runs", "ratio_vs_forward", "compile_s"]


def run(ctx: C.Context):
    import jax
    import jax.numpy as jnp

    import reddeform_jax as rd

    scene = C.bar_scene(edge=ctx.pick(0.1, 0.2, 0.3))
    v = jnp.asarray(scene.vertices)
    src = jnp.asarray(scene.sources)
    goal = v + 0.01
    rows, targets = [], []
    for n in ctx.pick([50, 200], [30], [10]):
        ctx.advance(f"{n} nodes")
        model = rd.ReducedModel.from_points(scene.vertices, num_nodes=n, seed=0)
        binding = model.bind(v)

        def loss(tg, model=model, binding=binding):
            sol = rd.solve(model, src, tg)
            d = rd.deform(model, sol.transforms, v, binding=binding)
            return jnp.sum((d - goal) ** 2)

        fwd = jax.jit(loss)
        grad = jax.jit(jax.grad(loss))
        vg = jax.jit(jax.value_and_grad(loss))
        tg = jnp.asarray(scene.targets)
        base = {"nodes": n, "points": len(scene.vertices), "handles": int(src.shape[0])}
        t_f = C.timed(lambda: fwd(tg), repeats=ctx.repeats)
        t_g = C.timed(lambda: grad(tg), repeats=ctx.repeats)
        cases = [("forward solve + deform + loss", t_f), ("jax.grad", t_g)]
        if not ctx.quick:
            cases.append(("jax.value_and_grad", C.timed(lambda: vg(tg), repeats=ctx.repeats)))
        g = t_g["out"]
        finite = bool(jnp.all(jnp.isfinite(g)))
        for case, t in cases:
            rows.append({**base, "case": case, **C.stats_row("time", t),
                         "ratio_vs_forward": t["median"] / t_f["median"],
                         "compile_s": t["first"] - t["median"], "gradient_finite": finite})
    notes = ("Loss = sum |D(x) - goal|^2 over all vertices of the bar after rd.solve (library "
             "defaults); gradient w.r.t. the handle targets. compile_s = first call minus the "
             "median. The backward pass solves with the true Hessian by PCG (rtol 1e-12).")
    return rows, targets, notes
