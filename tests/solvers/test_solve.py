"""rd.solve: correctness of every solver, exact gradients through the solve, jit/vmap."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from helpers import lifted_bar_points

import reddeform_jax as rd

SOLVERS = ["gauss_newton", "levenberg_marquardt", "linearize_project", "jaxopt_lm"]


def bar_points(extent=4.0, subdivisions=2, jitter=0.0, seed=0):
    mesh = trimesh.creation.box(extents=[extent, 1.0, 1.0])
    for _ in range(subdivisions):
        mesh = mesh.subdivide()
    pts = np.asarray(mesh.vertices)
    if jitter:
        pts = pts + jitter * np.random.default_rng(seed).normal(size=pts.shape)
    return pts


def diag(points):
    return float(np.linalg.norm(points.max(0) - points.min(0)))


def end_handles(points, frac=0.05):
    x = points[:, 0]
    lo, hi = x.min(), x.max()
    width = frac * (hi - lo)
    return np.flatnonzero(x < lo + width), np.flatnonzero(x > hi - width)


def rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


@pytest.fixture(scope="module")
def bar():
    pts = bar_points()
    model = rd.ReducedModel.from_points(pts, num_nodes=16, k_neighbors=6)
    cells = rd.ReducedModel.from_points(pts, num_nodes=16, weight="cells")
    return pts, model, cells


ENERGIES = [
    ("generalized", "model"),
    ("generalized_neighbor", "model"),
    ("sumner", "model"),
    ("botsch", "cells"),
]


# Every solver on one energy, and every energy on the default solver: the property is of
# each, and a pair of them adds nothing but a compilation.
RIGID_CASES = [
    pytest.param(solver, *ENERGIES[0], marks=[pytest.mark.slow] if solver != SOLVERS[0] else [])
    for solver in SOLVERS
] + [pytest.param(SOLVERS[0], *e, marks=pytest.mark.slow) for e in ENERGIES[1:]]


@pytest.mark.parametrize("solver,energy,which", RIGID_CASES)
def test_rigid_consistent_handles_give_that_motion(bar, solver, energy, which):
    pts, model, cells = bar
    model = model if which == "model" else cells
    left, right = end_handles(pts)
    idx = np.r_[left, right]
    r, t = rot([1, 2, 3], 1.1), np.array([0.3, -0.2, 0.5])
    sources = pts[idx]
    sol = rd.solve(model, sources, sources @ r.T + t, energy=energy, solver=solver)
    assert bool(sol.converged)
    moved = np.asarray(rd.deform(model, sol.transforms, pts))
    assert np.abs(moved - (pts @ r.T + t)).max() <= 1e-6 * diag(pts)
    np.testing.assert_allclose(
        np.asarray(sol.transforms.rotation_matrix),
        np.broadcast_to(r, (model.num_nodes, 3, 3)),
        atol=1e-6,
    )


def _fitted_start(model, sources, targets):
    """`fitted_start` in world units, with each node's handle mass and handle count."""
    from reddeform_jax._terms.handles import fitted_start

    prepared = rd.prepare(model, sources)
    problem = prepared.problem.with_targets(jnp.asarray(targets))
    start = problem.to_world(fitted_start(problem.handles, problem.nodes))
    binding = problem.handles.binding
    idx = np.asarray(binding.indices).ravel()
    w = np.asarray(binding.weights).ravel()
    mass = np.bincount(idx, weights=w, minlength=model.num_nodes)
    count = np.bincount(idx[w > 0], minlength=model.num_nodes)
    return start, mass, count


@pytest.mark.slow
def test_fitted_start_takes_rigid_handles_to_their_motion(bar):
    pts, model, _ = bar
    left, right = end_handles(pts)
    r, t = rot([1, 2, 3], 2.5), np.array([0.3, -0.2, 0.5])  # 143 degrees
    sources = pts[right]
    start, mass, count = _fitted_start(model, sources, sources @ r.T + t)
    rotation = np.asarray(start.rotation_matrix)
    g = np.asarray(model.nodes)
    centres = g + np.asarray(start.translation)  # T_j(g_j)
    under = count >= 4  # several points of the bar's end face: they fix a rotation
    assert under.sum() >= 2
    # The regularisation (1e-3 of the spread) leaves about 1e-3 of the rotation angle.
    np.testing.assert_allclose(rotation[under], np.broadcast_to(r, (under.sum(), 3, 3)), atol=5e-3)
    # A node's centre goes where the motion takes it, to the same accuracy.
    np.testing.assert_allclose(centres[under], g[under] @ r.T + t, atol=5e-3 * diag(pts))
    # Nodes under no handle start at the identity.
    free = mass == 0
    assert free.sum() >= 2
    np.testing.assert_array_equal(rotation[free], np.broadcast_to(np.eye(3), (free.sum(), 3, 3)))
    np.testing.assert_array_equal(np.asarray(start.translation)[free], 0.0)


def test_fitted_start_of_one_handle_point_is_a_translation(bar):
    """One point leaves the rotation undetermined: the smallest one (none) is chosen, not
    an arbitrary one (an unregularised fit turned such a node by 180 degrees)."""
    pts, model, _ = bar
    sources = pts[:1]
    start, mass, _ = _fitted_start(model, sources, sources + [0.1, 0.2, 0.3])
    rotation = np.asarray(start.rotation_matrix)
    np.testing.assert_allclose(rotation, np.broadcast_to(np.eye(3), rotation.shape), atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(start.translation)[mass > 0],
        [[0.1, 0.2, 0.3]] * int((mass > 0).sum()),
        atol=1e-12,
    )


@pytest.mark.slow
def test_solve_from_rest_is_the_solve_from_the_identity(bend_twist):
    """``init=None`` and an explicit identity start both begin with the fitted start; a
    solve from the fitted start reaches the same minimiser."""
    _, model, sources, targets = bend_twist
    rest = rd.solve(model, sources, targets)
    identity = rd.RigidTransforms.identity(model.num_nodes)
    again = rd.solve(model, sources, targets, init=identity)
    np.testing.assert_array_equal(
        np.asarray(rest.transforms.translation), np.asarray(again.transforms.translation)
    )
    assert int(rest.num_steps) == int(again.num_steps)
    start, _, _ = _fitted_start(model, sources, targets)
    fitted = rd.solve(model, sources, targets, init=start)
    assert int(fitted.num_steps) == int(rest.num_steps)  # the same iteration
    moved = lambda s: np.asarray(rd.deform(model, s.transforms, sources))
    assert np.abs(moved(rest) - moved(fitted)).max() <= 1e-6 * diag(sources)


@pytest.fixture(scope="module")
def bend_twist():
    """A bar bent by 90 degrees and twisted by 170 degrees: one end fixed, one end moved."""
    pts = bar_points(subdivisions=3)
    model = rd.ReducedModel.from_points(pts, num_nodes=40)
    left, right = end_handles(pts)
    r = rot([0, 0, 1], np.pi / 2) @ rot([1, 0, 0], np.radians(170))
    end = pts[right] - [2.0, 0, 0]
    targets = np.r_[pts[left], end @ r.T + [0.0, 2.0, 0.0]]
    return pts, model, pts[np.r_[left, right]], targets


@pytest.mark.slow
def test_bend_and_twist_all_solvers_agree(bend_twist):
    pts, model, sources, targets = bend_twist
    results = {}
    for solver in SOLVERS:
        history = []
        sol = rd.solve(
            model,
            sources,
            targets,
            solver=solver,
            max_steps=200,
            progress=lambda step, e, h: history.append(e),
        )
        assert bool(sol.converged), solver
        assert float(sol.max_handle_error) <= 1e-2 * diag(pts)
        results[solver] = np.asarray(rd.deform(model, sol.transforms, pts))
        if solver in ("levenberg_marquardt", "linearize_project"):
            assert np.all(np.diff(history) <= 1e-12 * history[0]), solver
    for solver in SOLVERS[1:]:
        err = np.abs(results[solver] - results["gauss_newton"]).max()
        assert err <= 1e-5 * diag(pts), (solver, err)


def test_default_constraint_weight_lands_the_demo_bend():
    pts = bar_points(subdivisions=3)
    model = rd.ReducedModel.from_points(pts, num_nodes=40)
    left, right = end_handles(pts)
    targets = np.r_[
        pts[left], (pts[right] - [2.0, 0, 0]) @ rot([0, 0, 1], np.pi / 2).T + [0, 2.0, 0]
    ]
    sol = rd.solve(model, pts[np.r_[left, right]], targets)
    assert bool(sol.converged)
    assert float(sol.max_handle_error) <= 1e-3 * diag(pts)


@pytest.mark.slow
def test_cg_and_cholesky_paths_agree(bend_twist):
    pts, model, sources, targets = bend_twist
    a = rd.solve(model, sources, targets, linear_solver="cholesky")
    b = rd.solve(model, sources, targets, linear_solver="cg")
    da = np.asarray(rd.deform(model, a.transforms, pts))
    db = np.asarray(rd.deform(model, b.transforms, pts))
    assert np.abs(da - db).max() <= 1e-6 * diag(pts)


def test_warm_start_from_solution_takes_few_steps(bend_twist):
    _, model, sources, targets = bend_twist
    sol = rd.solve(model, sources, targets)
    again = rd.solve(model, sources, targets, init=sol.transforms)
    assert int(again.num_steps) <= 5  # at once, or after 3 flat accepted steps (hovering GN)


def test_energy_split_adds_up(bend_twist):
    _, model, sources, targets = bend_twist
    sol = rd.solve(model, sources, targets)
    terms = sol.energy_terms
    np.testing.assert_allclose(float(sol.energy), float(terms["deformation"] + terms["constraint"]))
    np.testing.assert_allclose(
        float(terms["deformation"]), float(rd.energy(model, sol.transforms)), rtol=1e-12
    )


# Gradients through the solve: a smooth problem (K = n, so no support set can change)
# with a regulariser that is far from zero at the optimum.


@pytest.fixture(scope="module")
def smooth():
    pts = bar_points(subdivisions=1, jitter=0.02)
    model = rd.ReducedModel.from_points(pts, num_nodes=10, k_support=10)
    left, right = end_handles(pts, 0.1)
    idx = np.r_[left, right]
    sources = jnp.asarray(pts[idx])
    targets = sources.at[len(left) :].add(jnp.array([0.3, 0.6, -0.2]))
    goal = jnp.asarray(pts) * 1.1
    return pts, model, sources, targets, goal


def _loss(model, sources, targets, pts, goal, solver="gauss_newton"):
    sol = rd.solve(
        model,
        sources,
        targets,
        solver=solver,
        constraint_weight=10.0,
        rtol=1e-15,
        xtol=1e-13,
        max_steps=200,
    )
    return jnp.sum((rd.deform(model, sol.transforms, pts) - goal) ** 2)


def _central(f, x, d, eps=1e-5):
    return (f(x + eps * d) - f(x - eps * d)) / (2 * eps)


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["gauss_newton", "linearize_project"])
def test_gradient_through_solve_targets_and_sources(smooth, solver):
    pts, model, sources, targets, goal = smooth
    rng = np.random.default_rng(0)
    d = jnp.asarray(rng.normal(size=targets.shape))
    sol = rd.solve(model, sources, targets, constraint_weight=10.0)
    assert float(sol.energy_terms["deformation"]) > 1e-2  # not a zero-residual optimum
    f = lambda tg: _loss(model, sources, tg, pts, goal, solver)
    g = jax.grad(f)(targets)
    np.testing.assert_allclose(float(jnp.sum(g * d)), float(_central(f, targets, d)), rtol=1e-5)
    f = lambda s: _loss(model, s, targets, pts, goal, solver)
    g = jax.grad(f)(sources)
    np.testing.assert_allclose(float(jnp.sum(g * d)), float(_central(f, sources, d)), rtol=1e-5)


@pytest.mark.slow
def test_gradient_through_solve_nodes_and_sigma(smooth):
    pts, model, sources, targets, goal = smooth
    rng = np.random.default_rng(1)
    dn = jnp.asarray(rng.normal(size=model.nodes.shape))
    ds = jnp.asarray(rng.normal(size=model.sigma.shape))
    grads = jax.grad(lambda m: _loss(m, sources, targets, pts, goal))(model)
    for field, d in (("nodes", dn), ("sigma", ds)):

        def f(e, field=field, d=d):
            m = eqx.tree_at(lambda m: getattr(m, field), model, getattr(model, field) + e * d)
            return _loss(m, sources, targets, pts, goal)

        fd = float(_central(f, 0.0, 1.0))
        np.testing.assert_allclose(float(jnp.sum(getattr(grads, field) * d)), fd, rtol=1e-5)


@pytest.mark.slow
def test_gradient_through_solve_pcg_path_matches_the_direct_one(smooth):
    """The adjoint by PCG with the coarse level (forward solve by PCG too) equals the one
    through the dense path, and the autodiff Hessian-vector-product route of the paper's
    definition: ``-(d grad_y F / d theta)^T H^-1 y_bar`` with ``H`` from `jax.hessian`."""
    pts, model, sources, targets, goal = smooth

    def loss(tg, linear_solver):
        sol = rd.solve(model, sources, tg, constraint_weight=10.0, rtol=1e-15, xtol=1e-13,
                       max_steps=200, linear_solver=linear_solver)  # fmt: skip
        return jnp.sum((rd.deform(model, sol.transforms, pts) - goal) ** 2), sol

    (_, sol), g_cg = jax.value_and_grad(lambda t: loss(t, "cg"), has_aux=True)(targets)
    g_dense = jax.grad(lambda t: loss(t, "cholesky")[0])(targets)
    np.testing.assert_allclose(np.asarray(g_cg), np.asarray(g_dense), rtol=1e-7, atol=1e-10)

    from reddeform_jax._solvers.problem import Problem, chart, sum_squares
    from reddeform_jax._terms.handles import Handles
    from reddeform_jax._weights.families import bind

    def grad_y(tg, y):
        b = bind(model.family, model.nodes, model.sigma, sources, model.k_support)
        handles = Handles(sources, tg, b, jnp.asarray(10.0))
        problem = Problem.build(model.nodes, rd.energy_moments(model), handles)
        base = problem.to_local(sol.transforms)
        return jax.grad(lambda y: sum_squares(problem.residuals(chart(base, y))))(y)

    y0 = jnp.zeros((model.num_nodes, 6))
    hess = jax.jit(jax.jacfwd(lambda y: grad_y(targets, y.reshape(-1, 6)).reshape(-1)))(
        y0.reshape(-1)
    )
    cross = jax.jit(jax.jacfwd(lambda tg: grad_y(tg, y0).reshape(-1)))(targets)  # (6n, L, 3)
    scale = Problem.build(model.nodes, rd.energy_moments(model), Handles(
        sources, targets, bind(model.family, model.nodes, model.sigma, sources,
                               model.k_support), jnp.asarray(10.0))).scale  # fmt: skip

    def deformed(y):
        t = rd.RigidTransforms(sol.transforms.quat_wxyz, sol.transforms.translation / scale)
        moved = chart(t, y.reshape(-1, 6))
        world = rd.RigidTransforms(moved.quat_wxyz, moved.translation * scale)
        return jnp.sum((rd.deform(model, world, pts) - goal) ** 2)

    y_bar = jax.grad(deformed)(y0.reshape(-1))
    z = np.linalg.solve(np.asarray(hess), np.asarray(y_bar))
    expected = -np.einsum("i,ilc->lc", z, np.asarray(cross))
    np.testing.assert_allclose(np.asarray(g_cg), expected, rtol=1e-6, atol=1e-9)


def test_jit_does_not_retrace_for_new_targets(smooth):
    pts, model, sources, targets, _ = smooth

    @jax.jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def solve_for(tg):
        return rd.solve(model, sources, tg).transforms.translation

    for shift in (0.0, 0.1, 0.2, -0.3):
        jax.block_until_ready(solve_for(targets + shift))


@pytest.mark.slow
def test_vmap_over_targets_equals_single_solves(smooth):
    _, model, sources, targets, _ = smooth
    batch = jnp.stack([targets, targets + 0.1, targets - jnp.array([0.0, 0.2, 0.1])])
    batched = jax.vmap(lambda tg: rd.solve(model, sources, tg).transforms.translation)(batch)
    for i in range(3):
        single = rd.solve(model, sources, batch[i]).transforms.translation
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(single), atol=1e-9)


@pytest.mark.slow
def test_grad_under_vmap(smooth):
    pts, model, sources, targets, goal = smooth
    batch = jnp.stack([targets, targets + 0.05])
    grads = jax.vmap(jax.grad(lambda tg: _loss(model, sources, tg, pts, goal)))(batch)
    single = jax.grad(lambda tg: _loss(model, sources, tg, pts, goal))(batch[1])
    np.testing.assert_allclose(np.asarray(grads[1]), np.asarray(single), rtol=1e-8, atol=1e-10)


def test_non_convergence_is_a_value(bend_twist):
    _, model, sources, targets = bend_twist
    sol = rd.solve(model, sources, targets, max_steps=1)
    assert not bool(sol.converged)
    assert np.all(np.isfinite(np.asarray(sol.transforms.translation)))


@pytest.mark.parametrize(
    "change,message",
    [
        (dict(targets=np.full((3, 3), np.nan)), "NaN"),
        (dict(targets=np.zeros((4, 3))), "must match"),
        (dict(sources=np.zeros((3, 2)), targets=np.zeros((3, 2))), "shape"),
        (dict(sources=np.zeros((0, 3)), targets=np.zeros((0, 3))), "empty"),
        (dict(solver="newton"), "solver"),
        (dict(constraint_weight=-1.0), "constraint_weight"),
        (dict(init=rd.RigidTransforms.identity(3)), "init"),
    ],
)
def test_bad_input_is_refused(bar, change, message):
    pts, model, _ = bar
    args = dict(sources=pts[:3], targets=pts[:3] + 0.1)
    args.update(change)
    with pytest.raises((ValueError, TypeError), match=message):
        rd.solve(model, **args)


@pytest.mark.slow
@pytest.mark.parametrize("linear_solver", ["cholesky", "cg"])
def test_prepared_solve_equals_solve(smooth, linear_solver):
    _, model, sources, targets, _ = smooth
    prepared = rd.prepare(model, sources, linear_solver=linear_solver)
    for tg in (targets, targets + 0.1):
        a = prepared.solve(tg)
        b = rd.solve(model, sources, tg, linear_solver=linear_solver)
        assert int(a.num_steps) == int(b.num_steps)
        np.testing.assert_allclose(a.transforms.translation, b.transforms.translation, atol=1e-12)
        np.testing.assert_allclose(a.transforms.quat_wxyz, b.transforms.quat_wxyz, atol=1e-12)
        np.testing.assert_allclose(float(a.energy), float(b.energy), rtol=1e-12)
    with pytest.raises(ValueError, match="must match"):
        prepared.solve(targets[:-1])


def _prepared_loss(smooth):
    pts, model, sources, targets, goal = smooth
    prepared = rd.prepare(
        model, sources, constraint_weight=10.0, rtol=1e-15, xtol=1e-13, max_steps=200
    )

    def loss(prepared, tg):
        return jnp.sum((rd.deform(model, prepared.solve(tg).transforms, pts) - goal) ** 2)

    return prepared, loss


def test_the_prepared_solves_gradient_is_the_solves(smooth):
    pts, model, sources, targets, goal = smooth
    prepared, loss = _prepared_loss(smooth)
    expected = jax.grad(lambda tg: _loss(model, sources, tg, pts, goal))(targets)
    np.testing.assert_allclose(
        jax.grad(loss, argnums=1)(prepared, targets), expected, rtol=1e-8, atol=1e-12
    )


def test_a_jitted_prepared_solve_compiles_once_for_new_targets(smooth):
    targets = smooth[3]
    prepared, loss = _prepared_loss(smooth)
    once = jax.jit(eqx.debug.assert_max_traces(loss, max_traces=1))
    for shift in (0.0, 0.1, -0.2):
        jax.block_until_ready(once(prepared, targets + shift))


# --- Handles that leave rigid motions free, and other hostile inputs --------------------


@pytest.fixture(scope="module")
def coarse_bar():
    return lifted_bar_points()


# The dense path (20 nodes), and PCG with a coarse level (80).
@pytest.mark.slow
@pytest.mark.parametrize("num_nodes", [20, 80])
@pytest.mark.parametrize("drag", ["pin_and_drag", "drag_one", "translate_one"])
def test_one_or_two_handle_points_converge(coarse_bar, num_nodes, drag):
    # One handle point leaves the rotations about it free, two the rotation about their
    # line: a null space of J^T J that used to stall Gauss-Newton at the start.
    pts, _, _ = coarse_bar
    model = rd.ReducedModel.from_points(pts, num_nodes)
    left, right = pts[:, 0].argmin(), pts[:, 0].argmax()
    if drag == "pin_and_drag":
        src = pts[[left, right]]
        tg = src + [[0, 0, 0], [0, 0, 1.0]]
    elif drag == "drag_one":
        src, tg = pts[[right]], pts[[right]] + [0, 0, 1.0]
    else:
        src, tg = pts[:1], pts[:1] + 0.5
    sol = rd.solve(model, src, tg)
    ref = rd.solve(model, src, tg, solver="levenberg_marquardt")
    assert bool(sol.converged) and int(sol.num_steps) < 60
    assert float(sol.max_handle_error) < 1e-3 * diag(pts)
    # The energy LM finds (dragging one point or translating is rigid: energy 0).
    assert float(sol.energy) <= float(ref.energy) + 1e-6
    if drag != "pin_and_drag":
        assert float(sol.energy) < 1e-12


@pytest.mark.slow
def test_free_motions_are_removed_from_a_step():
    from reddeform_jax._solvers.problem import without_free_motions

    pts = bar_points()
    model = rd.ReducedModel.from_points(pts, num_nodes=30)
    prepared = rd.prepare(model, pts[:1])
    problem = prepared.problem.with_targets(jnp.asarray(pts[:1] + 0.1))
    assert not problem.pinned
    t = rd.RigidTransforms.identity(30)
    res = problem.residuals(t)
    jac = problem.jacobian(t)
    drop = lambda x: without_free_motions(problem, t, res, jac.regularisation(), x)
    # A rotation about where the handle point is now (at rest: its source; normalised
    # units), and a random step.
    u = problem.handles.sources[0]
    omega = jnp.array([0.3, -0.2, 0.5])
    centres = problem.nodes
    spin = jnp.concatenate([jnp.cross(omega, centres - u), jnp.broadcast_to(omega, (30, 3))], 1)
    step = jax.random.normal(jax.random.PRNGKey(0), (30, 6))
    assert jnp.max(jnp.abs(drop(spin))) < 1e-12
    np.testing.assert_allclose(drop(step + spin), drop(step), atol=1e-12)
    # Only free motions go: what J sees of the step is unchanged; dropping is a projection.
    seen = lambda x: jnp.concatenate([r.reshape(-1) for r in jac.mv(x)])
    np.testing.assert_allclose(seen(drop(step)), seen(step), atol=1e-9)
    np.testing.assert_allclose(drop(drop(step)), drop(step), atol=1e-12)


def test_handles_spanning_a_plane_pin_every_rigid_motion():
    pts = bar_points()
    model = rd.ReducedModel.from_points(pts, num_nodes=30)
    assert rd.prepare(model, pts[:3]).problem.pinned == (
        np.linalg.matrix_rank(pts[1:3] - pts[0]) == 2
    )
    assert not rd.prepare(model, pts[:2]).problem.pinned
    left, right = end_handles(pts)
    assert rd.prepare(model, pts[np.concatenate([left, right])]).problem.pinned


@pytest.mark.slow
def test_a_single_node_is_one_rigid_transform(coarse_bar):
    pts, ends, targets = coarse_bar
    model = rd.ReducedModel.from_points(pts, 1)
    rigid = pts[ends] @ rot([0, 0, 1], 0.5).T + [1.0, 2.0, 3.0]
    for solver in SOLVERS:
        sol = rd.solve(model, pts[ends], rigid, solver=solver)
        assert bool(sol.converged), solver
        assert float(sol.max_handle_error) < 1e-9, solver
        lifted = rd.solve(model, pts[ends], targets, solver=solver)
        assert bool(lifted.converged) and np.isfinite(float(lifted.energy)), solver


def test_mixed_dtypes_take_the_models(coarse_bar):
    pts, ends, targets = coarse_bar
    model = rd.ReducedModel.from_points(pts.astype(np.float32), 20)
    sol = rd.solve(model, pts[ends], targets, init=rd.RigidTransforms.identity(20))
    assert sol.transforms.translation.dtype == jnp.float32 and bool(sol.converged)
    with pytest.raises(TypeError, match="init must be RigidTransforms"):
        rd.solve(model, pts[ends], targets, init=np.zeros((20, 7)))


def test_traced_sources_outside_every_support_do_not_converge(coarse_bar):
    pts, ends, targets = coarse_bar
    model = rd.ReducedModel.from_points(pts, 20)
    solve = jax.jit(lambda src, tg: rd.solve(model, src, tg))
    outside = pts[ends].copy()
    outside[0] = [1e4, 0.0, 0.0]
    assert not bool(solve(outside, targets).converged)
    assert bool(solve(pts[ends], targets).converged)


def test_a_point_sent_to_two_places_is_refused(coarse_bar):
    pts, ends, targets = coarse_bar
    model = rd.ReducedModel.from_points(pts, 20)
    src = np.vstack([pts[ends], pts[ends[:1]]])
    with pytest.raises(ValueError, match="same point with different targets"):
        rd.solve(model, src, np.vstack([targets, targets[:1] + 1.0]))
    # The same point twice with the same target is one handle counted twice: fine.
    assert bool(rd.solve(model, src, np.vstack([targets, targets[:1]])).converged)


@pytest.mark.slow
def test_linearize_project_does_not_stop_on_a_free_spin(coarse_bar):
    # With two handle points its steps used to spin the shape about their line, which
    # changes nothing: it counted them as stalled and stopped at energy 0.0228 (> 0.0219).
    pts, _, _ = coarse_bar
    model = rd.ReducedModel.from_points(pts, 80)
    src = pts[[pts[:, 0].argmin(), pts[:, 0].argmax()]]
    tg = src + [[0, 0, 0], [0, 0, 1.0]]
    sol = rd.solve(model, src, tg, solver="linearize_project")
    ref = rd.solve(model, src, tg, solver="levenberg_marquardt")
    assert bool(sol.converged)
    np.testing.assert_allclose(float(sol.energy), float(ref.energy), rtol=1e-8)


# --- Calling patterns: jit closing over the model, plain calls, vmap, grad --------------


@pytest.fixture(scope="module")
def pcg_bar():
    """A bar with enough nodes for the PCG path (rest preconditioner, coarse level,
    handle groups), its end handles and a bend of the right end."""
    pts = bar_points(subdivisions=3)
    model = rd.ReducedModel.from_points(pts, num_nodes=80, seed=0)
    left, right = end_handles(pts)
    src = pts[np.r_[left, right]]
    tg = src.copy()
    tg[len(left) :] = src[len(left) :] @ rot([0, 0, 1], 0.6).T + [0.0, 0.5, 0.0]
    assert not rd.prepare(model, src).spec.options.linear.use_dense(80)
    return pts, model, src, tg


def _primitives_outside_loops(jaxpr, skip=("while",)) -> dict:
    """Primitive name -> count over `jaxpr` and its sub-jaxprs, not entering the
    primitives named in `skip` (loops; add ``"cond"`` to leave out branches too)."""
    counts: dict = {}

    def walk(jx):
        for eqn in jx.eqns:
            name = eqn.primitive.name
            counts[name] = counts.get(name, 0) + 1
            if name in skip:
                continue
            for sub in jax.core.jaxprs_in_params(eqn.params):
                walk(sub)

    walk(jaxpr.jaxpr)
    return counts


@pytest.mark.slow
def test_jit_closing_over_model_and_sources_holds_only_the_iterations(pcg_bar):
    # Under a trace, numpy sources used to become tracers: the set-up (search, energy
    # moments, Gram blocks, rest preconditioner) was staged into the user's program and
    # the handles' clique structure dropped, which changed the steps.
    pts, model, src, tg = pcg_bar
    prepared = rd.prepare(model, src)
    natural = jax.make_jaxpr(lambda t: rd.solve(model, src, t).transforms)(tg)
    tuned = jax.make_jaxpr(lambda t: prepared.solve(t).transforms)(tg)
    ops, ref = _primitives_outside_loops(natural), _primitives_outside_loops(tuned)
    assert ops == ref
    assert "pure_callback" not in ops  # no neighbour search in the program

    seen = {}

    def inside(t):
        p = rd.prepare(model, src)
        seen.update(cliques=p.support[1], pinned=p.spec.pinned, gram=p.problem.gram)
        return p.solve(t).transforms

    jax.make_jaxpr(inside)(tg)
    assert seen["cliques"] is not None and not isinstance(seen["gram"].w, jax.core.Tracer)
    assert seen["pinned"] == prepared.spec.pinned
    np.testing.assert_array_equal(seen["cliques"].pairs, prepared.support[1].pairs)

    sol = jax.jit(lambda t: rd.solve(model, src, t))(tg)
    ref_sol = prepared.solve(tg)
    assert int(sol.num_steps) == int(ref_sol.num_steps) and bool(sol.converged)
    moved = rd.deform(model, sol.transforms, pts)
    expected = rd.deform(model, ref_sol.transforms, pts)
    assert float(jnp.max(jnp.abs(moved - expected))) <= 1e-6 * diag(pts)


def test_check_points_keeps_concrete_input_concrete_inside_a_trace():
    from reddeform_jax._geometry.validate import check_points, is_traced

    seen = []
    jax.make_jaxpr(lambda: seen.append(check_points(np.ones((2, 3)), "x")) or 0.0)()
    assert not is_traced(seen[0])


@pytest.mark.slow
def test_a_plain_solve_reuses_the_set_up_of_the_same_content(pcg_bar, monkeypatch):
    from reddeform_jax._solvers import solve as _solve

    pts, model, src, tg = pcg_bar
    cache = _solve.SetupCache(maxsize=2)
    monkeypatch.setattr(_solve, "SETUP_CACHE", cache)
    builds = []
    make = _solve._prepare
    monkeypatch.setattr(_solve, "_prepare", lambda *a: builds.append(1) or make(*a))

    first = rd.prepare(model, src)
    # Equal content, other objects: the same set-up, built once.
    again = rd.prepare(eqx.tree_at(lambda m: m.nodes, model, jnp.array(model.nodes)),
                       src.copy())  # fmt: skip
    assert again is first and len(builds) == 1
    for shift in (0.0, 0.1):
        sol = rd.solve(model, src, tg + shift)
        assert bool(sol.converged)
    assert len(builds) == 1 and cache.hits == 3
    # Other settings or other content: another set-up; the cache stays bounded.
    assert rd.prepare(model, src, xtol=1e-8) is not first
    assert rd.prepare(model, src + 1e-3) is not first
    assert len(builds) == 3 and len(cache) == 2
    # With the model and sources traced, the set-up is traced too, never looked up.
    jax.jit(lambda m, s, t: rd.solve(m, s, t).transforms)(model, src, tg)
    assert len(builds) == 4 and len(cache) == 2


@pytest.mark.slow
def test_vmap_and_value_and_grad_through_a_natural_solve(pcg_bar):
    pts, model, src, tg = pcg_bar
    batch = jnp.stack([tg, tg + 0.05, tg - 0.05])
    solve = lambda t: rd.solve(model, src, t).transforms.translation
    np.testing.assert_allclose(
        jax.jit(jax.vmap(solve))(batch), jnp.stack([solve(t) for t in batch]), atol=1e-8
    )
    goal = pts + 0.1
    prepared = rd.prepare(model, src)

    def loss(t, solve_fn):
        return jnp.sum((rd.deform(model, solve_fn(t).transforms, pts) - goal) ** 2)

    natural = lambda t: loss(t, lambda x: rd.solve(model, src, x))
    value, grad = jax.jit(jax.value_and_grad(natural))(tg)
    ref_value, ref_grad = jax.value_and_grad(lambda t: loss(t, prepared.solve))(tg)
    np.testing.assert_allclose(value, ref_value, rtol=1e-10)
    np.testing.assert_allclose(grad, ref_grad, rtol=1e-6, atol=1e-10)


@pytest.mark.slow
def test_eager_grad_with_respect_to_the_model_keeps_the_clique_structure(pcg_bar):
    # Under eager autodiff the model's values are known: the (piecewise constant) indices
    # and the handles' clique structure come from them, the rest stays differentiable.
    pts, model, src, tg = pcg_bar
    seen = []

    def loss(m, s):
        prepared = rd.prepare(m, s)
        seen.append((prepared.support[1], prepared.spec.pinned))
        return jnp.sum(rd.deform(m, prepared.solve(tg).transforms, pts) ** 2)

    grads = jax.grad(loss, argnums=(0, 1))(model, jnp.asarray(src))
    tuned = rd.prepare(model, src)
    assert seen[0][0] is not None and seen[0][1] == tuned.spec.pinned
    np.testing.assert_array_equal(seen[0][0].pairs, tuned.support[1].pairs)
    assert all(np.all(np.isfinite(g)) for g in jax.tree_util.tree_leaves(grads))


def test_the_gradient_of_a_solve_factorises_nothing_and_rebuilds_no_set_up(pcg_bar):
    # The backward pass used to build its problem again and a preconditioner at the
    # solution (Cholesky factorisations of the handle groups and the coarse level) per
    # gradient; it now turns the prepared rest preconditioner into the solution, and
    # factorises only in the branch taken when coupled nodes turned too far for it.
    pts, model, src, tg = pcg_bar
    prepared = rd.prepare(model, src)
    loss = lambda t: jnp.sum(prepared.solve(t).transforms.translation ** 2)
    outside = lambda f: _primitives_outside_loops(jax.make_jaxpr(f)(tg), ("while", "cond"))
    forward, grad = outside(loss), outside(jax.grad(loss))
    for name in ("cholesky", "triangular_solve"):  # the old backward held 3 and 6
        assert name not in forward and name not in grad


@pytest.mark.slow
def test_a_traced_set_up_remembers_its_host_work_and_factorisations(pcg_bar, monkeypatch):
    # With the model and sources traced, the set-up runs in the program; called again
    # with the same content it answers the cliques and the rest preconditioner from host
    # memory, and takes the steps of the prepared solve.
    from reddeform_jax._solvers import solve as _solve

    pts, model, src, tg = pcg_bar
    stores, cliques = [], []
    store, remembered = _solve.Memo.store, _solve._Remembered.__call__

    def counted_store(self, *a):
        stores.append(1)
        return store(self, *a)

    def counted_call(self, *a):
        before = self.calls
        out = remembered(self, *a)
        cliques.append(self.calls - before)
        return out

    monkeypatch.setattr(_solve.Memo, "store", counted_store)
    monkeypatch.setattr(_solve._Remembered, "__call__", counted_call)
    fn = jax.jit(lambda m, s, t: rd.solve(m, s, t))
    prepared = rd.prepare(model, src)
    for shift in (0.0, 0.05, 0.0):
        sol, ref = fn(model, jnp.asarray(src), tg + shift), prepared.solve(tg + shift)
        assert bool(sol.converged) and int(sol.num_steps) == int(ref.num_steps)
        moved = rd.deform(model, sol.transforms, pts) - rd.deform(model, ref.transforms, pts)
        assert float(jnp.max(jnp.abs(moved))) <= 1e-6 * diag(pts)
    assert len(stores) == 1 and cliques == [1, 0, 0]
    # Other sources: computed anew, and still right.
    other = src + 1e-3
    sol, ref = fn(model, jnp.asarray(other), tg), rd.prepare(model, other).solve(tg)
    assert len(stores) == 2 and cliques[-1] == 1
    assert int(sol.num_steps) == int(ref.num_steps)
