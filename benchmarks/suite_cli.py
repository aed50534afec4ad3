"""The command line as users run it: whole ``reddeform`` processes, timed from outside.

Each command runs three times, each in a fresh cache folder (cold: the model is built, the
solve traced, every program compiled and stored), and then `repeats` times in the last of
those folders (repeated: the stored program is loaded and its compiled code read from
JAX's cache). Start-up is timed on its own: the interpreter and JAX (``python -c "import
jax"``), which every JAX program pays; the library loads its modules on first use, and a
repeated run needs few of them. A repeated run's own work is its time less that."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from . import _common as C

TITLE = "Command line: cold and repeated runs"
COLUMNS = ["command", "mesh", "vertices", "run", "time_median_s", "time_min_s", "time_max_s",
           "time_runs", "less_start_up_s"]
REPO = Path(__file__).resolve().parents[1]


def _seconds(args, env) -> float:
    t = time.perf_counter()
    done = subprocess.run([sys.executable, *args], env=env, cwd=REPO, capture_output=True,
                          text=True)  # fmt: skip
    took = time.perf_counter() - t
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} exited {done.returncode}: {done.stderr[-2000:]}")
    return took


def _stats(times) -> dict:
    return {"median": float(np.median(times)), "min": float(np.min(times)),
            "max": float(np.max(times)), "n": len(times)}  # fmt: skip


def _handles(vertices: np.ndarray, path: Path) -> None:
    """Both ends of the longest axis (5% each) as handles, one end raised by 10% of it."""
    axis = int(np.argmax(np.ptp(vertices, axis=0)))
    x = vertices[:, axis]
    low = np.flatnonzero(x < np.quantile(x, 0.05))
    high = np.flatnonzero(x > np.quantile(x, 0.95))
    lift = np.eye(4)
    lift[(axis + 1) % 3, 3] = 0.1 * np.ptp(x)
    path.write_text(json.dumps({"handles": [
        {"vertices": low.tolist(), "transform": np.eye(4).tolist()},
        {"vertices": high.tolist(), "transform": lift.tolist()},
    ]}))  # fmt: skip


def _sheared(scene, folder: Path) -> Path:
    """The scene's mesh sheared by 5% of its extent along its longest axis, as the scan
    `fit` registers the mesh to; returns its path."""
    import trimesh

    v = np.array(scene.vertices, dtype=np.float64)
    axis = int(np.argmax(np.ptp(v, axis=0)))
    v[:, (axis + 1) % 3] += 0.05 * (v[:, axis] - v[:, axis].mean())
    path = folder / "scan.obj"
    trimesh.Trimesh(v, scene.faces, process=False).export(path)
    return path


def _readme_bar(folder: Path) -> int:
    """The README's example from scratch: a 4 x 1 x 1 box subdivided to edges of 0.2, the
    left end cap held and the right one lifted by 1; returns its number of vertices."""
    import trimesh

    bar = trimesh.creation.box(extents=(4, 1, 1)).subdivide_to_size(0.2)
    bar.export(folder / "bar.obj")
    x = np.asarray(bar.vertices)[:, 0]
    lift = np.eye(4)
    lift[2, 3] = 1.0
    (folder / "bar_handles.json").write_text(json.dumps({"handles": [
        {"vertices": np.flatnonzero(x < -1.99).tolist(), "transform": np.eye(4).tolist()},
        {"vertices": np.flatnonzero(x > 1.99).tolist(), "transform": lift.tolist()},
    ]}))  # fmt: skip
    return len(x)


def run(ctx: C.Context):
    scene = C.mesh_scene("bunny.off") if not ctx.quick else None
    if scene is None:
        scene = C.bar_scene(edge=ctx.pick(0.1, 0.25, 0.5))
    from reddeform_jax._app.demo import bar_scene

    demo_vertices = len(bar_scene().mesh.vertices)
    repeats = ctx.repeats
    rows, targets = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        mesh = tmp / "mesh.obj"
        import trimesh

        trimesh.Trimesh(scene.vertices, scene.faces, process=False).export(mesh)
        _handles(np.asarray(scene.vertices), tmp / "handles.json")
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))  # fmt: skip
        env.pop("XLA_FLAGS", None)  # as a user runs it
        ctx.advance("start-up")
        start_up = _stats([_seconds(["-c", "import jax"], env)
                           for _ in range(repeats)])  # fmt: skip
        rows.append({"command": "python -c 'import jax'", "mesh": "",
                     "vertices": 0, "run": "start-up", **C.stats_row("time", start_up),
                     "less_start_up_s": 0.0})  # fmt: skip
        bar_vertices = _readme_bar(tmp)
        # name -> (mesh, vertices, arguments)
        commands = {
            "deform": (scene.name, len(scene.vertices), [
                "-m", "reddeform_jax", "deform", str(mesh), "--handles",
                str(tmp / "handles.json"), "--out", str(tmp / "out.obj"), "--quiet"]),
            "deform --png": ("the README's bar", bar_vertices, [
                "-m", "reddeform_jax", "deform", str(tmp / "bar.obj"), "--handles",
                str(tmp / "bar_handles.json"), "--out", str(tmp / "bar_lifted.obj"),
                "--png", str(tmp / "bar_lifted.png"), "--quiet"]),
            "demo": ("the demo's bar", demo_vertices, [
                "-m", "reddeform_jax", "demo", "--out", str(tmp / "demo"), "--quiet"]),
            "fit": (scene.name, len(scene.vertices), [
                "-m", "reddeform_jax", "fit", str(mesh), str(_sheared(scene, tmp)), "--out",
                str(tmp / "fitted.obj"), "--quiet"]),
        }  # fmt: skip
        cold_runs = ctx.pick(3, 1)
        for i, (name, (label, size, args)) in enumerate(commands.items()):
            ctx.advance(f"{name} cold")
            times = []
            for j in range(cold_runs):  # each in a fresh cache folder; the last one is kept
                run_env = dict(env, REDDEFORM_CACHE_DIR=str(tmp / f"cache-{i}-{j}"))
                times.append(_seconds(args, run_env))
            cold = _stats(times)
            ctx.advance(f"{name} repeated")
            again = _stats([_seconds(args, run_env) for _ in range(repeats)])
            for kind, t in (("cold", cold), ("repeated", again)):
                rows.append({"command": f"reddeform {name}", "mesh": label, "vertices": size,
                             "run": kind, **C.stats_row("time", t),
                             "less_start_up_s": t["median"] - start_up["median"]})  # fmt: skip
            if name != "fit":  # timed, with no target of its own
                targets.append(C.target(
                    f"reddeform {name} ({label}), cold", "<= 10 s",
                    f"{cold['median']:.1f} s", cold["median"] <= 10.0))  # fmt: skip
                targets.append(C.target(
                    f"reddeform {name} ({label}), repeated", "<= ~3 s plus start-up",
                    f"{again['median']:.1f} s, of which start-up {start_up['median']:.1f} s",
                    again["median"] - start_up["median"] <= 3.0))  # fmt: skip
            ctx.log(f"  {name}: cold {cold['median']:.1f} s, repeated {again['median']:.1f} s "
                    f"(start-up {start_up['median']:.1f} s)")
    notes = (f"`deform`: mesh {scene.name}, handles at both ends of its longest axis (5% "
             "each), one raised by 10% of the length. `deform --png`: the README's example "
             "from scratch, its picture included. `fit`: the mesh registered to itself "
             "sheared by 5% of its length (no target of its own). A command's cold runs are "
             "each the first in a fresh cache folder; its repeated runs reuse the last of "
             "them. Times are whole processes, as a shell sees them.")
    return rows, targets, notes
