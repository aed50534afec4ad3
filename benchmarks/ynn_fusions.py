"""The library's compile options against XLA's defaults, in one process (not a suite of
`python -m benchmarks`).

``python -m benchmarks.ynn_fusions [REPEATS]``: four programs, each compiled twice, with
XLA's default options and with `reddeform_jax.compile_options()` (YNNPACK fusions for dots
alone), then timed in turns (``REPEATS`` each, default 7), so that a shared machine's load
falls on both alike:

- 100 CG products ``J^T W J z`` of a fit's point-to-plane data term (the bunny's vertices
  on 150 nodes, bound to the 9 slots a fit keeps, random normals and pose), over the
  Jacobian's rows as a fit runs them and from the arms (as before the rows were formed);
- a warm `rd.fit` of the fit suite's first scene (the bunny posed by libigl ARAP, an 8k
  point noisy scan, 150 nodes, Welsch), its program as `rd.fit` calls it;
- the armadillo's tuned re-solve (300 nodes, the `natural` suite's nudged handles),
  `PreparedSolve.solve` inside a jit;
- the weights of the armadillo's vertices on those 300 nodes, their nodes given: what a
  traced deformation evaluates when it binds in the program.

Prints the median and minimum of each, and their ratio.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def _timed(fns: dict, repeats: int) -> dict:
    import jax

    for f in fns.values():
        jax.block_until_ready(f())
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, f in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(f())
            times[name].append(time.perf_counter() - t)
    return times


def _report(label: str, times: dict, per: float = 1.0) -> None:
    (a, ta), (b, tb) = times.items()
    med = {k: float(np.median(v)) / per for k, v in times.items()}
    low = {k: float(np.min(v)) / per for k, v in times.items()}
    print(f"{label}: {a} median {1e3 * med[a]:.3f} ms (min {1e3 * low[a]:.3f}), "
          f"{b} median {1e3 * med[b]:.3f} ms (min {1e3 * low[b]:.3f}), "
          f"ratio {med[b] / med[a]:.2f}")  # fmt: skip


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import reddeform_jax as rd
    from reddeform_jax import RigidTransforms
    from reddeform_jax._solvers import fit as F
    from reddeform_jax.internal import PointTerm, bind

    from . import _common as C, suite_fit as S

    repeats = int(argv[0]) if argv else 7
    ours = rd.compile_options()
    print(f"XLA's defaults against {ours or 'the same (this XLA has none of our options)'}")
    variants = {"default": None, "ours": ours or None}

    scene = C.mesh_scene("bunny.off")
    if scene is None:
        print(f"the meshes are not under {C.MESH_DIR}: nothing to measure")
        return 0
    model = rd.ReducedModel.from_points(scene.vertices, num_nodes=150, seed=0)
    rng = np.random.default_rng(0)
    src = jnp.asarray(scene.vertices)
    indices, slots, _ = F._support_indices(model, np.asarray(scene.vertices))  # as a fit binds
    binding = bind(model.family, model.nodes, model.sigma, src, slots, indices)
    normals = rng.normal(size=src.shape)
    normals = jnp.asarray(normals / np.linalg.norm(normals, axis=1, keepdims=True))
    term = PointTerm(src, src, binding, 1.0, None, None, normals[:, None, :])
    quat = np.concatenate([np.ones((model.num_nodes, 1)),
                           0.05 * rng.normal(size=(model.num_nodes, 3))], 1)
    pose = RigidTransforms(jnp.asarray(quat / np.linalg.norm(quat, axis=1, keepdims=True)),
                           jnp.asarray(0.01 * rng.normal(size=(model.num_nodes, 3))))
    z0 = jnp.asarray(rng.normal(size=(model.num_nodes, 6)))

    def products(z, rows):
        jac = term.jacobian(model.nodes, pose)
        if not rows:  # the products from the arms, as for an unprojected term
            jac = eqx.tree_at(lambda j: j.rows, jac, None)
        return jax.lax.fori_loop(0, 100, lambda i, y: 1e-3 * jac.normal_mv(y) + z, z)

    for rows, label in ((True, "over the Jacobian's rows"), (False, "from the arms")):
        fns = {n: jax.jit(lambda z, rows=rows: products(z, rows), compiler_options=o)
               for n, o in variants.items()}  # fmt: skip
        _report(f"100 data-term CG products {label}, per product",
                _timed({n: (lambda f=f: f(z0)) for n, f in fns.items()}, repeats), per=100)

    ctx = C.Context(quick=False, smoke=False, repeats=1, device="cpu", rows=())
    fit_scene = S.make_scenes(ctx)[0]
    params, support, spec, init = S.fit_arguments(model, fit_scene)
    compiled = F._fit_jit
    run = lambda p, s, i: compiled(p, s, spec, i)
    fns = {n: jax.jit(run, compiler_options=o) for n, o in variants.items()}
    _report("warm fit, bunny, 150 nodes",
            _timed({n: (lambda f=f: f(params, support, init).points) for n, f in fns.items()},
                   repeats))  # fmt: skip

    arm = C.mesh_scene("armadillo.obj")
    model = rd.ReducedModel.from_points(arm.vertices, num_nodes=300, seed=0)
    start = rd.solve(model, arm.sources, arm.targets).transforms
    nudges = [jnp.asarray(arm.nudged(i + 1)) for i in range(4)]
    prepared = rd.prepare(model, arm.sources)
    step = lambda p, tg, init: p.solve(tg, init=init).transforms
    fns = {n: jax.jit(step, compiler_options=o) for n, o in variants.items()}
    count = iter(range(10**9))
    _report("armadillo tuned re-solve, 300 nodes",
            _timed({n: (lambda f=f: f(prepared, nudges[next(count) % 4], start))
                    for n, f in fns.items()}, repeats))  # fmt: skip

    points = jnp.asarray(arm.vertices)
    table = model.support_indices(points)
    weights = lambda x, idx: bind(model.family, model.nodes, model.sigma, x, model.slots,
                                  idx).weights  # fmt: skip
    fns = {n: jax.jit(weights, compiler_options=o) for n, o in variants.items()}
    _report(f"armadillo binding weights of traced points ({len(points)} points, 300 nodes)",
            _timed({n: (lambda f=f: f(points, table)) for n, f in fns.items()}, repeats))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
