"""The set-up's cost at small sizes (not a suite of `python -m benchmarks`): `rd.prepare`,
`PreparedSolve.solve` and a plain `rd.solve` (set-up included) on the scaling suite's box.

``python -m benchmarks.setup_cost [--untapered] [NODES ...]`` (default 250 500 1000) prints
per size the minimum and median over 7 calls of each, in turns. ``--untapered`` builds the
models with the untapered Gaussian on K = 8 nearest nodes (``weight=rd.Gaussian(cutoff=None),
k_support=8``), the default of checkouts older than the tapered supports (which ignore the
flag and use their default, the same model), so that two checkouts solve the same problem.
Every call pays its set-up: the set-up cache (`reddeform_jax.internal.SETUP_CACHE`) is
emptied before it, and so is the module-level clique cache of checkouts that had one. It
uses only the public calls, so it runs on other commits too: ``cd /tmp && PYTHONPATH=OTHER
python REPO/benchmarks/setup_cost.py`` measures the checkout OTHER; run the two in turn,
since this machine's speed moves between runs.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def _emptied():
    """A function that empties whatever set-up cache this checkout has."""
    try:
        from reddeform_jax.internal import SETUP_CACHE

        return lambda: SETUP_CACHE.clear("prepare")
    except ImportError:
        import importlib

        old = importlib.import_module("reddeform_jax._solve")  # before the set-up cache
        return lambda: getattr(old, "_CLIQUES", {}).clear()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    untapered = "--untapered" in argv
    argv = [a for a in argv if a != "--untapered"]
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import reddeform_jax as rd
    from benchmarks import _common as C

    empty = _emptied()
    weight = {}
    if untapered and hasattr(rd, "Gaussian"):  # older checkouts: their default is this one
        weight = dict(weight=rd.Gaussian(cutoff=None), k_support=8)
    for n in [int(a) for a in argv] or [250, 500, 1000]:
        pts = C.volume_points(max(20000, 3 * n))
        model = rd.ReducedModel.from_points(pts, num_nodes=n, seed=0, **weight)
        scene = C.make_scene(f"box {n}", pts, np.zeros((0, 3), np.int64))
        src, tg = jnp.asarray(scene.sources), jnp.asarray(scene.targets)
        init = rd.RigidTransforms.identity(n, src.dtype)

        def prepare():
            empty()
            return jax.block_until_ready(rd.prepare(model, src))

        def prepared_solve(prepared):
            return jax.block_until_ready(prepared.solve(tg, init))

        def solve():
            empty()
            return jax.block_until_ready(rd.solve(model, src, tg, init=init))

        prepared = prepare()  # every program compiled first
        prepared_solve(prepared)
        solve()
        times = {"prepare": [], "prepared.solve": [], "rd.solve": []}
        for _ in range(7):
            t = time.perf_counter()
            prepared = prepare()
            times["prepare"].append(time.perf_counter() - t)
            t = time.perf_counter()
            out = prepared_solve(prepared)
            times["prepared.solve"].append(time.perf_counter() - t)
            t = time.perf_counter()
            solve()
            times["rd.solve"].append(time.perf_counter() - t)
        parts = ", ".join(f"{k} {1e3 * min(v):.1f} / {1e3 * np.median(v):.1f} ms"
                          for k, v in times.items())  # fmt: skip
        print(
            f"{n} nodes, {len(src)} handles (min / median): {parts}; {int(out.num_steps)} steps",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
