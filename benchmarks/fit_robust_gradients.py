"""The gradient of a robust fit against central differences of the whole fit (not a suite
of `python -m benchmarks`).

``python benchmarks/fit_robust_gradients.py [KERNEL ...]`` (default: huber welsch tukey),
with ``PYTHONPATH`` naming the checkout whose ``reddeform_jax`` is measured (run as a file,
not with ``-m``, so that another checkout's package can be measured with this script).
The scene is the tests' noisy bar: a 4 x 1 x 1 box subdivided twice, 16 nodes, bent by a
solve; 600 scan points with noise of 0.01 along their normals and every 20th point 0.1 off
the surface; the kernel's scale given, 0.03. For each kernel and each of the targets, their
normals and the node widths: the derivative of ``sum(w * fitted points)`` along a random
direction, reverse mode against central differences (step 1e-5), and their relative error.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import reddeform_jax as rd

    kernels = argv or ["huber", "welsch", "tukey"]
    # Run as a file, this folder is first on the path: the scene comes from this
    # checkout's benchmarks, the package from PYTHONPATH's.
    from _common import bent_bar_scan, with_noise_and_outliers

    model, pts, _, scan, normals = bent_bar_scan(2, 16, 600)
    scan = with_noise_and_outliers(scan, normals)
    rng = np.random.default_rng(0)
    w = jnp.asarray(rng.normal(size=pts.shape))
    for kernel in kernels:
        kw = {"max_angle": None, "max_distance": 10.0, "robust": kernel, "robust_scale": 0.03}

        def fitted(tp, tn, sigma, kw=kw):
            m = eqx.tree_at(lambda m: m.sigma, model, sigma)
            return rd.fit(m, pts, tp, target_normals=tn, **kw)

        args = (jnp.asarray(scan), jnp.asarray(normals), model.sigma)
        result = fitted(*args)
        t = time.perf_counter()
        grads = jax.grad(lambda *a: jnp.sum(w * fitted(*a).points), argnums=(0, 1, 2))(*args)
        first = time.perf_counter() - t
        print(f"{kernel}: result {int(result.result)}, {int(result.num_iterations)} rounds, "
              f"first gradient {first:.1f} s")  # fmt: skip
        eps = 1e-5
        for i, name in enumerate(["targets", "normals", "sigma"]):
            d = jnp.asarray(np.random.default_rng(10 + i).normal(size=args[i].shape))
            up, dn = (fitted(*[a + s * eps * d if j == i else a for j, a in enumerate(args)])
                      for s in (1, -1))  # fmt: skip
            same = bool(jnp.all(up.partners == dn.partners))
            fd = float(jnp.sum(w * (up.points - dn.points))) / (2 * eps)
            g = float(jnp.sum(grads[i] * d))
            print(f"  d/d {name}: reverse {g:.7e}, central differences {fd:.7e}, relative "
                  f"error {abs(g - fd) / abs(fd):.2e} (same pairs: {same})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
