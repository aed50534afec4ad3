"""The terms core: point terms with weights and projectors against autodiff, and a problem
with an extra point-to-plane term solved by every structured solver."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from helpers import scattered_handles

import reddeform_jax as rd
from reddeform_jax._linear.cg import LinearSolverConfig
from reddeform_jax._linear.coarse import Clusters, CoarseLevel
from reddeform_jax._linear.jacobian import BlockJacobian, curvature
from reddeform_jax._solvers.common import SolverOptions
from reddeform_jax._solvers.problem import Problem, chart, sum_squares
from reddeform_jax._terms.cliques import CliquePairs
from reddeform_jax._terms.pairs import PairTerm
from reddeform_jax._terms.points import PointTerm
from reddeform_jax._weights.families import bind


@pytest.fixture(scope="module")
def setup():
    model, sources, targets, binding, pose = scattered_handles(12, 20, spread=0.2)
    rng = np.random.default_rng(1)
    normals = rng.normal(size=sources.shape)
    normals = jnp.asarray(normals / np.linalg.norm(normals, axis=1, keepdims=True))
    weights = jnp.asarray(rng.uniform(0.0, 2.0, len(sources))).at[3].set(0.0)
    return model, sources, targets, binding, normals, weights, pose


def _variants(setup):
    """Point terms: plain, weighted, point-to-plane (scalar and ``n n^T``), weighted and
    projected by a random ``(2, 3)`` matrix per point."""
    model, sources, targets, binding, normals, weights, _ = setup
    lam = jnp.asarray(7.0)
    rng = np.random.default_rng(1)
    general = jnp.asarray(rng.normal(size=(len(sources), 2, 3)))
    return {
        "plain": PointTerm(sources, targets, binding, lam),
        "weighted": PointTerm(sources, targets, binding, lam, point_weights=weights),
        "plane": PointTerm.point_to_plane(sources, targets, normals, binding, lam),
        "plane_nn": PointTerm.point_to_plane(sources, targets, normals, binding, lam,
                                             point_weights=weights, scalar=False),
        "projected": PointTerm(sources, targets, binding, lam, None, weights, general),
    }  # fmt: skip


POINT_TERMS = ["plain", "weighted", "plane", "plane_nn", "projected"]


@pytest.fixture(scope="module")
def autodiff_jacobian(setup):
    """``jax.jacfwd`` of a point term's residuals ``sqrt(lambda w) P (D(u) - t)`` under
    node-centred increments, `(L m, 6n)`, once per kind of term."""
    model, *_, pose = setup
    n = model.num_nodes

    @functools.cache
    def of(kind):
        term = _variants(setup)[kind]
        f = lambda d: term.residuals(model.nodes, pose.retract_exp(d.reshape(n, 6))).reshape(-1)
        return np.asarray(jax.jacfwd(f)(jnp.zeros(6 * n)))

    return of


@pytest.mark.parametrize("kind", POINT_TERMS)
def test_point_term_jacobian_blocks_equal_autodiff(setup, autodiff_jacobian, kind):
    """The hand-derived blocks, added into place, are ``jax.jacfwd`` of the residuals."""
    model, *_, pose = setup
    term = _variants(setup)[kind]
    n = model.num_nodes
    auto = autodiff_jacobian(kind)
    blocks = np.asarray(term.jacobian_blocks(model.nodes, pose))  # (L, K, m, 6)
    dense = np.zeros((blocks.shape[0], blocks.shape[2], n, 6))
    idx = np.asarray(term.indices)
    for kk in range(idx.shape[1]):
        np.add.at(dense, (np.arange(idx.shape[0]), slice(None), idx[:, kk]), blocks[:, kk])
    np.testing.assert_allclose(dense.reshape(auto.shape), auto, atol=1e-12)


@pytest.mark.parametrize("kind", POINT_TERMS)
def test_point_jacobian_products_are_those_of_the_autodiff_jacobian(setup, autodiff_jacobian,
                                                                     kind):
    """`PointJacobian`'s mv, rmv, normal_mv, block diagonal and entries (the products of a
    projected term from its rows, the others' from the arms)."""
    model, *_, pose = setup
    n = model.num_nodes
    auto = autodiff_jacobian(kind)
    term = _variants(setup)[kind]
    jac = term.jacobian(model.nodes, pose)
    assert (jac.rows is None) == (term.projector is None)
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(n, 6)))
    r = jnp.asarray(rng.normal(size=auto.shape[0]))
    m = auto.shape[0] // term.indices.shape[0]  # rows per point
    normal = auto.T @ auto
    np.testing.assert_allclose(np.asarray(jac.mv(x)).reshape(-1), auto @ np.ravel(x), atol=1e-11)
    np.testing.assert_allclose(np.ravel(jac.rmv(r.reshape(-1, m))), auto.T @ r,
                               atol=1e-11)  # fmt: skip
    np.testing.assert_allclose(np.ravel(jac.normal_mv(x)), normal @ np.ravel(x), atol=1e-11)
    diag = np.stack([normal[6 * i : 6 * i + 6, 6 * i : 6 * i + 6] for i in range(n)])
    np.testing.assert_allclose(np.asarray(jac.block_diagonal()), diag, atol=1e-11)
    rows, cols, b = (np.asarray(a) for a in jac.entries())
    assembled = np.zeros((n, n, 6, 6))
    np.add.at(assembled, (rows, cols), b)
    np.testing.assert_allclose(assembled.transpose(0, 2, 1, 3).reshape(6 * n, 6 * n), normal,
                               atol=1e-11)  # fmt: skip


def test_a_point_of_weight_zero_has_a_zero_residual(setup):
    model, sources, targets, binding, _, weights, pose = setup
    term = PointTerm(sources, targets, binding, jnp.asarray(7.0), point_weights=weights)
    assert np.all(np.asarray(term.residuals(model.nodes, pose))[3] == 0.0)


def test_the_gradient_in_the_point_weights_is_finite_at_a_weight_of_zero(setup):
    """No ``sqrt'(0)``."""
    model, sources, targets, binding, _, weights, pose = setup
    f = lambda w: jnp.sum(
        PointTerm(sources, targets, binding, jnp.asarray(7.0), point_weights=w).residuals(
            model.nodes, pose) ** 2
    )  # fmt: skip
    g = np.asarray(jax.grad(f)(weights))
    assert np.all(np.isfinite(g))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["weighted", "plane", "projected"])
def test_curvature_of_a_sum_with_point_terms_is_the_autodiff_hessian(setup, kind):
    """``J^T J + blockdiag(0, S)`` of the energy plus a point term equals the autodiff
    Hessian of ``|r|^2 / 2`` under the exponential update, far from a minimiser; the
    assembled normal matrix and the dense one agree with ``J^T J``."""
    model, *_, pose = setup
    n = model.num_nodes
    terms = (PairTerm(rd.energy_moments(model)), _variants(setup)[kind])
    jac = BlockJacobian.of_terms(terms, model.nodes, pose)

    def half(d):
        t = pose.retract_exp(d.reshape(n, 6))
        return 0.5 * sum(jnp.sum(term.residuals(model.nodes, t) ** 2) for term in terms)

    hess = np.asarray(jax.jit(jax.hessian(half))(jnp.zeros(6 * n)))
    res = tuple(term.residuals(model.nodes, pose) for term in terms)
    s = np.asarray(curvature(jac, res))
    mine = np.asarray(jac.dense_normal()).copy()
    x = jnp.asarray(np.random.default_rng(3).normal(size=(n, 6)))
    np.testing.assert_allclose(np.ravel(jac.assembled().mv(x)), mine @ np.ravel(x), atol=1e-10)
    for i in range(n):
        mine[6 * i + 3 : 6 * i + 6, 6 * i + 3 : 6 * i + 6] += s[i]
    assert np.max(np.abs(s)) > 1e-2
    np.testing.assert_allclose(mine, hess, atol=1e-10)


@pytest.mark.slow
def test_weighted_clique_route_gives_the_gradient_and_curvature(setup):
    """Weighted points with clique pairs take the Gram route (`PointTerm.prepared`): its
    normal products, gradient and curvature sums equal those summed over the points and
    autodiff's gradient."""
    model, sources, targets, binding, _, weights, pose = setup
    cliques = CliquePairs.from_indices(binding.indices)
    plain = PointTerm(sources, targets, binding, jnp.asarray(7.0), cliques, weights)
    summed = plain.prepared(model.nodes)
    assert summed.gram is not None and summed.target_moments is not None
    n = model.num_nodes
    jac, ref = summed.jacobian(model.nodes, pose), plain.jacobian(model.nodes, pose)
    x = jnp.asarray(np.random.default_rng(4).normal(size=(n, 6)))
    np.testing.assert_allclose(jac.normal_mv(x), ref.normal_mv(x), atol=1e-11)
    np.testing.assert_allclose(jac.block_diagonal(), ref.block_diagonal(), atol=1e-11)
    r = summed.residuals(model.nodes, pose)
    grad, sums = summed.gradient(model.nodes, pose, jac, r)
    auto = jax.grad(
        lambda d: 0.5 * jnp.sum(summed.residuals(model.nodes, pose.retract_exp(d)) ** 2)
    )(jnp.zeros((n, 6)))
    np.testing.assert_allclose(grad, auto, atol=1e-10)
    np.testing.assert_allclose(sums, ref.curvature_sums(r), atol=1e-10)


@pytest.mark.parametrize("kind", ["weighted", "plane", "projected", "pairs"])
def test_motion_gram_is_what_the_jacobian_sees_of_global_motions(setup, kind):
    """`AbstractTerm.motion_gram` equals ``|J m|^2`` computed by products with ``J`` for
    the six global rigid motions about the centroid."""
    model, *_, pose = setup
    term = PairTerm(rd.energy_moments(model)) if kind == "pairs" else _variants(setup)[kind]
    centres = model.nodes + pose.translation
    c = jnp.mean(centres, axis=0)
    eye = jnp.eye(3)
    n = model.num_nodes
    moves = [jnp.concatenate([jnp.broadcast_to(e, (n, 3)), jnp.zeros((n, 3))], 1) for e in eye]
    turns = [jnp.concatenate([jnp.cross(e, centres - c), jnp.broadcast_to(e, (n, 3))], 1)
             for e in eye]  # fmt: skip
    jac = term.jacobian(model.nodes, pose)
    seen = np.stack([np.ravel(jac.mv(m)) for m in moves + turns])
    gram = term.motion_gram(model.nodes, pose, term.residuals(model.nodes, pose), c)
    np.testing.assert_allclose(np.asarray(gram), seen @ seen.T, atol=1e-10)


def test_coarse_level_of_a_matrix_free_term(setup):
    """The coarse Jacobian of a sum with a matrix-free (projected) term is the Galerkin
    projection ``P^T J^T J P``."""
    model, *_, pose = setup
    terms = (PairTerm(rd.energy_moments(model)), _variants(setup)["plane"])
    jac = BlockJacobian.of_terms(terms, model.nodes, pose)
    clusters = Clusters.farthest_point(model.nodes, 3)
    level = CoarseLevel.build(clusters, model.nodes + pose.translation)
    p = np.asarray(jax.jacfwd(lambda xc: level.prolong(xc.reshape(3, 6)).reshape(-1))(
        jnp.zeros(18)))  # fmt: skip
    coarse = np.asarray(level.jacobian(jac).dense_normal())
    np.testing.assert_allclose(coarse, p.T @ np.asarray(jac.dense_normal()) @ p, atol=1e-10)


def _plane_problem(num_clusters=0):
    """A bar with its left end held by handles and each of its right end's points pulled
    onto the plane ``0.4`` above it (point-to-plane: free to slide in it)."""
    mesh = trimesh.creation.box(extents=[4.0, 1.0, 1.0]).subdivide().subdivide()
    pts = np.asarray(mesh.vertices)
    model = rd.ReducedModel.from_points(pts, num_nodes=24, seed=0)
    x = pts[:, 0]
    left, right = pts[x < -1.9], pts[x > 1.9]
    b = lambda p: bind(model.family, model.nodes, model.sigma, jnp.asarray(p), model.k_support)
    hb = b(left)
    handles = PointTerm(jnp.asarray(left), jnp.asarray(left), hb, jnp.asarray(1e4),
                        CliquePairs.from_indices(hb.indices))  # fmt: skip
    normals = jnp.broadcast_to(jnp.asarray([0.0, 1.0, 0.0]), right.shape)
    plane = PointTerm.point_to_plane(jnp.asarray(right), jnp.asarray(right + [0.0, 0.4, 0.0]),
                                     normals, b(right), jnp.asarray(1e4))  # fmt: skip
    problem = Problem.build(model.nodes, rd.energy_moments(model), handles, num_clusters,
                            model.sigma, extra=(plane,))  # fmt: skip
    return model, problem, right


@pytest.fixture(scope="module")
def plane_solves():
    """A bar problem with an extra point-to-plane term, solved by Gauss–Newton (PCG with the
    coarse level and the rest preconditioner, and dense), Levenberg–Marquardt and
    linearise–project; with one compiled residual and one compiled gradient for the four
    answers (eagerly, each would compile its operations)."""
    from reddeform_jax._solvers import optimistix_gn as gn
    from reddeform_jax._solvers.linearize_project import linearize_project

    model, problem, right = _plane_problem(num_clusters=3)
    init = rd.RigidTransforms.identity(model.num_nodes)
    cg = SolverOptions(max_steps=100, linear=LinearSolverConfig("cg", 1e-3, 300))
    dense = SolverOptions(max_steps=100, linear=LinearSolverConfig("cholesky"))
    runs = {
        "gauss_newton": gn.gauss_newton(problem.with_rest_preconditioner(), init, cg),
        "gauss_newton dense": gn.gauss_newton(problem, init, dense),
        "levenberg_marquardt": gn.levenberg_marquardt(problem, init, cg),
        "linearize_project": linearize_project(problem, init, cg),
    }
    residuals = jax.jit(lambda t: problem.residuals(t))
    gradient = jax.jit(jax.grad(
        lambda y, t: 0.5 * sum_squares(problem.residuals(chart(t, y)))))  # fmt: skip
    return model, problem, right, runs, residuals, gradient


@pytest.mark.slow
def test_every_solver_converges_with_a_plane_term(plane_solves):
    runs = plane_solves[3]
    for name, raw in runs.items():
        assert bool(raw.converged), name


@pytest.mark.slow
def test_a_plane_term_pulls_a_bar_end_onto_its_plane(plane_solves):
    """Every solver's answer lies on the plane, and the bar's end moved to it."""
    model, problem, right, runs, residuals, _ = plane_solves
    for name, raw in runs.items():
        plane = residuals(raw.transforms)[2]
        assert float(jnp.max(jnp.abs(plane))) / 1e2 < 1e-3, name  # n.(D(u) - t), normalised
    moved = rd.deform(model, problem.to_world(runs["gauss_newton"].transforms), right)
    np.testing.assert_allclose(np.asarray(moved)[:, 1] - right[:, 1], 0.4, atol=2e-3)


@pytest.mark.slow
def test_the_handles_hold_and_the_bar_bends_with_a_plane_term(plane_solves):
    """The left end stays on its handles while the energy's pairs are not at rest."""
    runs, residuals = plane_solves[3], plane_solves[4]
    for name, raw in runs.items():
        pairs, handles, _ = residuals(raw.transforms)
        assert float(jnp.max(jnp.abs(handles))) / 1e2 < 1e-3, name
        assert float(jnp.sum(pairs**2)) > 1e-6, name  # the bar did bend


@pytest.mark.slow
def test_the_minimiser_with_a_plane_term_is_stationary(plane_solves):
    """Autodiff's gradient of the objective vanishes at every solver's answer."""
    model, _, _, runs, _, gradient = plane_solves
    for name, raw in runs.items():
        grad = gradient(jnp.zeros((model.num_nodes, 6)), raw.transforms)
        assert float(jnp.max(jnp.abs(grad))) < 1e-6, name


@pytest.mark.slow
def test_every_solver_reaches_the_same_energy_with_a_plane_term(plane_solves):
    runs, residuals = plane_solves[3], plane_solves[4]
    energies = {name: float(sum_squares(residuals(raw.transforms))) for name, raw in runs.items()}
    ref = energies["gauss_newton dense"]
    for name, e in energies.items():
        np.testing.assert_allclose(e, ref, rtol=1e-6, err_msg=name)


@pytest.mark.parametrize("kind", ["weighted", "plane", "projected"])
@pytest.mark.parametrize("rows", [2**22, 100])
def test_dense_normal_of_a_point_term_is_jt_j(setup, kind, rows, monkeypatch):
    """`PointJacobian.dense_normal` (dense rows, multiplied; in one chunk and in chunks of
    a few points) against ``J^T J`` of ``J`` materialised by `jax.jacfwd` of its product,
    and against the blocks added into place (the default route)."""
    from reddeform_jax._terms import points
    from reddeform_jax._terms.term import AbstractTermJacobian

    monkeypatch.setattr(points, "DENSE_ROWS", rows)
    model, *_, pose = setup
    n = model.num_nodes
    jac = _variants(setup)[kind].jacobian(model.nodes, pose)
    dense = np.asarray(jac.dense_normal())
    j = np.asarray(jax.jacfwd(lambda x: jac.mv(x.reshape(n, 6)).reshape(-1))(jnp.zeros(6 * n)))
    np.testing.assert_allclose(dense, j.T @ j, atol=1e-10)
    np.testing.assert_allclose(dense, np.asarray(AbstractTermJacobian.dense_normal(jac)),
                               atol=1e-10)  # fmt: skip


@pytest.mark.parametrize("filled", [0, 1, 705, 706, 707, 5644, 5645, 45150])
def test_over_filled_takes_the_smallest_cut_that_holds_the_filled_rows(filled):
    """Of a table of 45,150 rows, the sizes are 45150, 5644, 706 (eighths, down to the
    first at most the floor of 4096); the branch taken is the smallest of them at least
    `filled`, also with `filled` traced."""
    from reddeform_jax._terms.term import filled_sizes, over_filled

    sizes = filled_sizes(45150)
    assert sizes == [45150, 5644, 706]
    want = min(s for s in sizes if s >= filled)
    pick = lambda f: over_filled(lambda s: jnp.int32(s), f, 45150)
    assert int(pick(jnp.int32(filled))) == want
    assert int(jax.jit(pick)(jnp.int32(filled))) == want
    assert int(over_filled(lambda s: jnp.int32(s), None, 45150)) == 45150
