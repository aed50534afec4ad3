"""Newton's exact Hessian (residual curvature) and the coarse level of the preconditioner,
each against an independent route (autodiff Hessians, materialised prolongations)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from helpers import scattered_handles

import reddeform_jax as rd
from reddeform_jax._linear.cg import LinearSolverConfig, block_jacobi, pcg, solve_normal
from reddeform_jax._linear.coarse import Clusters, CoarseLevel
from reddeform_jax._linear.jacobian import BlockJacobian, curvature
from reddeform_jax._terms.handles import CliquePairs, HandleGram, Handles, constraint_residuals
from reddeform_jax._weights.families import bind


@pytest.fixture(scope="module")
def setup():
    model, sources, targets, binding, pose = scattered_handles(14, 25, spread=0.2)
    handles = Handles(
        sources, targets, binding, jnp.asarray(7.0), CliquePairs.from_indices(binding.indices)
    )
    moments = rd.energy_moments(model)
    jac = BlockJacobian.build(
        moments, handles, model.nodes, pose, HandleGram.build(handles, model.nodes)
    )
    return model, moments, handles, pose, jac


def _residuals(moments, handles, nodes, t):
    return rd.pair_residuals(moments, nodes, t), constraint_residuals(handles, nodes, t)


@pytest.fixture(scope="module")
def exact_hessian(setup):
    """The autodiff Hessian of ``|r|^2 / 2`` under the exponential update, at a pose where
    the residual is far from zero, and the residual curvature ``S`` there."""
    model, moments, handles, pose, jac = setup
    n = model.num_nodes

    def half_sum_squares(d):
        t = pose.retract_exp(d.reshape(n, 6))
        return 0.5 * sum(jnp.sum(r**2) for r in _residuals(moments, handles, model.nodes, t))

    hess = jax.jit(jax.hessian(half_sum_squares))(jnp.zeros(6 * n))
    return np.asarray(hess), curvature(jac, _residuals(moments, handles, model.nodes, pose))


@pytest.mark.slow
def test_exact_hessian_is_gauss_newton_plus_curvature(setup, exact_hessian):
    """``J^T J + blockdiag(0, S)`` = the autodiff Hessian, where ``S`` is not negligible."""
    model, _, _, _, jac = setup
    hess, s = exact_hessian
    mine = np.asarray(jac.dense_normal()).copy()
    for i in range(model.num_nodes):
        mine[6 * i + 3 : 6 * i + 6, 6 * i + 3 : 6 * i + 6] += np.asarray(s[i])
    assert np.max(np.abs(np.asarray(s))) > 1e-2  # the curvature is not negligible here
    np.testing.assert_allclose(mine, hess, atol=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["cg", "cholesky"])
def test_the_newton_system_solved_with_the_curvature_is_the_exact_hessians(setup, exact_hessian,
                                                                           method):
    """PCG and the dense route solve ``(H + damping I) x = b`` for the autodiff Hessian."""
    model, _, _, _, jac = setup
    n = model.num_nodes
    hess, s = exact_hessian
    b = jnp.asarray(np.random.default_rng(1).normal(size=(n, 6)))
    shifted = hess + 5.0 * np.eye(6 * n)  # positive definite
    exact = np.linalg.solve(shifted, np.asarray(b).reshape(-1))
    config = LinearSolverConfig(method, 1e-12, 5000)
    sol = jax.jit(lambda j, b, s: solve_normal(j, b, 5.0, config, curvature=s))(jac, b, s)
    assert bool(sol.converged) and not bool(sol.indefinite)
    np.testing.assert_allclose(np.asarray(sol.value).reshape(-1), exact, rtol=1e-8)


def test_pcg_reports_indefinite_matrices():
    a = jnp.diag(jnp.asarray([1.0, 2.0, -1.0, 3.0, 1.0, 1.0]))
    out = pcg(lambda x: (a @ x.reshape(-1)).reshape(1, 6), jnp.ones((1, 6)), lambda r: r)
    assert bool(out.indefinite) and not bool(out.converged)
    spd = pcg(lambda x: 2.0 * x, jnp.ones((1, 6)), lambda r: r)
    assert bool(spd.converged) and not bool(spd.indefinite)


@functools.cache
def _block_system(seed, badly_scaled):
    """A random SPD system of 40 blocks of 6 (spectrum 1..1e3; `badly_scaled`: the first
    12 rows scaled by 1e3) and its block Jacobi preconditioner: ``(a, precondition, matvec,
    b, size)`` with ``size(r) = sqrt(r^T M^-1 r)``."""
    rng = np.random.default_rng(seed)
    n = 40
    q, _ = np.linalg.qr(rng.normal(size=(6 * n, 6 * n)))
    if badly_scaled:
        scale = np.sqrt(np.where(np.arange(6 * n) < 12, 1e6, 1.0))
        a = scale[:, None] * ((q * rng.uniform(1.0, 1e3, 6 * n)) @ q.T) * scale[None, :]
    else:
        a = (q * rng.uniform(1.0, 1e3, 6 * n)) @ q.T
    blocks = np.stack([a[6 * i : 6 * i + 6, 6 * i : 6 * i + 6] for i in range(n)])
    precondition = block_jacobi(jnp.asarray(blocks))
    matvec = lambda x: (jnp.asarray(a) @ x.reshape(-1)).reshape(n, 6)
    b = jnp.asarray(rng.normal(size=(n, 6)))
    size = lambda r: float(jnp.sqrt(jnp.sum(r * precondition(r))))
    return a, precondition, matvec, b, size


def test_pcg_energy_norm_stopping_rule():
    """With `energy_norm`, PCG stops once ``r^T M^-1 r <= rtol^2 b^T M^-1 b`` (checked here
    from the returned iterate, from zero and from a warm start), on a badly scaled system."""
    _, precondition, matvec, b, size = _block_system(3, True)
    for x0 in (None, 0.1 * b):
        out = pcg(matvec, b, precondition, x0, rtol=1e-3, max_steps=2000, energy_norm=True)
        assert bool(out.converged) and int(out.num_steps) > 1
        assert size(b - matvec(out.value)) <= 1e-3 * size(b) * (1 + 1e-8)


def test_pcg_in_the_energy_norm_run_to_a_tight_tolerance_reaches_the_exact_solution():
    a, precondition, matvec, b, _ = _block_system(3, True)
    out = pcg(matvec, b, precondition, rtol=1e-12, max_steps=2000, energy_norm=True)
    exact = np.linalg.solve(a, np.asarray(b).reshape(-1))
    np.testing.assert_allclose(np.asarray(out.value).reshape(-1), exact, rtol=1e-6, atol=1e-9)


@functools.cache
def _tight_run(atol=None):
    """PCG in the energy norm to ``rtol=1e-14`` on `_block_system(4, False)`, with `atol`."""
    _, precondition, matvec, b, _ = _block_system(4, False)
    kw = {} if atol is None else {"atol": atol}
    return pcg(matvec, b, precondition, rtol=1e-14, max_steps=2000, energy_norm=True, **kw)


def test_pcg_with_an_absolute_tolerance_of_zero_changes_nothing():
    np.testing.assert_array_equal(np.asarray(_tight_run().value),
                                  np.asarray(_tight_run(0.0).value))  # fmt: skip


def test_pcg_absolute_stopping_rule():
    """With `atol`, PCG also stops once its relative residual times ``max|x|`` is below
    `atol` (checked from the returned iterate): sooner than the tight relative tolerance,
    and then near the exact solution in the max norm."""
    a, _, matvec, b, size = _block_system(4, False)
    exact = np.linalg.solve(a, np.asarray(b).reshape(-1)).reshape(40, 6)
    atol = 1e-6 * np.max(np.abs(exact))
    out = _tight_run(float(atol))
    assert bool(out.converged) and 0 < int(out.num_steps) < int(_tight_run().num_steps)
    rel = size(b - matvec(out.value)) / size(b)
    assert rel * float(jnp.max(jnp.abs(out.value))) <= atol * (1 + 1e-8)
    assert np.max(np.abs(np.asarray(out.value) - exact)) <= 10 * atol


def test_farthest_point_clusters(setup):
    model = setup[0]
    clusters = jax.jit(Clusters.farthest_point, static_argnums=1)(model.nodes, 4)
    labels = np.asarray(clusters.labels)
    assert labels.shape == (model.num_nodes,) and set(labels) == {0, 1, 2, 3}
    again = Clusters.farthest_point(model.nodes, 4)
    np.testing.assert_array_equal(np.asarray(again.labels), labels)


def test_the_number_of_clusters_is_about_twice_the_root_of_n_within_its_bounds():
    """About 2 sqrt(n), at least 8 nodes each, at most the cap."""
    assert Clusters.size_for(10_000, 256) == 200 and Clusters.size_for(100, 256) == 12
    assert Clusters.size_for(90_000, 256) == 256 and Clusters.size_for(1_000, 256) == 63
    assert Clusters.size_for(5, 256) == 1


@pytest.fixture(scope="module")
def coarse(setup):
    """Three rigid clusters of the nodes, their `CoarseLevel` and its prolongation ``P``
    materialised by autodiff of `prolong`, `(6n, 18)`."""
    model, _, _, pose, _ = setup
    clusters = Clusters.farthest_point(model.nodes, 3)
    level = CoarseLevel.build(clusters, model.nodes + pose.translation)
    p = jax.jacfwd(lambda xc: level.prolong(xc.reshape(3, 6)).reshape(-1))(jnp.zeros(18))
    return level, np.asarray(p)


def _coarse_residual(n):
    return jnp.asarray(np.random.default_rng(2).normal(size=(n, 6)))


@pytest.mark.slow
def test_coarse_level_is_the_galerkin_projection(setup, coarse):
    """`CoarseLevel.jacobian` gives ``P^T J^T J P`` for the rigid-cluster prolongation."""
    _, _, _, _, jac = setup
    level, p = coarse
    normal = np.asarray(jac.dense_normal())
    coarse_normal = np.asarray(level.jacobian(jac).dense_normal())
    np.testing.assert_allclose(coarse_normal, p.T @ normal @ p, rtol=1e-10, atol=1e-10)


@pytest.mark.slow
def test_coarse_restriction_is_the_prolongations_transpose(setup, coarse):
    level, p = coarse
    r = _coarse_residual(setup[0].num_nodes)
    np.testing.assert_allclose(
        np.asarray(level.restrict(r)).reshape(-1), p.T @ np.asarray(r).reshape(-1), atol=1e-12
    )


@pytest.mark.slow
def test_coarse_gram_is_ptp(coarse):
    level, p = coarse
    gram = np.zeros((18, 18))
    for c, block in enumerate(np.asarray(level.gram())):
        gram[6 * c : 6 * c + 6, 6 * c : 6 * c + 6] = block
    np.testing.assert_allclose(gram, p.T @ p, atol=1e-12)


@pytest.mark.slow
def test_the_coarse_correction_solves_the_coarse_system_with_its_rigid_floor(setup, coarse):
    """(P^T A P + F) x_c = P^T r for x = P x_c, to round-off, where F is the floor on the
    global rigid motions."""
    model, _, _, _, jac = setup
    level, p = coarse
    n = model.num_nodes
    r = _coarse_residual(n)
    damping = 0.3
    apply = level.correction(jac, damping, precision="working")  # to round-off
    a = np.asarray(jac.dense_normal()) + damping * np.eye(6 * n)
    x = np.asarray(apply(r)).reshape(-1)
    xc = np.linalg.lstsq(p, x, rcond=None)[0]
    floor = np.asarray(level._rigid_floor(jac, jnp.asarray(p.T @ a @ p)))
    np.testing.assert_allclose(
        p.T @ a @ x + floor @ xc, p.T @ np.asarray(r).reshape(-1), rtol=1e-7
    )


def _rigid_coarse_motions(level, centres, vectors):
    """Assert that each coarse vector (columns) prolongs to one rigid motion of all the
    nodes: ``(v + omega x p_i, omega)`` with the same ``(v, omega)`` everywhere."""
    for xc in vectors.T:
        x = np.asarray(level.prolong(jnp.asarray(xc.reshape(3, 6))))
        omega = x[:, 3:]
        np.testing.assert_allclose(omega, np.broadcast_to(omega[0], omega.shape), atol=1e-12)
        v = x[:, :3] - np.cross(omega, np.asarray(centres))
        np.testing.assert_allclose(v, np.broadcast_to(v[0], v.shape), atol=1e-12)


@pytest.fixture(scope="module")
def floor_level(setup):
    model, _, _, pose, jac = setup
    centres = model.nodes + pose.translation
    level = CoarseLevel.build(Clusters.farthest_point(model.nodes, 3), centres)
    return level, centres, jac


def test_coarse_floor_lifts_exactly_the_global_rigid_motions(floor_level):
    """Where nothing holds them (a zero coarse matrix), `CoarseLevel._rigid_floor` is
    ``nu`` on the coarse images of global rigid motions (prolonged, they move every node
    rigidly with the shape) and zero on their complement."""
    level, centres, jac = floor_level
    floor = np.asarray(level._rigid_floor(jac, jnp.zeros((18, 18))))
    value, vector = np.linalg.eigh(floor)
    lifted = vector[:, value > 1e-9 * value.max()]
    assert lifted.shape[1] == 6
    nu = value.max()
    np.testing.assert_allclose(value[value > 1e-9 * nu], nu, rtol=1e-10)
    _rigid_coarse_motions(level, centres, lifted)


def test_coarse_floor_is_zero_where_the_rigid_motions_are_held(floor_level):
    """A coarse matrix at least ``nu`` stiff along every global rigid motion gets no floor
    at all: pinned motions keep the preconditioner of the plain coarse matrix."""
    level, _, jac = floor_level
    nu = np.linalg.eigvalsh(np.asarray(level._rigid_floor(jac, jnp.zeros((18, 18))))).max()
    mat = 2.0 * nu * np.eye(18) + np.random.default_rng(3).normal(size=(18, 18)) * 1e-3 * nu
    mat = mat @ mat.T / (2.0 * nu)  # symmetric, every eigenvalue near 2 nu
    np.testing.assert_array_equal(np.asarray(level._rigid_floor(jac, jnp.asarray(mat))), 0.0)


def test_coarse_floor_lifts_only_the_free_rigid_motions(floor_level):
    """Of a matrix that holds all but two rigid motions (an energy: rigid-invariant, plus
    a stiff spring on four of the six), the floor lifts those two to ``nu`` and nothing
    else: it is zero on every vector orthogonal to them, and the floored matrix is at
    least ``nu`` stiff along every rigid motion."""
    level, centres, jac = floor_level
    zero = np.asarray(level._rigid_floor(jac, jnp.zeros((18, 18))))
    value, vector = np.linalg.eigh(zero)
    nu, rigid = value.max(), vector[:, value > 1e-9 * value.max()]
    rng = np.random.default_rng(4)
    basis = np.linalg.qr(rng.normal(size=(18, 18)))[0]
    soft = basis - rigid @ (rigid.T @ basis)  # the complement of the rigid motions
    energy = soft @ np.diag(rng.uniform(1.0, 3.0, 18)) @ soft.T
    turn = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    held, free = rigid @ turn[:, :4], rigid @ turn[:, 4:]
    mat = energy + 50.0 * nu * held @ held.T
    floor = np.asarray(level._rigid_floor(jac, jnp.asarray(mat)))
    np.testing.assert_allclose(floor, nu * free @ free.T, atol=1e-9 * nu)
    _rigid_coarse_motions(level, centres, free)
    stiffness = np.linalg.eigvalsh(rigid.T @ (mat + floor) @ rigid)
    assert stiffness.min() >= nu * (1 - 1e-9)


@pytest.mark.slow
def test_coarse_level_cuts_cg_iterations():
    """On a long bar with a hundred nodes, the two-level preconditioner needs far fewer CG
    iterations (half at most) than block Jacobi for a smooth (bending) right-hand side."""
    mesh = trimesh.creation.box(extents=[8.0, 1.0, 1.0]).subdivide().subdivide().subdivide()
    pts = np.asarray(mesh.vertices)
    model = rd.ReducedModel.from_points(pts, num_nodes=120, seed=0)
    moments = rd.energy_moments(model)
    ends = pts[np.abs(pts[:, 0]) > 3.9]
    binding = bind(model.family, model.nodes, model.sigma, jnp.asarray(ends), model.k_support)
    handles = Handles(jnp.asarray(ends), jnp.asarray(ends), binding, jnp.asarray(1.0))
    pose = rd.RigidTransforms.identity(model.num_nodes)
    plain = BlockJacobian.build(moments, handles, model.nodes, pose)
    clusters = Clusters.farthest_point(model.nodes, Clusters.size_for(120, 256))
    coarse = CoarseLevel.build(clusters, model.nodes + pose.translation)
    two_level = BlockJacobian.build(moments, handles, model.nodes, pose, None, coarse)
    # the gradient of a slow bend: y-displacements quadratic along the bar
    x = np.asarray(model.nodes)[:, 0] / 4.0
    b = jnp.zeros((model.num_nodes, 6)).at[:, 1].set(jnp.asarray(x**2 - 0.3))
    from reddeform_jax._linear.cg import normal_preconditioner

    one = pcg(plain.normal_mv, b, block_jacobi(plain.block_diagonal()), rtol=1e-6,
              max_steps=5000)  # fmt: skip
    two = pcg(two_level.normal_mv, b, normal_preconditioner(two_level), rtol=1e-6,
              max_steps=5000)  # fmt: skip
    assert bool(one.converged) and bool(two.converged)
    assert 2 * int(two.num_steps) <= int(one.num_steps), (int(two.num_steps), int(one.num_steps))
    np.testing.assert_allclose(np.asarray(two.value), np.asarray(one.value), rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_newton_steps_converge_faster_to_the_same_minimiser():
    """gauss_newton with the exact Hessian reaches the Gauss–Newton-only minimiser (a
    bend with non-zero energy at the optimum) in fewer steps, and the one of a solve run
    to the tightest tolerances. Once inexact Newton converges quadratically, the step
    whose successor would be below `xtol` is the last one solved: at most one solve (where
    round-off halves a step) is spent on finding a step below `xtol`."""
    import reddeform_jax._solvers.optimistix_gn as gn
    from reddeform_jax._app.demo import bar_scene

    scene = bar_scene(num_nodes=80, edge=0.25)
    mesh, model = scene.mesh, scene.model
    sources = jnp.asarray(mesh.vertices[scene.handle_indices])
    targets = jnp.asarray(scene.targets)
    sizes = []  # of every step solved
    direction = gn.StructuredNewtonDescent._direction

    def counted(self, *args):
        out = direction(self, *args)
        jax.debug.callback(lambda d: sizes.append(float(d)), jnp.max(jnp.abs(out[0])))
        return out

    gn.StructuredNewtonDescent._direction = counted
    try:  # max_steps=71: a setting no other test traces, so this one is traced afresh
        exact = rd.solve(model, sources, targets, linear_solver="cg", max_steps=71)
        jax.block_until_ready(exact.transforms)
    finally:
        gn.StructuredNewtonDescent._direction = direction
    plain = rd.solve(model, sources, targets, linear_solver="cg", exact_hessian=False,
                     max_steps=200)  # fmt: skip
    tight = rd.solve(model, sources, targets, linear_solver="cg", rtol=1e-14, xtol=1e-14)
    assert bool(exact.converged) and bool(plain.converged) and bool(tight.converged)
    assert int(exact.num_steps) < int(plain.num_steps)
    # The default xtol is 1e-9. The last steps sit at the objective's round-off floor,
    # where a step can come out halved (a change of summation order in the handles' Gram
    # sums did that here: 4.6e-8, then 2.3e-8, then 3.2e-11): then one solve finds a step
    # below xtol, never more.
    assert sizes[-1] <= 1e-3 * sizes[0], sizes
    assert sum(s <= 1e-9 for s in sizes) <= 1 and sizes[-2] > 1e-9, sizes
    diag = float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices), axis=0)))
    moved = lambda s: np.asarray(rd.deform(model, s.transforms, jnp.asarray(mesh.vertices)))
    assert np.max(np.abs(moved(exact) - moved(plain))) <= 1e-5 * diag
    assert np.max(np.abs(moved(exact) - moved(tight))) <= 1e-8 * diag
    np.testing.assert_allclose(float(exact.energy), float(plain.energy), rtol=1e-8)
    np.testing.assert_allclose(float(exact.energy), float(tight.energy), rtol=1e-12)


def test_handle_groups_keep_connected_sets_whole(monkeypatch):
    """`handle_groups` puts every node under handles in exactly one group, never splits
    a connected set of nodes (nodes that share handles) of up to `MAX_HANDLE_BLOCK`, cuts
    larger ones, and packs small sets together."""
    import reddeform_jax._terms.cliques as constraints

    # Sets {0, 1, 2} (a chain), {5, 6} and {9} (a node under handles of its own).
    pairs = np.array([[0, 1], [1, 2], [0, 0], [5, 6], [9, 9]])
    nodes = np.array([0, 1, 2, 5, 6, 9])
    groups = constraints.handle_groups(pairs, nodes)
    assert groups.shape == (2, 3)
    as_sets = [set(g[g >= 0].tolist()) for g in groups]
    assert as_sets == [{0, 1, 2}, {5, 6, 9}]
    monkeypatch.setattr(constraints, "MAX_HANDLE_BLOCK", 2)
    monkeypatch.setattr(constraints, "MAX_HANDLE_GROUP", 2)
    groups = constraints.handle_groups(pairs, nodes)
    assert groups.shape == (3, 2)
    real = groups[groups >= 0]
    assert sorted(real.tolist()) == nodes.tolist()
    # The chain is cut between neighbours; {5, 6} stays whole.
    as_sets = [set(g[g >= 0].tolist()) for g in groups]
    assert {5, 6} in as_sets and ({0, 1} in as_sets or {1, 2} in as_sets)


@pytest.mark.slow
def test_grouped_handle_blocks(setup, monkeypatch):
    """With the nodes under handles cut into small groups (every node in exactly one,
    padding aside) the grouped preconditioner still lets PCG reach the exact solution."""
    import reddeform_jax._terms.cliques as constraints
    from reddeform_jax._linear.cg import normal_preconditioner

    model, moments, handles, pose, _ = setup
    monkeypatch.setattr(constraints, "MAX_HANDLE_BLOCK", 4)
    monkeypatch.setattr(constraints, "MAX_HANDLE_GROUP", 4)
    cliques = CliquePairs.from_indices(handles.binding.indices)
    handles = Handles(handles.sources, handles.targets, handles.binding, handles.weight, cliques)
    jac = BlockJacobian.build(
        moments, handles, model.nodes, pose, HandleGram.build(handles, model.nodes)
    )
    groups = np.asarray(jac.handle_block_nodes)
    under = np.asarray(handles.cliques.nodes)
    assert groups.shape[1] <= 4 and groups.shape[0] >= -(-len(under) // 4)
    real = groups[groups < model.num_nodes]
    assert sorted(real) == sorted(under)
    b = jnp.asarray(np.random.default_rng(5).normal(size=(model.num_nodes, 6)))
    out = pcg(jac.normal_mv, b, normal_preconditioner(jac), rtol=1e-10, max_steps=2000)
    exact = np.linalg.solve(np.asarray(jac.dense_normal()), np.asarray(b).reshape(-1))
    assert bool(out.converged)
    np.testing.assert_allclose(np.asarray(out.value).reshape(-1), exact, rtol=1e-6, atol=1e-8)


@pytest.mark.slow
def test_the_rest_preconditioner_changes_no_answer():
    """`prepare` gives gauss_newton the preconditioner of the rest pose, rotated along
    as the nodes turn; without it the first query builds one at the start (the descent's
    placeholder is "built at" no pose at all). Both reach the same minimiser."""
    import equinox as eqx

    import reddeform_jax._solvers.optimistix_gn as gn
    from reddeform_jax._app.demo import bar_scene

    scene = bar_scene(num_nodes=80, edge=0.25)
    sources = jnp.asarray(scene.mesh.vertices[scene.handle_indices])
    prepared = rd.prepare(scene.model, sources, linear_solver="cg")
    problem = prepared.problem.with_targets(jnp.asarray(scene.targets))
    assert problem.rest_preconditioner is not None
    bare = eqx.tree_at(lambda p: p.rest_preconditioner, problem, None)
    init = rd.RigidTransforms.identity(scene.model.num_nodes)
    options = prepared.spec.options
    with_rest, without = (gn.gauss_newton(p, init, options) for p in (problem, bare))
    assert bool(with_rest.converged) and bool(without.converged)
    for a, b in zip(jax.tree_util.tree_leaves(with_rest.transforms),
                    jax.tree_util.tree_leaves(without.transforms)):  # fmt: skip
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-8)
