"""Fitting a mesh to a scan: scenes with a known answer, and trimesh's non-rigid ICP.

Every scene starts from a shared mesh (the bunny; the decimated knight in smoke runs),
poses it by libigl ARAP (a fixed base, a rotated and moved top; `igl.arap_solve` run to
convergence), and scans the posed surface: points sampled uniformly by area with Gaussian
noise, each with its triangle's normal. The posed vertices are the truth. Scenes:

- ``pose + noise``: the whole surface, the pose of the libigl suite (30 degrees).
- ``partial + outliers``: the same pose, only the side facing a viewer (points whose
  normal faces the view direction; self-occlusion is ignored), plus uniform outliers in
  the posed box.
- ``large motion + landmarks``: a 90-degree pose of the top fifth, the whole surface, and
  landmarks: vertices picked by farthest-point sampling with their true positions.

A throughput row follows: the first scene's pose scanned afresh with 10k points, fitted
as ``rd.fit`` is here but on a 300-node model built once, its warm time against 100 ms.

Methods take a `FitScene` and return the fitted source vertices `(V, 3)`: `METHODS` maps
a row's name to that callable, so another method is one function and one entry; every
method that is not a baseline gets the issue's targets against `nricp_sumner`. The
baselines are `trimesh.registration.nricp_sumner` and `nricp_amberg` with trimesh's
default schedules (``use_faces=False``: the target is a point cloud). Metric: the mean
(and max) distance of the fitted vertices to the truth, in percent of the rest mesh's
bounding-box diagonal. Each method is timed on its first call (``first_s``, with any
compilation) and then in interleaved rounds (every method once per round) within a time
budget.

Run alone with ``python -m benchmarks.suite_fit [--quick|--smoke] [--out DIR]``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable

import numpy as np

from . import _common as C

TITLE = "Fitting to scans: scenes with a known answer, trimesh's non-rigid ICP"
COLUMNS = [
    "scene", "method", "vertices", "target_points", "outliers", "landmarks", "first_s",
    "time_median_s", "time_min_s", "time_max_s", "time_runs", "mean_error_pct",
    "max_error_pct", "error_ratio_vs_sumner", "time_ratio_vs_sumner",
]

#: The row every other is compared against, and the untimed reference row.
SUMNER = "trimesh nricp_sumner"
REST = "rest pose (unfitted)"
# Seconds of timed rounds per scene after the first calls (a round calls every method once).
TIME_BUDGET_S = 90.0


@dataclasses.dataclass(frozen=True)
class FitScene:
    """A fitting problem with its answer.

    ``vertices`` `(V, 3)` and ``faces`` `(F, 3)`: the source mesh at rest. ``truth``
    `(V, 3)`: the posed vertices. ``target_points`` / ``target_normals`` `(M, 3)`: the
    scan (unit normals; outliers get random ones). ``landmarks`` `(L,)` vertex indices and
    ``landmark_targets`` `(L, 3)`, or None. ``outliers``: how many of the scan's points
    are outliers (the last ones). ``diagonal``: the rest mesh's bounding-box diagonal.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    truth: np.ndarray
    target_points: np.ndarray
    target_normals: np.ndarray
    landmarks: np.ndarray | None = None
    landmark_targets: np.ndarray | None = None
    outliers: int = 0

    @property
    def diagonal(self) -> float:
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))


def vertex_error_pct(scene: FitScene, fitted) -> tuple[float, float]:
    """Mean and max ``|fitted - truth|`` over the vertices, in % of the diagonal."""
    fitted = np.asarray(fitted, np.float64)
    if fitted.shape != scene.truth.shape:
        raise ValueError(f"a method returned {fitted.shape}, expected {scene.truth.shape}")
    d = np.linalg.norm(fitted - scene.truth, axis=1)
    return 100 * float(d.mean()) / scene.diagonal, 100 * float(d.max()) / scene.diagonal


# ---------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------


def arap_pose(vertices, faces, fraction: float, angle_deg: float, shift: float) -> np.ndarray:
    """The mesh posed by libigl ARAP: base and top handles of `_common.make_scene`
    (``fraction`` of the y extent each; the top rotated by ``angle_deg`` about x and moved
    ``shift`` of the extent along z), 100 iterations."""
    import igl

    s = C.make_scene("pose", vertices, faces, fraction=fraction, angle_deg=angle_deg,
                     shift=shift)
    data = igl.ARAPData()
    data.max_iter = 100
    igl.arap_precomputation(s.vertices, s.faces, 3, s.handle_indices.astype(np.int64), data)
    return np.asarray(igl.arap_solve(s.targets, data, s.vertices.copy()), np.float64)


def scan_surface(vertices, faces, num: int, noise: float, seed: int):
    """``num`` points on the mesh, uniform by area, plus isotropic Gaussian noise of
    standard deviation ``noise``; with each point's (noise-free) face normal."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    points, face = trimesh.sample.sample_surface(mesh, num, seed=seed)
    rng = np.random.default_rng(seed)
    points = points + rng.normal(0.0, noise, points.shape)
    return np.asarray(points, np.float64), np.asarray(mesh.face_normals[face], np.float64)


def farthest_points(points, num: int) -> np.ndarray:
    """``num`` indices by greedy farthest-point sampling from index 0."""
    chosen = [0]
    d = np.linalg.norm(points - points[0], axis=1)
    for _ in range(num - 1):
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.asarray(chosen, np.int64)


def make_scenes(ctx: C.Context) -> list[FitScene]:
    """The three scenes on the bunny (the knight in smoke runs); [] without the mesh."""
    from reddeform_jax._io.mesh import load_mesh

    name = "decimated-knight.off" if ctx.smoke else "bunny.off"
    path = C.MESH_DIR / name
    if not path.is_file():
        return []
    mesh = load_mesh(path)
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    num = ctx.pick(8000, 2000, 500)
    diagonal = float(np.linalg.norm(v.max(0) - v.min(0)))
    noise = 0.0025 * diagonal
    label = name.split(".")[0]
    scenes = []

    pose = arap_pose(v, f, 0.05, 30.0, 0.1)
    pts, nrm = scan_surface(pose, f, num, noise, seed=0)
    scenes.append(FitScene(f"{label}: pose + noise", v, f, pose, pts, nrm))

    # One side only: sample twice as many, keep those facing the viewer (about half).
    view = np.array([0.0, 0.0, 1.0])
    pts, nrm = scan_surface(pose, f, 2 * num, noise, seed=1)
    keep = nrm @ view > 0
    pts, nrm = pts[keep], nrm[keep]
    rng = np.random.default_rng(2)
    lo, hi = pose.min(0), pose.max(0)
    pad = 0.1 * (hi - lo)
    n_out = len(pts) // 10
    out_pts = rng.uniform(lo - pad, hi + pad, (n_out, 3))
    out_nrm = rng.normal(size=(n_out, 3))
    out_nrm /= np.linalg.norm(out_nrm, axis=1, keepdims=True)
    scenes.append(FitScene(f"{label}: partial + outliers", v, f, pose,
                           np.concatenate([pts, out_pts]), np.concatenate([nrm, out_nrm]),
                           outliers=n_out))

    big = arap_pose(v, f, 0.2, 90.0, 0.3)
    pts, nrm = scan_surface(big, f, num, noise, seed=3)
    marks = farthest_points(v, ctx.pick(12, 12, 6))
    scenes.append(FitScene(f"{label}: large motion + landmarks", v, f, big, pts, nrm,
                           landmarks=marks, landmark_targets=big[marks]))
    return scenes


# ---------------------------------------------------------------------------------------
# Methods: FitScene -> fitted vertices (V, 3)
# ---------------------------------------------------------------------------------------


def _trimesh_kwargs(scene: FitScene) -> dict:
    kw = {"use_faces": False}  # the target is a cloud (trimesh 4.x fails on a PointCloud
    # with use_faces=True: it asks the cloud for its faces)
    if scene.landmarks is not None:
        kw.update(source_landmarks=scene.landmarks, target_positions=scene.landmark_targets)
    return kw


def nricp_sumner(scene: FitScene) -> np.ndarray:
    """trimesh's Sumner & Popovic (2004) non-rigid ICP, default schedule."""
    import trimesh
    from trimesh.registration import nricp_sumner as fit

    source = trimesh.Trimesh(scene.vertices, scene.faces, process=False)
    return fit(source, trimesh.PointCloud(scene.target_points), **_trimesh_kwargs(scene))


def nricp_amberg(scene: FitScene) -> np.ndarray:
    """trimesh's Amberg et al. (2007) optimal-step non-rigid ICP, default schedule."""
    import trimesh
    from trimesh.registration import nricp_amberg as fit

    source = trimesh.Trimesh(scene.vertices, scene.faces, process=False)
    return fit(source, trimesh.PointCloud(scene.target_points), **_trimesh_kwargs(scene))


#: Nodes of `rd_fit`'s model.
FIT_NODES = 150


def rd_fit(scene: FitScene) -> np.ndarray:
    """`reddeform_jax.fit` with its defaults but a robust kernel (Welsch, adaptive scale):
    a model of `FIT_NODES` nodes built on the rest vertices (inside the timing), the
    rest mesh's vertex normals as source normals, the scan's normals, the landmarks."""
    import reddeform_jax as rd

    return fit_with(rd.ReducedModel.from_points(scene.vertices, num_nodes=FIT_NODES, seed=0),
                    scene)


def fit_with(model, scene: FitScene) -> np.ndarray:
    """`rd_fit`'s call of `reddeform_jax.fit` on a given ``model`` of the rest vertices."""
    return np.asarray(_fit(model, scene).points)


def _fit(model, scene: FitScene):
    import reddeform_jax as rd
    from reddeform_jax._io.scan import face_normals_at_vertices

    landmarks = None
    if scene.landmarks is not None:
        landmarks = (scene.landmarks, scene.landmark_targets)
    return rd.fit(
        model, scene.vertices, scene.target_points, target_normals=scene.target_normals,
        source_normals=face_normals_at_vertices(scene.vertices, scene.faces),
        robust="welsch", landmarks=landmarks,
    )  # fmt: skip


def fit_arguments(model, scene: FitScene) -> tuple:
    """What `fit_with` hands the fit's compiled program, unrun: ``(params, support, spec,
    init)`` for ``reddeform_jax._solvers.fit._fit_jit``, whose ``__wrapped__`` traces anew
    (the benchmarks that time variants of that program)."""
    from reddeform_jax._solvers import fit as F

    captured = {}
    compiled = F._fit_jit
    F._fit_jit = lambda *a: captured.update(args=a)
    try:
        _fit(model, scene)  # returns what the stand-in does: nothing
    finally:
        F._fit_jit = compiled
    return captured["args"]


#: name -> callable(scene) -> fitted vertices; the rows of the suite, in order.
METHODS: dict[str, Callable[[FitScene], np.ndarray]] = {
    SUMNER: nricp_sumner,
    "trimesh nricp_amberg": nricp_amberg,
    "rd.fit": rd_fit,
}
#: Methods that are references, not candidates for the targets.
BASELINES = frozenset({SUMNER, "trimesh nricp_amberg"})

#: The throughput row: the first scene's pose scanned with this many points, fitted by
#: `fit_with` on a model of this many nodes built once, and the goal for a warm fit (s).
THROUGHPUT_POINTS, THROUGHPUT_NODES, THROUGHPUT_GOAL_S = 10_000, 300, 0.1


# ---------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------


def _timed_interleaved(ctx, scene, methods: dict, repeats: int, budget_s: float) -> dict:
    """Time every method on ``scene``: first calls in order (``first``, with any
    compilation), then up to ``repeats`` rounds of one call of each method in turn, as many
    as fit in ``budget_s``, so that swings of a shared machine's load fall on every method
    alike. Outputs become numpy arrays inside the timing (which also waits for JAX).
    Returns name -> {"first", "n", "out"[, "median", "min", "max"]}."""

    def call(name):
        t = time.perf_counter()
        out = np.asarray(methods[name](scene))
        return time.perf_counter() - t, out

    stats, times = {}, {name: [] for name in methods}
    for name in methods:
        ctx.advance(f"{scene.name}: {name}")
        first, out = call(name)
        stats[name] = {"first": first, "out": out}
    # At least one timed round when any is asked for, then more while the budget lasts,
    # judged by the warm rounds: the first calls compile (rd.fit's take half a minute).
    start = time.perf_counter()
    for done in range(repeats):
        if done and time.perf_counter() - start >= budget_s * done / (done + 1):
            break  # another round like the last ones would overrun the budget
        for name in methods:
            ctx.advance(f"{scene.name}: {name} (timed round)")
            elapsed, stats[name]["out"] = call(name)
            times[name].append(elapsed)
    for name, st in stats.items():
        st["n"] = len(times[name])
        if times[name]:
            st.update(median=float(np.median(times[name])), min=min(times[name]),
                      max=max(times[name]))
    return stats


def run(ctx: C.Context, methods: dict | None = None):
    methods = METHODS if methods is None else methods
    try:
        import igl  # noqa: F401 - the scenes are posed by libigl ARAP
    except ImportError:
        return [], [C.target("libigl present", "import igl", "libigl not installed", None)], (
            "libigl is not installed (pip install -e '.[bench]'): suite skipped.")
    scenes = make_scenes(ctx)
    if not scenes:
        ctx.log(f"fit suite: the meshes are not under {C.MESH_DIR}: skipped")
        return [], [], f"The shared meshes were not found under {C.MESH_DIR}: suite skipped."
    repeats = ctx.pick(3, 1, 0)
    rows, targets = [], []
    for scene in scenes:
        base = {"scene": scene.name, "vertices": len(scene.vertices),
                "target_points": len(scene.target_points), "outliers": scene.outliers,
                "landmarks": 0 if scene.landmarks is None else len(scene.landmarks)}
        mean, worst = vertex_error_pct(scene, scene.vertices)
        rows.append({**base, "method": REST, "mean_error_pct": mean, "max_error_pct": worst})
        by_name = {}
        timings = _timed_interleaved(ctx, scene, methods, repeats, TIME_BUDGET_S)
        for name, t in timings.items():
            mean, worst = vertex_error_pct(scene, t["out"])
            row = {**base, "method": name, "first_s": t["first"], "mean_error_pct": mean,
                   "max_error_pct": worst}
            if t["n"]:
                row.update(**C.stats_row("time", t))
            by_name[name] = row
            rows.append(row)
        ref = by_name.get(SUMNER)
        for name, row in by_name.items():
            if ref is not None:
                row["error_ratio_vs_sumner"] = row["mean_error_pct"] / ref["mean_error_pct"]
                row["time_ratio_vs_sumner"] = _time(row) / _time(ref)
            if name in BASELINES or ref is None:
                continue
            targets.append(C.target(
                f"{scene.name}: {name} error", "<= 0.5 x nricp_sumner's mean vertex error",
                f"{C.fmt_ratio(row['error_ratio_vs_sumner'], 0.5)} x "
                f"({row['mean_error_pct']:.3g}% vs {ref['mean_error_pct']:.3g}% of the diagonal)",
                row["error_ratio_vs_sumner"] <= 0.5))
            targets.append(C.target(
                f"{scene.name}: {name} time", "<= 0.1 x nricp_sumner's time",
                f"{C.fmt_ratio(row['time_ratio_vs_sumner'], 0.1)} x ({C.fmt_t(_time(row))} vs "
                f"{C.fmt_t(_time(ref))})", row["time_ratio_vs_sumner"] <= 0.1))
    if methods.get("rd.fit") is rd_fit:  # the row fits with rd_fit's settings
        row = _throughput(ctx, scenes[0])
        rows.append(row)
        targets.append(C.target(
            f"{row['scene']}: warm rd.fit", f"<= {THROUGHPUT_GOAL_S * 1e3:g} ms per fit",
            f"{C.fmt_t(row['time_median_s'])} (first call {C.fmt_t(row['first_s'])})",
            row["time_median_s"] <= THROUGHPUT_GOAL_S))
    if all(name in BASELINES for name in methods):
        targets.append(C.target(
            "every scene: a fit against nricp_sumner",
            "<= 0.5 x its mean vertex error in <= 0.1 x its time",
            "not measured: no candidate method in the suite yet (only the baselines)", None))
    notes = (
        "Scenes: the rest mesh posed by libigl ARAP (100 iterations; base and top "
        "handles as in the libigl suite: 5% slices, 30 degrees and 0.1 of the extent; the "
        "large motion 20% slices, 90 degrees, 0.3), scanned by area-uniform samples with "
        "Gaussian noise of 0.25% of the diagonal; the partial scan keeps the samples "
        "whose face normal has a positive z (self-occlusion ignored) and adds 10% uniform "
        "outliers in the posed box padded by 10%; the landmarks are farthest-point samples "
        "of the rest vertices at their true positions. The truth is the posed mesh. "
        "Errors: mean and max vertex distance to the truth in % of the rest mesh's "
        "bounding-box diagonal. trimesh's nricp_sumner and nricp_amberg run with their "
        "default schedules and distance_threshold (0.1, absolute), use_faces=False "
        "(point-cloud target), and the scene's landmarks where it has them. Timing: "
        "first_s is the first call; time_* are up to "
        f"{repeats} further rounds, each calling every method once in turn (interleaved, "
        f"so that the shared machine's load falls on all alike), as many as fit in "
        f"{TIME_BUDGET_S:.0f} s per scene (time_runs says how many). The ratios use "
        "time_median_s where measured, else first_s. The throughput row scans the first "
        "scene's pose afresh and fits it with rd.fit's settings above on a model built "
        "once, outside the timing; its time_* are warm calls after the first.")
    return rows, targets, notes


def _throughput(ctx: C.Context, scene: FitScene) -> dict:
    """The throughput row: ``scene``'s pose scanned afresh with `THROUGHPUT_POINTS` points,
    fitted on a model of `THROUGHPUT_NODES` nodes built outside the timing; the first
    call (with compilation), then warm calls."""
    import reddeform_jax as rd

    # A smoke run takes the scene's own sizes, whose fit is compiled already.
    num = ctx.pick(THROUGHPUT_POINTS, THROUGHPUT_POINTS, len(scene.target_points))
    nodes = ctx.pick(THROUGHPUT_NODES, THROUGHPUT_NODES, FIT_NODES)
    pts, nrm = scan_surface(scene.truth, scene.faces, num, 0.0025 * scene.diagonal, seed=4)
    big = dataclasses.replace(scene, name=f"{scene.name.split(':')[0]}: {num} points, "
                              f"{nodes} nodes", target_points=pts, target_normals=nrm)
    model = rd.ReducedModel.from_points(scene.vertices, num_nodes=nodes, seed=0)
    timings = _timed_interleaved(ctx, big, {"rd.fit": lambda s: fit_with(model, s)},
                                 ctx.pick(7, 3, 1), TIME_BUDGET_S)["rd.fit"]
    mean, worst = vertex_error_pct(big, timings["out"])
    row = {"scene": big.name, "method": "rd.fit, model built once", "vertices":
           len(big.vertices), "target_points": num, "outliers": 0, "landmarks": 0,
           "first_s": timings["first"], "mean_error_pct": mean, "max_error_pct": worst}
    return {**row, **C.stats_row("time", timings)}


def _time(row: dict) -> float:
    return row.get("time_median_s", row["first_s"])


def main(argv=None) -> int:
    """``python -m benchmarks.suite_fit [options of python -m benchmarks run]``: this suite
    alone, through the benchmarks' runner."""
    from . import __main__ as runner

    return runner.main(["run", "--suite", "fit", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
