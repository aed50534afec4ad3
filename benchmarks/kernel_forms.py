"""Two kernel forms of a fit's inner loops, before and after, in one process (not a suite
of `python -m benchmarks`).

``python -m benchmarks.kernel_forms [REPEATS]``: a warm `rd.fit` (as `suite_fit.rd_fit`:
Welsch, adaptive scale) of the fit suite's partial scan with outliers (150 nodes) and of 10k
scan points of the posed bunny (300 nodes), each program traced twice, with the forms the
library had before (kept here) and with its own:

- the product ``J z`` of a projected point term's rows `(L, K, m, 6)` (a fit's data term:
  ``m = 1``): before, over the rows transposed to `(L, m, K 6)`, which XLA's CPU backend
  materialised in a copy; now per residual row in their own layout, then one contiguous sum;
- the blend's tangent, per point each group of four of `(N, 12)` rows dotted with `(N, 4)`:
  before, a product with a `(12, 3)` matrix of ones, whose dot (YNNPACK is kept to dots)
  took its element-wise operands into a slow kernel; now a sum over a reshaped axis.

Both programs are compiled with the library's options and, for the partial scan, also with
XLA's defaults (a caller's own `jax.jit`), then timed in turns (``REPEATS`` each, default
7), so that a shared machine's load falls on both alike. Prints the medians, minima, their
ratio, the rounds and how far the two answers differ.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time

import numpy as np


@contextlib.contextmanager
def _forms_before():
    """The library's two forms swapped for those it had before, while tracing."""
    import jax.numpy as jnp

    from reddeform_jax._model import deform as D
    from reddeform_jax._terms import points as P

    mv, times = P.PointJacobian.mv, D._times

    def old_mv(self, x):
        if self.rows is None:
            return mv(self, x)
        rows = jnp.swapaxes(self.rows, 1, 2)  # (L, m, K, 6)
        num, m = rows.shape[:2]
        return jnp.sum(rows.reshape(num, m, -1) * x[self.nodes].reshape(num, 1, -1), axis=-1)

    def old_times(rows, factors):
        ones = np.kron(np.eye(3), np.ones((4, 1)))
        return (rows * jnp.tile(factors, 3)) @ jnp.asarray(ones, rows.dtype)

    P.PointJacobian.mv, D._times = old_mv, old_times
    try:
        yield
    finally:
        P.PointJacobian.mv, D._times = mv, times


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    import jax

    jax.config.update("jax_enable_x64", True)
    import reddeform_jax as rd
    from reddeform_jax._solvers import fit as F

    from . import _common as C, suite_fit as S

    repeats = int(argv[0]) if argv else 7
    scenes = S.make_scenes(C.Context(quick=False, smoke=False, repeats=1, device="cpu"))
    if not scenes:
        print(f"the meshes are not under {C.MESH_DIR}: nothing to measure")
        return 0
    s0 = scenes[0]
    pts, nrm = S.scan_surface(s0.truth, s0.faces, 10000, 0.0025 * s0.diagonal, seed=4)
    big = dataclasses.replace(s0, name=f"{s0.name.split(':')[0]}: 10k points",
                              target_points=pts, target_normals=nrm)  # fmt: skip
    ours = rd.compile_options() or None
    cases = [(scenes[1], S.FIT_NODES, ours, "library's options"),
             (scenes[1], S.FIT_NODES, None, "XLA's defaults"),
             (big, 300, ours, "library's options")]
    for scene, nodes, options, label in cases:
        model = rd.ReducedModel.from_points(scene.vertices, num_nodes=nodes, seed=0)
        params, support, spec, init = S.fit_arguments(model, scene)
        fit = F._fit_jit.__wrapped__  # the function itself: `_fit_jit` would reuse its trace
        programs = {}
        for name, forms in (("before", _forms_before), ("after", contextlib.nullcontext)):
            program = jax.jit(lambda p, s, i: fit(p, s, spec, i), compiler_options=options)
            with forms():
                out = jax.block_until_ready(program(params, support, init))  # traced here
            programs[name] = (program, out)
        times = {name: [] for name in programs}
        for _ in range(repeats):
            for name, (program, _) in programs.items():
                t = time.perf_counter()
                jax.block_until_ready(program(params, support, init).points)
                times[name].append(time.perf_counter() - t)
        (b, old), (a, new) = ((np.asarray(times[k]), programs[k][1]) for k in times)
        differ = float(np.max(np.abs(np.asarray(old.points) - np.asarray(new.points))))
        print(f"{scene.name} ({nodes} nodes, {len(scene.target_points)} points, {label}): "
              f"before median {1e3 * np.median(b):.1f} ms (min {1e3 * b.min():.1f}), after "
              f"median {1e3 * np.median(a):.1f} ms (min {1e3 * a.min():.1f}); after/before "
              f"median {np.median(a) / np.median(b):.2f}, min {a.min() / b.min():.2f}; rounds "
              f"{int(old.num_iterations)} / {int(new.num_iterations)}; points differ by "
              f"{differ / scene.diagonal:.1e} of the diagonal", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
