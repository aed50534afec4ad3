"""The fit's speed-ups of issue 20, before and after, in one process (not a suite of
`python -m benchmarks`).

``python -m benchmarks.fit_before_after [REPEATS] [--count] [--sumner]``: the fit suite's
three scenes (the bunny, 150 nodes, Welsch with its adaptive scale, as `suite_fit.rd_fit`)
and the issue's size (10k scan points of the posed bunny, 300 nodes). "before" runs a
round's steps as they were run: every one of optimistix's steps linearises and solves for
a direction, the last one's never taken; "after" as today, a round being a fixed budget of
steps whose last solves nothing (`SolverOptions.budget`, design.md §9). (The earlier
speed-ups this script measured, a point term's dense ``J^T J`` formed by a product, rounds
of Gauss-Newton steps and one rest preconditioner for every round, are in the history of
this file.) Both are compiled first, then timed in turns (``REPEATS`` each, default 5),
so that a shared machine's load falls on both alike. ``--count``: also the linear solves
and PCG iterations of one fit each way (traced once more with counters, untimed). With
``--sumner`` one call of `trimesh.registration.nricp_sumner` per scene, for the ratio of
the issue's target.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    import jax

    jax.config.update("jax_enable_x64", True)
    import reddeform_jax as rd
    from reddeform_jax._solvers import fit as F

    from . import _common as C, suite_fit as S

    repeats = int(next((a for a in argv if a.isdigit()), 5))
    ctx = C.Context(quick=False, smoke=False, repeats=1, device="cpu", rows=())
    scenes = S.make_scenes(ctx)
    if not scenes:
        print(f"the meshes are not under {C.MESH_DIR}: nothing to measure")
        return 0
    s0 = scenes[0]
    pts, nrm = S.scan_surface(s0.truth, s0.faces, 10000, 0.0025 * s0.diagonal, seed=0)
    big = dataclasses.replace(s0, name=f"{s0.name}, 10k points", target_points=pts,
                              target_normals=nrm)  # fmt: skip
    for scene, nodes in [(sc, S.FIT_NODES) for sc in scenes] + [(big, 300)]:
        model = rd.ReducedModel.from_points(scene.vertices, num_nodes=nodes, seed=0)
        params, support, after, init = S.fit_arguments(model, scene)
        compiled = F._fit_jit
        before = dataclasses.replace(
            after, round_options=dataclasses.replace(after.round_options, budget=False))

        def run(spec):
            t = time.perf_counter()
            out = compiled(params, support, spec, init)
            jax.block_until_ready(out.points)
            return time.perf_counter() - t, out

        _, old = run(before)
        _, new = run(after)
        same = float(np.max(np.abs(np.asarray(old.points) - np.asarray(new.points))))
        times = {"before": [], "after": []}
        for _ in range(repeats):
            times["before"].append(run(before)[0])
            times["after"].append(run(after)[0])
        b, a = np.asarray(times["before"]), np.asarray(times["after"])
        eb, ea = S.vertex_error_pct(scene, old.points), S.vertex_error_pct(scene, new.points)
        line = (f"{scene.name} ({nodes} nodes, {len(scene.target_points)} points): before "
                f"min {b.min():.3f} s median {np.median(b):.3f} s, after min {a.min():.3f} s "
                f"median {np.median(a):.3f} s; after/before min {a.min() / b.min():.2f} "
                f"median {np.median(a) / np.median(b):.2f}; mean error before {eb[0]:.3f}% "
                f"after {ea[0]:.3f}%; rounds {int(old.num_iterations)} / "
                f"{int(new.num_iterations)}; points differ by {same:.1e}")  # fmt: skip
        if "--count" in argv:
            line += "; " + _counts(compiled, params, support, init, before, after)
        if "--sumner" in argv:
            t = time.perf_counter()
            out = S.nricp_sumner(scene)
            ts = time.perf_counter() - t
            line += (f"; nricp_sumner {ts:.1f} s ({S.vertex_error_pct(scene, out)[0]:.3f}%), "
                     f"after / nricp_sumner {np.median(a) / ts:.3f}")
        print(line, flush=True)
    return 0


def _counts(compiled, params, support, init, before, after) -> str:
    """The structured steps' linear solves and their PCG iterations in one fit with each
    spec, traced anew with counting callbacks."""
    import dataclasses

    import jax

    import reddeform_jax._linear.cg as cg
    import reddeform_jax._solvers.optimistix_gn as gn

    count = {"solves": 0, "cg": 0}

    def add(name, n=1):
        count[name] += int(n)

    plain_solve, plain_pcg = gn.solve_normal, cg.pcg

    def solve_normal(*args, **kwargs):
        jax.debug.callback(lambda: add("solves"))
        return plain_solve(*args, **kwargs)

    def pcg(*args, **kwargs):
        out = plain_pcg(*args, **kwargs)
        jax.debug.callback(lambda n: add("cg", n), out.num_steps)
        return out

    found = []
    gn.solve_normal, cg.pcg = solve_normal, pcg
    try:
        for spec in (before, after):
            # Another static configuration that stops the same way: a trace of its own.
            spec = dataclasses.replace(spec, correspondence_tol=spec.correspondence_tol + 1e-12)
            count.update(solves=0, cg=0)
            jax.block_until_ready(compiled(params, support, spec, init).points)
            jax.effects_barrier()
            found.append(dict(count))
    finally:
        gn.solve_normal, cg.pcg = plain_solve, plain_pcg
    b, a = found
    return (f"linear solves {b['solves']} -> {a['solves']}, PCG iterations {b['cg']} -> "
            f"{a['cg']}")


if __name__ == "__main__":
    sys.exit(main())
