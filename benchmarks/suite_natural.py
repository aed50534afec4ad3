"""`deform`, `energy` and `solve` called the ways users write them (inside `jax.jit`
closing over the model and points, with points or model as traced arguments, under
`jax.vmap`, through `jax.value_and_grad`), each against the tuned call: a pre-computed
binding (``rd.deform(model, T, points, binding=b)``), for `energy` the jit closing over the
model, for `solve` ``rd.prepare`` once and ``prepared.solve`` per update.

Rows are `ROWS`, a list of ``(name, setup)``: ``setup(fixture)`` returns a `Case` (what to
call, the tuned counterpart it is measured against, and how to compare their outputs). To
add a row, append an entry.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from . import _common as C

TITLE = "Natural calls: deform, energy and solve as users write them, against the tuned call"
COLUMNS = ["call", "time_median_s", "time_min_s", "time_max_s", "time_runs", "tuned",
           "tuned_median_s", "ratio_vs_tuned", "compile_s", "max_diff", "steps"]
MESH = "armadillo.obj"
NUM_NODES = 300
BATCH = 16
SOLVE_BATCH = 8  # target sets of the vmapped solves
NUDGES = 4  # target sets the solve rows cycle through (the interactive drag's updates)


@dataclasses.dataclass
class Fixture:
    """What every row may use: a model on a mesh and transforms for it."""

    model: object  # rd.ReducedModel
    points: np.ndarray  # (N, 3) float64, the mesh vertices
    points_jax: object  # the same as a jax Array
    transforms: object  # rd.RigidTransforms for the model's nodes
    batch: object  # BATCH transform sets, stacked along a leading axis
    binding: object  # model.bind(points), the tuned call's binding
    diag: float  # bounding-box diagonal of the points
    sources: np.ndarray  # (L, 3) the scene's handle points
    nudges: list  # NUDGES target sets (jax Arrays) near the scene's targets
    start: object  # rd.RigidTransforms, the converged solve of the scene's targets


@dataclasses.dataclass
class Case:
    """``call()`` and ``tuned()`` return comparable pytrees; ``tuned_name`` names the tuned
    call (``tuned`` None: the row has no tuned counterpart, only its time). ``scale``:
    what a difference is relative to (``"diag"``: the points' diagonal; ``"max"``: the
    largest entry of the tuned output)."""

    call: Callable
    tuned: Callable | None
    tuned_name: str
    scale: str = "diag"
    repeats: int | None = None  # fewer timed calls than the suite's (slow rows)
    steps: Callable | None = None  # Newton steps of the call and of its tuned call (solves)


def _loss(out):
    import jax.numpy as jnp

    return jnp.sum(jnp.sin(3.0 * out))


# ---------------------------------------------------------------------------------------
# deform
# ---------------------------------------------------------------------------------------


def _tuned_deform(f: Fixture) -> Callable:
    import jax

    import reddeform_jax as rd

    fn = jax.jit(lambda T: rd.deform(f.model, T, f.points, binding=f.binding))
    return lambda: fn(f.transforms)


def _deform_closed_numpy(f: Fixture) -> Case:
    import jax

    import reddeform_jax as rd

    fn = jax.jit(lambda T: rd.deform(f.model, T, f.points))
    return Case(lambda: fn(f.transforms), _tuned_deform(f), "deform, binding given")


def _deform_closed_jax(f: Fixture) -> Case:
    import jax

    import reddeform_jax as rd

    fn = jax.jit(lambda T: rd.deform(f.model, T, f.points_jax))
    return Case(lambda: fn(f.transforms), _tuned_deform(f), "deform, binding given")


def _deform_points_traced(f: Fixture) -> Case:
    import jax

    import reddeform_jax as rd

    fn = jax.jit(lambda T, x: rd.deform(f.model, T, x))
    return Case(lambda: fn(f.transforms, f.points_jax), _tuned_deform(f),
                "deform, binding given")


def _deform_points_traced_new(f: Fixture) -> Case:
    import jax
    import jax.numpy as jnp

    import reddeform_jax as rd

    # Two point sets, alternated: every call searches afresh (the callback's memory of
    # its last query never matches).
    sets = [f.points_jax, f.points_jax + jnp.asarray(1e-9 * f.diag)]
    fn = jax.jit(lambda T, x: rd.deform(f.model, T, x))
    step = iter(range(10**9))
    # Not compared: shifting the points may change which node is a point's K-th nearest.
    return Case(lambda: fn(f.transforms, sets[next(step) % 2]), _tuned_deform(f),
                "deform, binding given", "none")


def _deform_model_traced(f: Fixture) -> Case:
    import jax

    import reddeform_jax as rd

    fn = jax.jit(lambda m, T: rd.deform(m, T, f.points))
    return Case(lambda: fn(f.model, f.transforms), _tuned_deform(f), "deform, binding given")


def _deform_all_traced(f: Fixture) -> Case:
    import jax

    import reddeform_jax as rd

    fn = jax.jit(rd.deform)
    return Case(lambda: fn(f.model, f.transforms, f.points_jax), _tuned_deform(f),
                "deform, binding given")


def _deform_eager(f: Fixture) -> Case:
    import reddeform_jax as rd

    return Case(lambda: rd.deform(f.model, f.transforms, f.points),
                lambda: rd.deform(f.model, f.transforms, f.points, binding=f.binding),
                "deform eager, binding given")


def _deform_vmap(f: Fixture) -> Case:
    import jax

    import reddeform_jax as rd

    fn = jax.jit(jax.vmap(lambda T: rd.deform(f.model, T, f.points)))
    tuned = jax.jit(jax.vmap(lambda T: rd.deform(f.model, T, f.points, binding=f.binding)))
    return Case(lambda: fn(f.batch), lambda: tuned(f.batch),
                f"vmap over {BATCH} transform sets, binding given")


def _deform_grad_transforms(f: Fixture) -> Case:
    import jax

    import reddeform_jax as rd

    fn = jax.jit(jax.value_and_grad(lambda T: _loss(rd.deform(f.model, T, f.points))))
    tuned = jax.jit(jax.value_and_grad(
        lambda T: _loss(rd.deform(f.model, T, f.points, binding=f.binding))))
    return Case(lambda: fn(f.transforms), lambda: tuned(f.transforms),
                "value_and_grad(T), binding given", "max")


def _fixed_search_bind(m, x, f: Fixture):
    """The binding of ``x`` to the nodes of ``m`` with the tuned call's indices: the
    weights (and their gradients) are recomputed, the search is not."""
    from reddeform_jax._weights.families import bind

    return bind(m.family, m.nodes, m.sigma, x, m.k_support, f.binding.indices)


def _deform_grad_points_model(f: Fixture) -> Case:
    import jax

    import reddeform_jax as rd

    def natural(T, x, m):
        return _loss(rd.deform(m, T, x))

    def tuned(T, x, m):
        return _loss(rd.deform(m, T, x, binding=_fixed_search_bind(m, x, f)))

    fn = jax.jit(jax.value_and_grad(natural, argnums=(0, 1, 2)))
    ref = jax.jit(jax.value_and_grad(tuned, argnums=(0, 1, 2)))
    args = (f.transforms, f.points_jax, f.model)
    return Case(lambda: fn(*args), lambda: ref(*args),
                "value_and_grad(T, points, model), search given", "max")


# ---------------------------------------------------------------------------------------
# energy
# ---------------------------------------------------------------------------------------


def _tuned_energy(f: Fixture, kind: str) -> Callable:
    import jax

    import reddeform_jax as rd

    fn = jax.jit(lambda T: rd.energy(f.model, T, kind=kind))
    return lambda: fn(f.transforms)


def _energy_eager(kind: str):
    def setup(f: Fixture) -> Case:
        import reddeform_jax as rd

        return Case(lambda: rd.energy(f.model, f.transforms, kind=kind),
                    _tuned_energy(f, kind), f"energy {kind}, jit closing over the model", "max")

    return setup


def _energy_model_traced(kind: str):
    def setup(f: Fixture) -> Case:
        import jax

        import reddeform_jax as rd

        fn = jax.jit(lambda m, T: rd.energy(m, T, kind=kind))
        return Case(lambda: fn(f.model, f.transforms), _tuned_energy(f, kind),
                    f"energy {kind}, jit closing over the model", "max")

    return setup


def _energy_grad(kind: str):
    def setup(f: Fixture) -> Case:
        import jax

        import reddeform_jax as rd

        fn = jax.jit(jax.value_and_grad(lambda m, T: rd.energy(m, T, kind=kind),
                                        argnums=(0, 1)))
        out = jax.jit(lambda m, T: rd.energy(m, T, kind=kind))
        return Case(lambda: fn(f.model, f.transforms), lambda: out(f.model, f.transforms),
                    f"energy {kind}, model traced (value only)", "none")

    return setup


def _energy_point_set(f: Fixture) -> Case:
    import jax

    import reddeform_jax as rd

    # Quadrature over the mesh's vertices: the rule binds its points to the nodes inside
    # the energy's trace, so it exercises the traced neighbour search.
    rule = rd.PointSet(f.points_jax)
    fn = jax.jit(lambda T: rd.energy(f.model, T, method="quadrature", quadrature=rule))
    return Case(lambda: fn(f.transforms), None, "", "none")


# ---------------------------------------------------------------------------------------
# solve: an interactive update (targets nudged, warm start from a converged solve)
# ---------------------------------------------------------------------------------------


def _cycle(f: Fixture) -> Callable:
    """The next of the fixture's nudged target sets, round and round: a call's and its
    tuned call's k-th calls solve the same update."""
    step = iter(range(10**9))
    return lambda: f.nudges[next(step) % len(f.nudges)]


def _tuned_solve(f: Fixture) -> Callable:
    import reddeform_jax as rd

    prepared = rd.prepare(f.model, f.sources)
    nxt = _cycle(f)
    return lambda: prepared.solve(nxt(), init=f.start).transforms


def _steps(solution: Callable, f: Fixture) -> Callable:
    """``"natural/tuned"`` Newton steps (the largest over a batch) of ``solution(targets)``
    and of `prepared.solve` on the first nudged target set."""
    import numpy as np

    import reddeform_jax as rd

    def count():
        tuned = rd.prepare(f.model, f.sources).solve(f.nudges[0], init=f.start)
        return f"{int(np.max(solution(f.nudges[0]).num_steps))}/{int(tuned.num_steps)}"

    return count


def _solve_closed(f: Fixture) -> Case:
    import jax

    import reddeform_jax as rd

    sol = jax.jit(lambda tg, init: rd.solve(f.model, f.sources, tg, init=init))
    fn = jax.jit(lambda tg, init: rd.solve(f.model, f.sources, tg, init=init).transforms)
    nxt = _cycle(f)
    return Case(lambda: fn(nxt(), f.start), _tuned_solve(f), "prepare once, prepared.solve",
                steps=_steps(lambda tg: sol(tg, f.start), f))


def _solve_traced(f: Fixture) -> Case:
    import jax
    import jax.numpy as jnp

    import reddeform_jax as rd

    sol = jax.jit(lambda m, s, tg, init: rd.solve(m, s, tg, init=init))
    fn = jax.jit(lambda m, s, tg, init: rd.solve(m, s, tg, init=init).transforms)
    src, nxt = jnp.asarray(f.sources), _cycle(f)
    return Case(lambda: fn(f.model, src, nxt(), f.start), _tuned_solve(f),
                "prepare once, prepared.solve", repeats=7,
                steps=_steps(lambda tg: sol(f.model, src, tg, f.start), f))


def _solve_prepared_traced(f: Fixture) -> Case:
    import jax

    import reddeform_jax as rd

    prepared = rd.prepare(f.model, f.sources)
    fn = jax.jit(lambda p, tg, init: p.solve(tg, init).transforms)
    sol = jax.jit(lambda p, tg, init: p.solve(tg, init))
    nxt = _cycle(f)
    return Case(lambda: fn(prepared, nxt(), f.start), _tuned_solve(f),
                "prepare once, prepared.solve",
                steps=_steps(lambda tg: sol(prepared, tg, f.start), f))


def _solve_plain(f: Fixture) -> Case:
    import reddeform_jax as rd

    nxt = _cycle(f)
    return Case(lambda: rd.solve(f.model, f.sources, nxt(), init=f.start).transforms,
                _tuned_solve(f), "prepare once, prepared.solve",
                steps=_steps(lambda tg: rd.solve(f.model, f.sources, tg, init=f.start), f))


def _solve_batch(f: Fixture):
    """`SOLVE_BATCH` target sets stacked (the nudges, cycled), and the tuned call over
    them: `prepared.solve` per set, one after another (so the row's ratio is per update
    against the tuned per-update time)."""
    import jax
    import jax.numpy as jnp

    import reddeform_jax as rd

    sets = [f.nudges[i % len(f.nudges)] + 1e-4 * f.diag * (i // len(f.nudges))
            for i in range(SOLVE_BATCH)]
    prepared = rd.prepare(f.model, f.sources)

    def tuned():
        out = [prepared.solve(tg, init=f.start).transforms for tg in sets]
        return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *out)

    return jnp.stack(sets), prepared, tuned


def _solve_vmap(f: Fixture) -> Case:
    import jax

    import reddeform_jax as rd

    batch, _, tuned = _solve_batch(f)
    fn = jax.jit(jax.vmap(lambda tg: rd.solve(f.model, f.sources, tg, init=f.start).transforms))
    sol = jax.jit(jax.vmap(lambda tg: rd.solve(f.model, f.sources, tg, init=f.start)))
    return Case(lambda: fn(batch), tuned, f"prepared.solve on each of {SOLVE_BATCH} target sets",
                repeats=7, steps=_steps(lambda tg: sol(tg[None]), f))


def _solve_vmap_prepared(f: Fixture) -> Case:
    import jax

    batch, prepared, tuned = _solve_batch(f)
    fn = jax.jit(jax.vmap(lambda p, tg: p.solve(tg, f.start).transforms, in_axes=(None, 0)))
    return Case(lambda: fn(prepared, batch), tuned,
                f"prepared.solve on each of {SOLVE_BATCH} target sets", repeats=7)


def _solve_grad(f: Fixture) -> Case:
    import jax

    import reddeform_jax as rd

    def loss(tg):
        sol = rd.solve(f.model, f.sources, tg, init=f.start)
        return _loss(rd.deform(f.model, sol.transforms, f.points, binding=f.binding))

    grad, value = jax.jit(jax.value_and_grad(loss)), jax.jit(loss)
    tg = f.nudges[0]
    # Against the forward pass of the same loss: the ratio is what the gradient adds.
    return Case(lambda: grad(tg), lambda: value(tg), "the forward loss alone, jit", "none",
                repeats=7)


ROWS: list[tuple[str, Callable[[Fixture], Case]]] = [
    ("deform: jit closing over model and numpy points", _deform_closed_numpy),
    ("deform: jit closing over model and jax points", _deform_closed_jax),
    ("deform: jit, points traced (same points each call)", _deform_points_traced),
    ("deform: jit, points traced (new points each call)", _deform_points_traced_new),
    ("deform: jit, model traced, points closed over", _deform_model_traced),
    ("deform: jax.jit(rd.deform), model and points traced", _deform_all_traced),
    ("deform: eager, no binding", _deform_eager),
    (f"deform: jit(vmap over {BATCH} transform sets), points closed over", _deform_vmap),
    ("deform: jit(value_and_grad w.r.t. T), points closed over", _deform_grad_transforms),
    ("deform: jit(value_and_grad w.r.t. T, points, model)", _deform_grad_points_model),
    ("energy generalized: eager", _energy_eager("generalized")),
    ("energy generalized: jit, model traced", _energy_model_traced("generalized")),
    ("energy generalized: jit(value_and_grad w.r.t. model, T)", _energy_grad("generalized")),
    ("energy sumner: jit, model traced", _energy_model_traced("sumner")),
    ("energy generalized_neighbor: jit, model traced",
     _energy_model_traced("generalized_neighbor")),
    ("energy generalized: jit, PointSet quadrature over the vertices", _energy_point_set),
    ("solve: jit closing over model and numpy sources", _solve_closed),
    ("solve: jit, model and sources traced", _solve_traced),
    ("solve: jit, PreparedSolve traced", _solve_prepared_traced),
    ("solve: plain rd.solve per update", _solve_plain),
    ("solve: jit(value_and_grad w.r.t. targets) of a loss of deform(solve)", _solve_grad),
    (f"solve: jit(vmap over {SOLVE_BATCH} target sets), model closed over", _solve_vmap),
    (f"solve: jit(vmap over {SOLVE_BATCH} target sets) of prepared.solve",
     _solve_vmap_prepared),
]


def _fixture(ctx: C.Context) -> tuple[Fixture, str] | None:
    import jax.numpy as jnp

    import reddeform_jax as rd

    if ctx.smoke:
        scene, num_nodes = C.bar_scene(edge=0.2), 30
    else:
        scene, num_nodes = C.mesh_scene(MESH), NUM_NODES
        if scene is None:
            return None
    pts = scene.vertices
    model = rd.ReducedModel.from_points(pts, num_nodes=num_nodes, seed=0)
    rng = np.random.default_rng(0)

    def transforms(seed):
        r = np.random.default_rng(seed)
        q = r.normal(size=(num_nodes, 4)) * np.array([1.0, 0.1, 0.1, 0.1])
        q[:, 0] = np.abs(q[:, 0]) + 1.0
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        t = 0.01 * scene.extent * r.normal(size=(num_nodes, 3))
        return rd.RigidTransforms(jnp.asarray(q), jnp.asarray(t))

    sets = [transforms(int(s)) for s in rng.integers(0, 2**31, BATCH)]
    batch = rd.RigidTransforms(jnp.stack([s.quat_wxyz for s in sets]),
                               jnp.stack([s.translation for s in sets]))
    start = rd.solve(model, scene.sources, scene.targets).transforms
    nudges = [jnp.asarray(scene.nudged(i + 1)) for i in range(NUDGES)]
    fx = Fixture(model, pts, jnp.asarray(pts), transforms(1), batch, model.bind(pts),
                 scene.extent, scene.sources, nudges, start)
    return fx, scene.name


def _max_diff(out, ref, scale: str, diag: float):
    import jax

    if scale == "none":
        return None
    a, b = jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(ref)
    if len(a) != len(b):
        return float("inf")
    diff = max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in zip(a, b))
    if scale == "diag":
        return diff / diag
    return diff / max(max(float(np.max(np.abs(np.asarray(y)))) for y in b), 1e-300)


def _timed_pair(call: Callable, tuned: Callable | None, repeats: int):
    """`C.timed` of ``call`` and ``tuned``, their timed calls interleaved one by one so
    that the shared machine's slow seconds fall on both alike."""
    import statistics
    import time

    import jax

    fns = [call] if tuned is None else [call, tuned]
    first, out, times = [], [None] * len(fns), [[] for _ in fns]
    for fn in fns:  # warm-up: compiles
        start = time.perf_counter()
        jax.block_until_ready(fn())
        first.append(time.perf_counter() - start)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            start = time.perf_counter()
            out[i] = jax.block_until_ready(fn())
            times[i].append(time.perf_counter() - start)
    stats = [{"median": statistics.median(ts), "min": min(ts), "max": max(ts), "first": f,
              "n": len(ts), "out": o} for ts, f, o in zip(times, first, out)]
    return stats[0], (stats[1] if tuned is not None else None)


def run(ctx: C.Context):
    made = _fixture(ctx)
    if made is None:
        return [], [], f"Skipped: {C.MESH_DIR / MESH} is absent."
    fx, mesh = made
    repeats = max(ctx.repeats, 2 if ctx.smoke else 21)
    rows = []
    for name, setup in ROWS:
        if ctx.rows and not any(part in name for part in ctx.rows):
            continue
        ctx.advance(name)
        case = setup(fx)
        t, tuned = _timed_pair(case.call, case.tuned, min(repeats, case.repeats or repeats))
        row = {"call": name, "mesh": mesh, "points": len(fx.points),
               "nodes": fx.model.num_nodes, **C.stats_row("time", t),
               "compile_s": t["first"] - t["median"]}
        if case.steps is not None:
            row["steps"] = case.steps()
        if tuned is not None:
            row.update(tuned=case.tuned_name, tuned_median_s=tuned["median"],
                       ratio_vs_tuned=t["median"] / tuned["median"],
                       max_diff=_max_diff(t["out"], tuned["out"], case.scale, fx.diag))
        rows.append(row)
    by_name = {r["call"]: r for r in rows}
    targets = []
    # The goals of the issue that asked for these rows: 1.5x where only the transforms are
    # traced, 2x with the points or the model traced too (their binding goes to and from
    # the host every call, which the tuned call holds already).
    for name, goal in (("deform: jit closing over model and numpy points", 1.5),
                       ("deform: jit, points traced (same points each call)", 2.0),
                       ("deform: jit, model traced, points closed over", 2.0),
                       ("deform: jax.jit(rd.deform), model and points traced", 2.0)):
        r = by_name.get(name)
        if r is None:  # not run (--rows)
            continue
        targets.append(C.target(f"{name} vs binding given", f"<= {goal:g}x",
                                f"{C.fmt_ratio(r['ratio_vs_tuned'], goal)}x",
                                r["ratio_vs_tuned"] <= goal))
    for name, goal in (("solve: jit closing over model and numpy sources", 1.5),
                       ("solve: plain rd.solve per update", 1.5),
                       ("solve: jit, model and sources traced", 2.0),
                       ("solve: jit(value_and_grad w.r.t. targets) of a loss of deform(solve)",
                        4.0),
                       (f"solve: jit(vmap over {SOLVE_BATCH} target sets), model closed over",
                        1.5)):
        r = by_name.get(name)
        if r is None:
            continue
        targets.append(C.target(f"{name} vs {r['tuned']}", f"<= {goal:g}x",
                                f"{C.fmt_ratio(r['ratio_vs_tuned'], goal)}x",
                                r["ratio_vs_tuned"] <= goal))
    notes = (f"{mesh}: {len(fx.points)} vertices, {fx.model.num_nodes} nodes, K = "
             f"{fx.model.k_support}, float64; per-call medians of {repeats} warm calls, "
             "interleaved one by one with those of the row's tuned call. max_diff: largest "
             "difference from the tuned call's output, over the points' diagonal (deform) or "
             "the output's largest entry (gradients). Rows with traced points or model "
             "remember their binding on the host by the content of the points and the "
             "model's arrays: a call with the same ones sends them to the host and gets the "
             "binding back, which the tuned call does not; the 'new points' row binds every "
             "call (its search a host KD-tree callback) and hands the binding over. The vmapped "
             f"solve rows solve {SOLVE_BATCH} target sets per call; their tuned call solves "
             "the same sets one after another with prepared.solve, so their ratio is per "
             "update against the tuned per-update time. steps: Newton steps of the row's "
             "solve and of prepared.solve on the same update (the largest over a batch).")
    return rows, targets, notes
