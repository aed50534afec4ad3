"""What a per-step progress callback costs, by itself (not a suite of `python -m benchmarks`).

``python -m benchmarks.progress_cost``: the demo's bar, prepared once and solved
repeatedly in one process, without a callback, with one callable twice, then with two
fresh lambdas (each compiles the solve again: the callable is part of the program).

``python -m benchmarks.progress_cost --cli MESH``: the solve of ``reddeform deform MESH``
(its defaults; the handles of the suites' scenes, `_common.make_scene`: the lowest 5% held,
the highest 5% turned by 30 degrees) in fresh processes with the command line's
persistent compilation cache (``REDDEFORM_CACHE_DIR`` if set, else a temporary folder),
twice without a callback and twice with one. A program holding a host callback is never
written to that cache, so every run with a callback compiles its solve again.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


def in_process() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    import reddeform_jax as rd
    from reddeform_jax._app.demo import bar_scene

    scene = bar_scene()
    prepared = rd.prepare(scene.model, scene.mesh.vertices[scene.handle_indices])
    print(f"demo bar, {scene.model.num_nodes} nodes, prepared once")

    def timed(label, **kwargs):
        start = time.perf_counter()
        jax.block_until_ready(prepared.solve(scene.targets, **kwargs))
        print(f"  {label:32s} {time.perf_counter() - start:7.2f} s")

    timed("no callback (compiles)")
    timed("no callback, again")
    same = lambda *a: None  # noqa: E731
    timed("callable f (compiles)", progress=same)
    timed("callable f, again", progress=same)
    timed("a fresh lambda", progress=lambda *a: None)
    timed("another fresh lambda", progress=lambda *a: None)


def one_cli_solve(mesh: str, with_progress: bool) -> None:
    """The solve of ``reddeform deform`` in this process, with the CLI's JAX set-up."""
    from reddeform_jax import cli

    cli._configure_jax(no_cache=False)
    import reddeform_jax as rd
    from reddeform_jax._io.mesh import load_mesh

    from ._common import make_scene

    m = load_mesh(mesh)
    scene = make_scene(mesh, m.vertices, m.faces)
    rest = scene.vertices
    indices = np.concatenate([scene.base, scene.top])
    targets = scene.targets
    model = rd.ReducedModel.from_mesh(rest, faces=m.faces, num_nodes=min(200, len(rest)))
    calls = []
    progress = (lambda *a: calls.append(a)) if with_progress else None
    start = time.perf_counter()
    sol = rd.solve(model, rest[indices], targets, progress=progress)
    converged = bool(sol.converged)
    label = "with a callback   " if with_progress else "without a callback"
    print(f"  {label} solve {time.perf_counter() - start:6.2f} s, converged {converged}, "
          f"{len(calls)} calls")  # fmt: skip


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cli", metavar="MESH")
    p.add_argument("--child", choices=("plain", "progress"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        one_cli_solve(args.cli, args.child == "progress")
    elif args.cli:
        env = dict(os.environ)
        with tempfile.TemporaryDirectory() as folder:
            env.setdefault("REDDEFORM_CACHE_DIR", folder)
            print(f"{args.cli}: fresh processes, compilation cache {env['REDDEFORM_CACHE_DIR']}")
            for mode in ("plain", "plain", "progress", "progress"):
                subprocess.run([sys.executable, "-m", "benchmarks.progress_cost", "--cli",
                                args.cli, "--child", mode], env=env, check=True)  # fmt: skip
    else:
        in_process()


if __name__ == "__main__":
    main()
