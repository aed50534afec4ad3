"""Cold command-line runs with the quick compiles and without (not a suite of
`python -m benchmarks`): the figures behind `reddeform_jax._app.compiler.use_quick_compiles`.

``python -m benchmarks.quick_compiles [RUNS] [--armadillo]``: ``reddeform deform`` on the
bunny (handles as in the `cli` suite) and ``reddeform demo``, each run in a fresh cache
folder, ``RUNS`` times each way (default 3), in turns so that a shared machine's load falls
on both alike. "off" is a user's own ``XLA_FLAGS=--xla_backend_optimization_level=2``,
which the command keeps: every program but the solve program then compiles at XLA's
default level, as before the quick compiles. ``--armadillo`` adds ``deform`` on the
armadillo (43k vertices), which is above `SMALL_MESH` and so runs the same way both times
unless the flag is forced (it is, there: the figure that set `SMALL_MESH`).
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    runs = int(next((a for a in argv if a.isdigit()), 3))

    from reddeform_jax._app.compiler import SMALL_MESH

    from . import _common as C
    from .suite_cli import REPO, _handles, _seconds

    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))  # fmt: skip
    env.pop("XLA_FLAGS", None)
    level = {"quick": "--xla_backend_optimization_level=0",
             "off": "--xla_backend_optimization_level=2"}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        commands = {"demo": (["-m", "reddeform_jax", "demo", "--out", str(tmp / "d"),
                              "--quiet"], {"quick": None, "off": level["off"]})}  # fmt: skip
        names = ["bunny.off"] + (["armadillo.obj"] if "--armadillo" in argv else [])
        for name in names:
            scene = C.mesh_scene(name)
            if scene is None:
                print(f"{name}: not under {C.MESH_DIR}, skipped")
                continue
            _handles(np.asarray(scene.vertices), tmp / f"{name}.json")
            args = ["-m", "reddeform_jax", "deform", str(C.MESH_DIR / name), "--handles",
                    str(tmp / f"{name}.json"), "--out", str(tmp / "o.obj"), "--quiet"]
            # Above `SMALL_MESH` the command adds nothing: force the level to compare.
            large = len(scene.vertices) > SMALL_MESH
            commands[f"deform {name}"] = (args, {"quick": level["quick"] if large else None,
                                                 "off": level["off"]})  # fmt: skip
        for command, (args, flags) in commands.items():
            times = {way: [] for way in flags}
            for i in range(runs):
                for way, flag in flags.items():
                    run_env = dict(env, REDDEFORM_CACHE_DIR=str(tmp / f"cache-{way}-{i}"))
                    if flag is not None:
                        run_env["XLA_FLAGS"] = flag
                    times[way].append(_seconds(args, run_env))
            q, o = np.median(times["quick"]), np.median(times["off"])
            print(f"{command}: cold, median of {runs}: off {o:.1f} s -> quick {q:.1f} s "
                  f"({q / o:.2f}x); off {np.round(times['off'], 1).tolist()}, quick "
                  f"{np.round(times['quick'], 1).tolist()}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
