"""Hand-derived derivatives (constraint term, pair terms, normal equations) vs autodiff."""

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
import trimesh
from helpers import scattered_handles

import reddeform_jax as rd
from reddeform_jax._linear.cg import LinearSolverConfig, block_jacobi, pcg, solve_normal
from reddeform_jax._linear.jacobian import BlockJacobian, pair_jacobian_blocks
from reddeform_jax._terms.handles import (
    CliquePairs,
    Handles,
    constraint_jacobian_blocks,
    constraint_residuals,
    paper_identity_gradients,
)


@pytest.fixture(scope="module")
def setup():
    model, sources, targets, binding, pose = scattered_handles(12, 25, spread=0.1)
    handles = Handles(
        sources, targets, binding, jnp.asarray(7.0), CliquePairs.from_indices(binding.indices)
    )
    return model, handles, pose


def _node_increment(pose, nodes, d, frame):
    """Exact rigid left increment: node-centred about p_j, or about the world origin."""
    inc = d.reshape(-1, 6)
    if frame == "node":
        return pose.retract_exp(inc)
    # world frame: T -> (x -> exp(c) T(x) + cbar): R <- exp(c) R, p <- exp(c) p + cbar
    with jax.numpy_dtype_promotion("standard"):  # jaxlie's tables are integer arrays
        rot = jaxlie.SO3.exp(inc[:, 3:])
        p = nodes + pose.translation
        new_p = jax.vmap(lambda r, x: r @ x)(rot, p) + inc[:, :3]
        q = jax.vmap(lambda r, q: (r @ jaxlie.SO3(q)).wxyz)(rot, pose.quat_wxyz)
    return rd.RigidTransforms(q, new_p - nodes)


@pytest.mark.slow
@pytest.mark.parametrize("frame", ["node", "world"])
def test_constraint_jacobian_equals_autodiff(setup, frame):
    model, handles, pose = setup
    n = model.num_nodes
    f = lambda d: constraint_residuals(
        handles, model.nodes, _node_increment(pose, model.nodes, d, frame)
    ).reshape(-1)
    auto = jax.jacfwd(f)(jnp.zeros(6 * n)).reshape(-1, 3, n, 6)
    blocks = constraint_jacobian_blocks(handles, model.nodes, pose, frame=frame)
    dense = jnp.zeros_like(auto)
    idx = handles.indices
    for kk in range(idx.shape[1]):
        dense = dense.at[jnp.arange(idx.shape[0]), :, idx[:, kk]].add(blocks[:, kk])
    np.testing.assert_allclose(np.asarray(dense), np.asarray(auto), atol=1e-12)


@pytest.mark.slow
def _paper_identity_gradient(handles, n):
    """`(n, 6)` the paper's gradient of the constraint term at the identity, per node."""
    d_cbar, d_c = paper_identity_gradients(handles)
    idx = handles.indices.reshape(-1)
    expect = jnp.zeros((n, 6))
    return expect.at[idx, :3].add(d_cbar.reshape(-1, 3)).at[idx, 3:].add(d_c.reshape(-1, 3))


def test_constraint_gradient_reduces_to_the_paper_at_identity(setup):
    """At the identity, d/dcbar_j = -2 w_j (u' - D(u)) and d/dc_j = -2 w_j u x (u' - D(u))."""
    model, handles, _ = setup
    n = model.num_nodes
    ident = rd.RigidTransforms.identity(n)
    lam = handles.weight

    def objective(d):
        t = _node_increment(ident, model.nodes, d, "world")
        return jnp.sum(constraint_residuals(handles, model.nodes, t) ** 2) / lam

    grad = jax.grad(objective)(jnp.zeros(6 * n)).reshape(n, 6)
    expect = _paper_identity_gradient(handles, n)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(expect), atol=1e-12)


def test_the_world_frame_blocks_give_the_papers_gradient_at_identity(setup):
    """The hand-derived world-frame blocks: ``2 J^T r / lambda`` is the paper's gradient."""
    model, handles, _ = setup
    n = model.num_nodes
    ident = rd.RigidTransforms.identity(n)
    lam = handles.weight
    blocks = constraint_jacobian_blocks(handles, model.nodes, ident, frame="world")
    r = constraint_residuals(handles, model.nodes, ident)
    via_blocks = (
        jnp.zeros((n, 6)).at[handles.indices].add(2 * jnp.einsum("lkab,la->lkb", blocks, r) / lam)
    )
    expect = _paper_identity_gradient(handles, n)
    np.testing.assert_allclose(np.asarray(via_blocks), np.asarray(expect), atol=1e-12)


@pytest.mark.slow
def test_pair_jacobian_equals_autodiff(setup):
    model, _, pose = setup
    moments = rd.energy_moments(model)
    n = model.num_nodes
    f = lambda d: rd.pair_residuals(moments, model.nodes, pose.retract_exp(d.reshape(-1, 6)))
    auto = jax.jacfwd(f)(jnp.zeros(6 * n)).reshape(-1, 12, n, 6)
    bj, bk = pair_jacobian_blocks(moments, model.nodes, pose)
    t = jnp.arange(moments.num_terms)
    dense = jnp.zeros_like(auto).at[t, :, moments.j].add(bj).at[t, :, moments.k].add(bk)
    np.testing.assert_allclose(np.asarray(dense), np.asarray(auto), atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("with_cliques", [True, False])
def test_block_jacobian_products(setup, with_cliques):
    model, handles, pose = setup
    if not with_cliques:
        handles = Handles(handles.sources, handles.targets, handles.binding, handles.weight)
    from reddeform_jax._terms.handles import HandleGram

    gram = HandleGram.build(handles, model.nodes) if with_cliques else None
    moments = rd.energy_moments(model)
    jac = BlockJacobian.build(moments, handles, model.nodes, pose, gram)
    n = model.num_nodes

    def residual(d):
        t = pose.retract_exp(d.reshape(-1, 6))
        return jnp.concatenate(
            [
                rd.pair_residuals(moments, model.nodes, t).reshape(-1),
                constraint_residuals(handles, model.nodes, t).reshape(-1),
            ]
        )

    full = jax.jacfwd(residual)(jnp.zeros(6 * n))
    normal = full.T @ full
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(n, 6)))
    np.testing.assert_allclose(
        np.asarray(jac.normal_mv(x)).reshape(-1), np.asarray(normal @ x.reshape(-1)), atol=1e-11
    )
    np.testing.assert_allclose(
        np.asarray(jac.assembled().mv(x)).reshape(-1), np.asarray(normal @ x.reshape(-1)),
        atol=1e-11,
    )
    r = jnp.asarray(rng.normal(size=full.shape[0]))
    split = (
        r[: moments.num_terms * 12].reshape(-1, 12),
        r[moments.num_terms * 12 :].reshape(-1, 3),
    )
    np.testing.assert_allclose(
        np.asarray(jac.rmv(split)).reshape(-1), np.asarray(full.T @ r), atol=1e-11
    )
    diag = np.stack([normal[6 * i : 6 * i + 6, 6 * i : 6 * i + 6] for i in range(n)])
    np.testing.assert_allclose(np.asarray(jac.block_diagonal()), diag, atol=1e-11)
    np.testing.assert_allclose(np.asarray(jac.dense_normal()), np.asarray(normal), atol=1e-11)


@pytest.mark.slow
def test_pcg_and_cholesky_solve_the_normal_equations(setup):
    model, handles, pose = setup
    jac = BlockJacobian.build(rd.energy_moments(model), handles, model.nodes, pose)
    b = jnp.asarray(np.random.default_rng(2).normal(size=(model.num_nodes, 6)))
    exact = np.linalg.solve(np.asarray(jac.dense_normal()) + 1e-3 * np.eye(b.size), b.reshape(-1))
    for method in ("cg", "cholesky"):
        sol = solve_normal(jac, b, 1e-3, LinearSolverConfig(method, 1e-12, 5000))
        assert bool(sol.converged)
        np.testing.assert_allclose(np.asarray(sol.value).reshape(-1), exact, rtol=1e-8, atol=1e-9)
    # an unreachable tolerance within few steps is reported, not raised
    out = pcg(jac.normal_mv, b, block_jacobi(jac.block_diagonal()), rtol=1e-14, max_steps=2)
    assert not bool(out.converged) and int(out.num_steps) == 2


def test_projection_angle_is_atan(setup):
    omega = jnp.asarray(np.random.default_rng(3).normal(size=(50, 3)) * 5)
    q = rd.project_twist(omega)
    angle = 2 * jnp.arctan2(jnp.linalg.norm(q[:, 1:], axis=-1), q[:, 0])
    np.testing.assert_allclose(
        np.asarray(angle), np.arctan(np.linalg.norm(omega, axis=-1)), rtol=1e-12
    )


@pytest.mark.parametrize(
    "phi", [[0.0, 0.0, 0.0], [1e-5, -2e-5, 1e-5], [0.7, -1.2, 0.4], [2.5, 1.0, -1.5]]
)
@pytest.mark.slow
def test_chart_left_jacobian_inverse(phi):
    from reddeform_jax._geometry.rigid import so3_left_jacobian_inverse

    phi = jnp.asarray(phi)
    f = lambda d: (jaxlie.SO3.exp(phi + d) @ jaxlie.SO3.exp(phi).inverse()).log()
    with jax.numpy_dtype_promotion("standard"):  # jaxlie's tables are integer arrays
        left = jax.jacfwd(f)(jnp.zeros(3))
    np.testing.assert_allclose(
        np.asarray(so3_left_jacobian_inverse(phi) @ left), np.eye(3), atol=1e-9
    )
    grad = jax.grad(lambda p: jnp.sum(so3_left_jacobian_inverse(p)))(phi)
    assert np.all(np.isfinite(np.asarray(grad)))


@pytest.mark.slow
def test_handle_block_preconditioner_absorbs_stiff_handles(setup):
    """With a stiff constraint the exact handle block keeps PCG short; block Jacobi alone
    needs many more iterations for the same tolerance."""
    from reddeform_jax._linear.cg import normal_preconditioner
    from reddeform_jax._terms.handles import HandleGram

    model, handles, pose = setup
    stiff = Handles(
        handles.sources, handles.targets, handles.binding, jnp.asarray(1e6), handles.cliques
    )
    jac = BlockJacobian.build(
        rd.energy_moments(model), stiff, model.nodes, pose, HandleGram.build(stiff, model.nodes)
    )
    b = jnp.asarray(np.random.default_rng(4).normal(size=(model.num_nodes, 6)))
    with_block = pcg(jac.normal_mv, b, normal_preconditioner(jac), rtol=1e-8, max_steps=2000)
    plain = pcg(jac.normal_mv, b, block_jacobi(jac.block_diagonal()), rtol=1e-8, max_steps=2000)
    assert bool(with_block.converged) and bool(plain.converged)
    assert int(with_block.num_steps) * 2 <= int(plain.num_steps)
    exact = np.linalg.solve(np.asarray(jac.dense_normal()), np.asarray(b).reshape(-1))
    np.testing.assert_allclose(np.asarray(with_block.value).reshape(-1), exact, rtol=1e-5)


@pytest.mark.slow
def test_rotated_preconditioner_follows_a_global_rigid_motion(setup):
    """Under one rigid motion of the whole shape no pair of nodes turns against another,
    so the rest pose's preconditioner, rotated along, is the one built at the moved pose
    (block Jacobi, the exact handle blocks and the coarse level alike); at a deformed
    pose it is only close, and PCG still reaches the exact solution."""
    from reddeform_jax._linear.cg import normal_preconditioner, rotated_preconditioner
    from reddeform_jax._linear.coarse import Clusters, CoarseLevel
    from reddeform_jax._terms.handles import HandleGram

    model, handles, pose = setup
    gram = HandleGram.build(handles, model.nodes)
    clusters = Clusters.farthest_point(model.nodes, 3)
    moments = rd.energy_moments(model)
    jac_at = lambda t: BlockJacobian.build(
        moments, handles, model.nodes, t, gram,
        CoarseLevel.build(clusters, model.nodes + t.translation),
    )  # fmt: skip
    rest = rd.RigidTransforms.identity(model.num_nodes)
    rotation = np.asarray(jaxlie.SO3.exp(jnp.asarray([0.9, -1.7, 0.4])).as_matrix())
    moved = rest.left_compose_global(model.nodes, rotation, jnp.asarray([2.0, -1.0, 0.5]))
    turn = jnp.broadcast_to(jnp.asarray(rotation), (model.num_nodes, 3, 3))
    working = lambda jac: normal_preconditioner(jac, 0.0, "working")  # inverses to round-off
    rotated = rotated_preconditioner(working(jac_at(rest)), turn)

    b = jnp.asarray(np.random.default_rng(5).normal(size=(model.num_nodes, 6)))
    built = np.asarray(working(jac_at(moved))(b))
    np.testing.assert_allclose(
        np.asarray(rotated(b)), built, rtol=1e-9, atol=1e-9 * np.max(np.abs(built))
    )

    turn = pose.rotation_matrix  # every node turned its own way: an approximation only
    jac = jac_at(pose)
    sol = pcg(jac.normal_mv, b, rotated_preconditioner(working(jac_at(rest)), turn),
              rtol=1e-10, max_steps=2000)  # fmt: skip
    exact = np.linalg.solve(np.asarray(jac.dense_normal()), np.asarray(b).reshape(-1))
    assert bool(sol.converged)
    np.testing.assert_allclose(np.asarray(sol.value).reshape(-1), exact, rtol=1e-6)


@pytest.mark.slow
def test_handle_sums_give_the_handles_gradient_and_curvature():
    """`Problem.gradient` takes the handles' part of ``J^T r`` and of the curvature from
    the Gram blocks and the targets' moments (`handle_sums`), not from the handle
    residuals: it equals autodiff's gradient of the objective, and its curvature sums
    equal those summed over the handles, at a deformed pose with targets replaced by
    `with_targets` (which must refresh the moments)."""
    from reddeform_jax._linear.jacobian import curvature
    from reddeform_jax._solvers.problem import chart, sum_squares

    mesh = trimesh.creation.box(extents=[3.0, 1.0, 1.0]).subdivide().subdivide()
    pts = np.asarray(mesh.vertices)
    model = rd.ReducedModel.from_points(pts, num_nodes=30, seed=0)
    rng = np.random.default_rng(3)
    sources = jnp.asarray(pts[np.abs(pts[:, 0]) > 1.2])
    prepared = rd.prepare(model, sources, linear_solver="cg")
    targets = sources + jnp.asarray(rng.normal(size=sources.shape) * 0.2)
    problem = prepared.problem.with_targets(targets)
    assert problem.gram is not None
    pose = rd.RigidTransforms.identity(model.num_nodes).retract_exp(
        jnp.asarray(rng.normal(size=(model.num_nodes, 6)) * 0.4)
    )
    jac, res = problem.jacobian(pose), problem.residuals(pose)
    grad, handle_turn = problem.gradient(jac, pose, res)
    y0 = jnp.zeros((model.num_nodes, 6))
    auto = jax.grad(lambda y: 0.5 * sum_squares(problem.residuals(chart(pose, y))))(y0)
    np.testing.assert_allclose(grad, auto, rtol=1e-10, atol=1e-12 * np.max(np.abs(auto)))
    summed = curvature(jac, res)
    np.testing.assert_allclose(curvature(jac, res, handle_turn), summed, rtol=1e-10,
                               atol=1e-12 * np.max(np.abs(summed)))  # fmt: skip
