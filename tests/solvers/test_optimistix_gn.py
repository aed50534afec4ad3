"""The structured Gauss–Newton loop's preconditioner upkeep: turned along with the nodes,
and rebuilt only once a share of the coupled pairs have turned against each other."""

import jax.numpy as jnp
import numpy as np
from helpers import turned_bar

import reddeform_jax as rd
from reddeform_jax._solvers.optimistix_gn import REBUILD_ANGLE, REBUILD_SHARE, is_stale


def _turn_about_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_a_preconditioner_is_stale_once_a_share_of_pairs_have_turned_apart():
    """A common turn of every node is no reason to rebuild, nor are a few pairs turned far
    apart (the edge of the handles at their fitted start); more than `REBUILD_SHARE` of
    the coupled pairs turned by more than `REBUILD_ANGLE` are."""
    _, model, src, _ = turned_bar()
    prepared = rd.prepare(model, src, linear_solver="cg")
    n = model.num_nodes
    jac = prepared.problem.jacobian(rd.RigidTransforms.identity(n))
    pairs = np.concatenate([np.stack(p[:2], 1) for p in (t.coupled() for t in jac.terms)
                            if p is not None])  # fmt: skip
    far = _turn_about_z(2 * REBUILD_ANGLE)

    def stale(turned_nodes, base=np.eye(3)):
        turn = np.broadcast_to(base, (n, 3, 3)).copy()
        turn[turned_nodes] = far @ base
        return bool(is_stale(jac, jnp.asarray(turn)))

    assert not stale([], _turn_about_z(3.0))  # every node turned alike
    # Turning nodes one at a time, the share of pairs turned apart crosses the threshold
    # exactly where the test changes its answer.
    order = np.random.default_rng(0).permutation(n)
    answers, shares = [], []
    for m in range(0, n // 2, 2):
        turned = np.zeros(n, bool)
        turned[order[:m]] = True
        shares.append(np.mean(turned[pairs[:, 0]] != turned[pairs[:, 1]]))
        answers.append(stale(order[:m]))
    shares, answers = np.array(shares), np.array(answers)
    assert not answers[0] and answers[-1]
    np.testing.assert_array_equal(answers, shares > REBUILD_SHARE)


def test_the_dense_path_takes_exact_newton_steps():
    """Two handles that pull a small sphere's model against each other leave a large
    residual at the minimiser, where Gauss–Newton converges linearly. The dense path
    (10 nodes) takes exact Newton steps like the PCG path, in about as many steps, far
    fewer than Gauss–Newton's, to the same minimiser."""
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=1)  # 42 vertices
    v = np.asarray(mesh.vertices)
    model = rd.ReducedModel.from_mesh(v, np.asarray(mesh.faces), num_nodes=10, seed=0)
    src = v[[0, 1, 2, 10, 11]]
    tg = src.copy()
    tg[:3, 2] += 0.25
    tg[3:] = [[0.1, 0.2, 0.3], [0.1, 0.3, 0.3]]
    solve = lambda **kw: rd.solve(model, src, tg, max_steps=200, **kw)
    dense, cg, plain = solve(), solve(linear_solver="cg"), solve(exact_hessian=False)
    assert rd.Auto().use_dense(10)
    assert all(bool(s.converged) for s in (dense, cg, plain))
    steps = int(dense.num_steps), int(cg.num_steps)
    assert abs(steps[0] - steps[1]) <= 0.25 * max(steps)  # chaotic: rounding moves a few
    assert 2 * int(dense.num_steps) < int(plain.num_steps)
    np.testing.assert_allclose(float(dense.energy), float(cg.energy), rtol=1e-12)
    assert float(dense.energy) <= float(plain.energy)


def test_a_budget_of_steps_keeps_the_iterate_and_solves_one_system_fewer(monkeypatch):
    """A fixed budget of steps (a fit's rounds) keeps the same iterate as a plain run of
    as many steps, without the last step's linear solve, whose direction no step takes."""
    import dataclasses

    import jax

    import reddeform_jax._solvers.optimistix_gn as gn
    from reddeform_jax._app.demo import bar_scene

    solves = []
    plain_solve = gn.solve_normal

    def counted(*args, **kwargs):
        jax.debug.callback(lambda: solves.append(1))
        return plain_solve(*args, **kwargs)

    monkeypatch.setattr(gn, "solve_normal", counted)
    scene = bar_scene(num_nodes=40, edge=0.25)
    sources = jnp.asarray(scene.mesh.vertices[scene.handle_indices])
    prepared = rd.prepare(scene.model, sources, linear_solver="cg", exact_hessian=False)
    problem = prepared.problem.with_targets(jnp.asarray(scene.targets))
    init = rd.RigidTransforms.identity(scene.model.num_nodes)
    counts, answers = [], []
    for budget in (False, True):
        options = dataclasses.replace(prepared.spec.options, max_steps=3, budget=budget)
        solves.clear()
        raw = gn.gauss_newton(problem, init, options)
        jax.block_until_ready(raw.transforms)
        counts.append(len(solves))
        answers.append(raw)
    assert counts == [3, 2]
    assert int(answers[0].num_steps) == int(answers[1].num_steps) == 3
    for a, b in zip(jax.tree_util.tree_leaves(answers[0].transforms),
                    jax.tree_util.tree_leaves(answers[1].transforms)):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
