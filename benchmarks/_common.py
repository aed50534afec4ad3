"""Shared machinery: timing, machine info, scenes, quality metrics, result files.

Timing rule (every suite): one warm-up call (which also compiles), then ``repeats`` >= 5
calls, each ended with `jax.block_until_ready`; we report the median, min and max.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import json
import os
import platform
import statistics
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
MESH_DIR = REPO.parent / "shared" / "meshes"


# ---------------------------------------------------------------------------------------
# Run context
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass
class Context:
    """What a suite gets: the run's size (`quick`, `smoke`), repeats, and progress."""

    quick: bool = False
    smoke: bool = False
    repeats: int = 5
    device: str = "cpu"
    rows: tuple = ()  # substrings: suites with named rows run only the rows matching one
    advance: Callable[[str], None] = lambda text: None
    log: Callable[[str], None] = print

    def pick(self, full, quick, smoke=None):
        """The configuration for this run size."""
        if self.smoke:
            return quick if smoke is None else smoke
        return quick if self.quick else full


def timed(fn: Callable, repeats: int = 5, warmup: int = 1) -> dict:
    """Median/min/max wall time (s) of ``fn()`` over ``repeats`` calls after ``warmup``.

    ``fn`` must return JAX arrays (or pytrees of them): we block on them. Returns also the
    first call's time (``first_s``: with compilation when the warm-up compiled) and the
    last output."""
    import jax

    first = None
    out = None
    for _ in range(warmup):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        first = time.perf_counter() - t if first is None else first
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return {
        "median": statistics.median(times),
        "min": min(times),
        "max": max(times),
        "first": first,
        "n": len(times),
        "out": out,
    }


def without_setup_cache(fn: Callable) -> Callable:
    """``fn`` with `rd.prepare`'s set-up cache emptied of set-ups before each call: a timed
    `rd.solve` (or `rd.prepare`) then pays its set-up as a first solve with that model
    does, never a cache hit. The term counts per model shape, which depend on shapes
    only, stay cached."""
    from reddeform_jax.internal import SETUP_CACHE

    def call(*args, **kwargs):
        SETUP_CACHE.clear("prepare")
        return fn(*args, **kwargs)

    return call


def fmt_ratio(ratio: float, goal: float) -> str:
    """``ratio`` to 3 significant digits, or as many more (up to 6) as it takes not to
    print a ratio that misses ``goal`` as the goal itself (0.10002 is not "0.1"): for the
    targets' "measured" column."""
    for digits in range(3, 7):
        text = f"{ratio:.{digits}g}"
        if (float(text) == goal) == (ratio == goal):
            break
    return text


def fmt_t(seconds: float | None) -> str:
    if seconds is None or not np.isfinite(seconds):
        return "n/a"
    if seconds >= 1:
        return f"{seconds:.2f} s"
    if seconds >= 1e-3:
        return f"{seconds * 1e3:.1f} ms"
    return f"{seconds * 1e6:.0f} us"


def stats_row(prefix: str, t: dict) -> dict:
    """``{prefix}_median_s, _min_s, _max_s, _runs`` from a `timed` result."""
    return {
        f"{prefix}_median_s": t["median"],
        f"{prefix}_min_s": t["min"],
        f"{prefix}_max_s": t["max"],
        f"{prefix}_runs": t["n"],
    }


class PeakRSS:
    """Peak resident memory (bytes above the starting RSS) while the block runs: a thread
    samples ``psutil`` every 5 ms (falls back to ``resource``'s lifetime peak)."""

    def __enter__(self):
        try:
            import psutil

            self._proc = psutil.Process()
        except ImportError:  # pragma: no cover
            self._proc = None
        self.start = self._rss()
        self.peak = self.start
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _rss(self) -> int:
        if self._proc is not None:
            return self._proc.memory_info().rss
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    def _sample(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss())
            self._stop.wait(0.005)

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._rss())
        self.delta = self.peak - self.start
        return False


class CompileCounter:
    """Counts XLA backend compilations while the block runs (jax.monitoring events)."""

    _EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.count = 0
        self.seconds = 0.0
        self._active = False

    def _listener(self, event, duration, **kwargs):
        if self._active and event == self._EVENT:
            self.count += 1
            self.seconds += duration

    def __enter__(self):
        import jax

        if not getattr(CompileCounter, "_registered", False):
            jax.monitoring.register_event_duration_secs_listener(CompileCounter._dispatch)
            CompileCounter._registered = True
            CompileCounter._instances = []
        CompileCounter._instances.append(self)
        self._active = True
        return self

    @staticmethod
    def _dispatch(event, duration, **kwargs):
        for c in CompileCounter._instances:
            c._listener(event, duration, **kwargs)

    def __exit__(self, *exc):
        self._active = False
        CompileCounter._instances.remove(self)
        return False


# ---------------------------------------------------------------------------------------
# Machine info and result files
# ---------------------------------------------------------------------------------------


def machine_info() -> dict:
    import jax
    import jaxlib

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        cores = os.cpu_count()
    try:
        import psutil

        mem = psutil.virtual_memory().total
    except ImportError:  # pragma: no cover
        mem = None
    dev = jax.devices()[0]
    info = {
        "cpu_model": cpu,
        "cores": cores,
        "memory_bytes": mem,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "x64": bool(jax.config.jax_enable_x64),
        "load_average_1m_at_start": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }
    for mod in ("reddeform_jax", "igl", "scipy", "optimistix", "jaxopt", "numpy"):
        try:
            info[f"{mod}_version"] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - optional packages
            pass
    return info


def _clean(value):
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if np.isfinite(v) else None
    if hasattr(value, "shape") and getattr(value, "shape", None) == ():
        return _clean(np.asarray(value).item())
    return value


def target(name: str, goal: str, measured: str, met) -> dict:
    met = None if met is None else bool(met)
    return {"name": name, "target": goal, "measured": measured, "met": met}


def write_results(out: Path, suite: str, rows: list, targets: list, ctx: Context, info: dict,
                  notes: str = "") -> Path:
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "suite": suite,
        "machine": info,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "quick": bool(ctx.quick or ctx.smoke),
        "notes": notes,
        "rows": _clean(rows),
        "targets": _clean(targets),
    }
    path = out / f"{suite}.json"
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def markdown_table(rows: list, columns: list[str] | None = None) -> str:
    if not rows:
        return "(no rows)\n"
    if columns is None:
        columns = []
        for r in rows:
            columns += [k for k in r if k not in columns]
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        lines.append("| " + " | ".join(_cell(r.get(c)) for c in columns) + " |")
    return "\n".join(lines) + "\n"


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if v == 0:
            return "0"
        if abs(v) >= 1e4 or abs(v) < 1e-3:
            return f"{v:.3g}"
        return f"{v:.4g}"
    return str(v)


def targets_table(targets: list) -> str:
    rows = [
        {
            "target": t["name"],
            "goal": t["target"],
            "measured": t["measured"],
            "met": "n/a" if t["met"] is None else ("yes" if t["met"] else "**no**"),
        }
        for t in targets
    ]
    return markdown_table(rows, ["target", "goal", "measured", "met"])


# ---------------------------------------------------------------------------------------
# Scenes: meshes, handles
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass
class Scene:
    """A mesh with the benchmark's handle sets: fixed base, rotated + moved top."""

    name: str
    vertices: np.ndarray  # (N, 3) float64
    faces: np.ndarray  # (F, 3) int64
    base: np.ndarray  # indices held fixed
    top: np.ndarray  # indices moved
    targets: np.ndarray  # (len(base) + len(top), 3)
    angle_deg: float

    @property
    def handle_indices(self) -> np.ndarray:
        return np.concatenate([self.base, self.top])

    @property
    def sources(self) -> np.ndarray:
        return self.vertices[self.handle_indices]

    @functools.cached_property
    def extent(self) -> float:
        # Cached: `nudged` runs inside both sides' timed interactive loops, and this
        # reduction over the armadillo's vertices took 1.7 ms of each call.
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))

    def nudged(self, step: int, amount: float = 0.01) -> np.ndarray:
        """Targets with the top moved a little more (``amount`` of the diagonal per step,
        alternating directions): the interactive drag."""
        tg = self.targets.copy()
        direction = np.array([np.cos(step), 0.0, np.sin(step)])
        tg[len(self.base):] += amount * self.extent * direction
        return tg


def rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def make_scene(name: str, vertices, faces, fraction: float = 0.05, angle_deg: float = 30.0,
               shift: float = 0.1) -> Scene:
    """Fixed base = lowest ``fraction`` of the y extent; top = highest ``fraction``,
    rotated by ``angle_deg`` about the x axis through its centroid and moved by ``shift``
    of the y extent along +z."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    y = v[:, 1]
    lo, hi = float(y.min()), float(y.max())
    ext = hi - lo
    base = np.flatnonzero(y <= lo + fraction * ext)
    top = np.flatnonzero(y >= hi - fraction * ext)
    c = v[top].mean(axis=0)
    moved = (v[top] - c) @ rotation_x(np.deg2rad(angle_deg)).T + c + np.array([0, 0, shift * ext])
    return Scene(name, v, f, base, top, np.concatenate([v[base], moved]), angle_deg)


def bar_mesh(length: float = 4.0, width: float = 0.6, edge: float = 0.1):
    """A generated bar along y (the up axis): a subdivided box from trimesh."""
    import trimesh

    mesh = trimesh.creation.box(extents=(width, length, width)).subdivide_to_size(edge)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def bar_scene(edge: float = 0.1) -> Scene:
    v, f = bar_mesh(edge=edge)
    return make_scene(f"bar ({len(v)} v)", v, f)


def libigl_arap(scene: Scene) -> np.ndarray:
    """libigl's ARAP solution `(N, 3)` of a mesh scene: its handle vertices sent to their
    targets, from the rest pose (`igl.arap_precomputation` then one `igl.arap_solve`)."""
    import igl

    data = igl.ARAPData()
    igl.arap_precomputation(scene.vertices, scene.faces, 3,
                            scene.handle_indices.astype(np.int32), data)  # fmt: skip
    return igl.arap_solve(scene.targets, data, scene.vertices.copy())


def mesh_scene(filename: str) -> Scene | None:
    """A scene on ``../shared/meshes/filename``; None when the folder or file is absent."""
    path = MESH_DIR / filename
    if not path.is_file():
        return None
    from reddeform_jax._io.mesh import load_mesh

    m = load_mesh(path)
    return make_scene(filename, m.vertices, m.faces)


def volume_points(num: int, length: float = 8.0, seed: int = 0) -> np.ndarray:
    """``num`` points on a jittered grid filling a 1 x length x 1 box (y up)."""
    rng = np.random.default_rng(seed)
    per = (num / length) ** (1 / 3)
    nx, ny = max(2, int(round(per))), max(2, int(round(per * length)))
    nz = max(2, int(np.ceil(num / (nx * ny))))
    g = np.stack(np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, length, ny),
                             np.linspace(0, 1, nz), indexing="ij"), -1).reshape(-1, 3)
    g = g[:num] if len(g) >= num else g
    return g + rng.uniform(-1e-3, 1e-3, g.shape)


def bent_bar_scan(subdivisions: int, num_nodes: int, num_scan: int):
    """A 4 x 1 x 1 box subdivided `subdivisions` times, a model on `num_nodes` nodes, its
    vertices bent by a solve (the right end up by 0.5 along y: the model reaches it
    exactly) and `num_scan` points sampled on the bent surface with their face normals:
    ``(model, points (N, 3), truth (N, 3), scan (S, 3), normals (S, 3))``."""
    import trimesh

    import reddeform_jax as rd

    mesh = trimesh.creation.box(extents=[4.0, 1.0, 1.0])
    for _ in range(subdivisions):
        mesh = mesh.subdivide()
    pts = np.asarray(mesh.vertices)
    model = rd.ReducedModel.from_points(pts, num_nodes=num_nodes, seed=0)
    x = pts[:, 0]
    h = np.flatnonzero((x < -1.9) | (x > 1.9))
    goal = pts[h].copy()
    goal[x[h] > 1.9, 1] += 0.5
    truth = np.asarray(rd.deform(model, rd.solve(model, pts[h], goal).transforms, pts))
    bent = trimesh.Trimesh(truth, mesh.faces, process=False)
    scan, face = trimesh.sample.sample_surface(bent, num_scan, seed=0)
    return model, pts, truth, np.asarray(scan), np.asarray(bent.face_normals[face])


def with_noise_and_outliers(scan: np.ndarray, normals: np.ndarray, noise: float = 0.01,
                            every: int = 20, offset: float = 0.1, seed: int = 0) -> np.ndarray:
    """`scan` (S, 3) moved along its `normals` by Gaussian noise of deviation `noise`, and
    every `every`-th point by `offset` more: residuals on both sides of a robust kernel's
    scale."""
    off = noise * np.random.default_rng(seed).normal(size=(len(scan), 1))
    off[::every] += offset
    return np.asarray(scan) + off * normals


# ---------------------------------------------------------------------------------------
# Quality metrics (shared by both sides: numpy / scipy / igl.cotmatrix)
# ---------------------------------------------------------------------------------------


def _edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def arap_spokes_energy(rest: np.ndarray, deformed: np.ndarray, faces: np.ndarray) -> float:
    """The ARAP "spokes" energy (Sorkine & Alexa 2007) of ``deformed`` against ``rest``:

        E = sum_i sum_{j in N(i)} w_ij |(p'_i - p'_j) - R_i (p_i - p_j)|^2,

    with cotangent weights ``w_ij`` (``igl.cotmatrix``; half cotangent sums, clamped at 0
    so that the per-vertex fit is a proper Procrustes problem) and ``R_i`` the best
    rotation per vertex (SVD of its weighted edge covariance). Normalised by the sum of
    ``w_ij |p_i - p_j|^2`` so that it is dimensionless and comparable across meshes.
    The sum of `arap_spokes_energy_per_vertex`."""
    return float(np.sum(arap_spokes_energy_per_vertex(rest, deformed, faces)))


def arap_spokes_energy_per_vertex(rest: np.ndarray, deformed: np.ndarray,
                                  faces: np.ndarray) -> np.ndarray:
    """Vertex ``i``'s share of `arap_spokes_energy` (its spokes' terms, same
    normalisation), `(N,)`: where a deformation is not locally rigid."""
    rest = np.asarray(rest, np.float64)
    deformed = np.asarray(deformed, np.float64)
    e = _edges(faces)
    try:
        import igl

        L = igl.cotmatrix(rest, faces.astype(np.int64))
        w = np.asarray(L[e[:, 0], e[:, 1]]).reshape(-1)
    except ImportError:  # uniform weights without libigl
        w = np.ones(len(e))
    w = np.maximum(w, 0.0)
    i, j = np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]])
    ww = np.concatenate([w, w])
    d0 = rest[i] - rest[j]
    d1 = deformed[i] - deformed[j]
    n = len(rest)
    # Per-vertex covariance S_i = sum_j w_ij d0 d1^T; best R_i = V U^T (with reflection fix).
    outer = ww[:, None, None] * d0[:, :, None] * d1[:, None, :]
    s = np.zeros((n, 3, 3))
    np.add.at(s, i, outer)
    u, _, vt = np.linalg.svd(s)
    r = np.einsum("nji,nkj->nik", vt, u)  # V U^T
    det = np.linalg.det(r)
    fix = np.where(det < 0, -1.0, 1.0)
    vt[:, 2, :] *= fix[:, None]
    r = np.einsum("nji,nkj->nik", vt, u)
    res = d1 - np.einsum("nab,nb->na", r[i], d0)
    share = np.bincount(i, weights=ww * np.sum(res**2, axis=1), minlength=n)
    return share / np.sum(ww * np.sum(d0**2, axis=1))


def rms_edge_strain(rest: np.ndarray, deformed: np.ndarray, faces: np.ndarray) -> float:
    """RMS over mesh edges of ``|e'| / |e| - 1``."""
    e = _edges(faces)
    l0 = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    l1 = np.linalg.norm(deformed[e[:, 0]] - deformed[e[:, 1]], axis=1)
    ok = l0 > 0
    return float(np.sqrt(np.mean((l1[ok] / l0[ok] - 1.0) ** 2)))


# ---------------------------------------------------------------------------------------
# The reduced problem through a flat chart (for scipy and naive optimistix)
# ---------------------------------------------------------------------------------------


def reduced_problem(model, sources, targets, energy: str = "generalized"):
    """reddeform_jax's own `Problem` (normalised units) for ``model`` and handles, built
    as `rd.solve` builds it (same moments, binding, default constraint weight)."""
    import jax.numpy as jnp

    import reddeform_jax as rd
    from reddeform_jax._energy.energy import energy_moments
    from reddeform_jax._solvers.problem import Problem
    from reddeform_jax._terms.handles import Handles
    from reddeform_jax._weights.families import bind, nearest_nodes, support_size

    sources = jnp.asarray(sources)
    targets = jnp.asarray(targets)
    moments = energy_moments(model, kind=energy, method="analytic")
    k = support_size(model.family, model.k_support, model.num_nodes)
    idx = nearest_nodes(model.nodes, sources, k)
    binding = bind(model.family, model.nodes, model.sigma, sources, model.k_support, idx)
    weight = rd.default_constraint_weight(moments.mass.shape[0], sources.shape[0])
    handles = Handles(sources, targets, binding, jnp.asarray(weight, model.nodes.dtype))
    return Problem.build(model.nodes, moments, handles)


def flat_residual_fn(problem):
    """``y (6n,) -> residual vector`` through the chart about the identity pose."""
    import jax
    import jax.numpy as jnp

    import reddeform_jax as rd
    from reddeform_jax._solvers.problem import chart

    n = problem.nodes.shape[0]
    base = rd.RigidTransforms.identity(n, problem.nodes.dtype)

    def residual(y):
        res = problem.residuals(chart(base, y.reshape(n, 6)))
        return jnp.concatenate([r.reshape(-1) for r in jax.tree_util.tree_leaves(res)])

    return residual, base


def world_energy(problem, y) -> float:
    """The objective in world units (as `Solution.energy` reports it) at chart point y."""
    import numpy as np

    residual, _ = flat_residual_fn(problem)
    r = np.asarray(residual(y))
    return float(np.sum(r**2) * float(problem.scale) ** 2)


def jac_sparsity(problem):
    """Sparsity of d(residual)/dy from the pair and handle structure: pair rows (12 per
    term) touch nodes j and k; handle rows (3 per handle) touch the handle's K nodes."""
    import scipy.sparse

    n = problem.nodes.shape[0]
    j = np.asarray(problem.moments.j)
    k = np.asarray(problem.moments.k)
    hidx = np.asarray(problem.handles.indices)
    rows, cols = [], []
    t = len(j)
    col6 = np.arange(6)
    for nodes_of_term, nrows, offset in (
        (np.stack([j, k], 1), 12, 0),
        (hidx, 3, 12 * t),
    ):
        m, kk = nodes_of_term.shape
        r = offset + np.arange(m)[:, None] * nrows + np.arange(nrows)[None, :]  # (m, nrows)
        c = nodes_of_term[:, :, None] * 6 + col6  # (m, kk, 6)
        rr = np.broadcast_to(r[:, :, None], (m, nrows, kk * 6))
        cc = np.broadcast_to(c.reshape(m, 1, kk * 6), (m, nrows, kk * 6))
        rows.append(rr.reshape(-1))
        cols.append(cc.reshape(-1))
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    shape = (12 * t + 3 * hidx.shape[0], 6 * n)
    mat = scipy.sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=shape).tocsr()
    mat.data[:] = 1.0
    return mat
