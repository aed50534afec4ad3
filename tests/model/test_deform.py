"""The blend D(x) = sum_j phi_j(x) T_j(x): rest pose, rigid motions, jit/vmap/grad."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reddeform_jax as rd


def _cloud(n=150, seed=0):
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 3))


def _rotation(seed):
    a = np.random.default_rng(seed).normal(size=(3, 3))
    u, _, vt = np.linalg.svd(a)
    r = u @ vt
    return r if np.linalg.det(r) > 0 else -r


def _random_transforms(n, seed, scale=0.3):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4)) * np.array([1, scale, scale, scale])
    q[:, 0] = np.abs(q[:, 0]) + 1.0
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return rd.RigidTransforms(jnp.asarray(q), jnp.asarray(scale * rng.normal(size=(n, 3))))


@pytest.fixture(scope="module")
def setup():
    pts = _cloud()
    # K derived (the default Gaussian's supports are balls): a budget of 6 would cut them.
    return rd.ReducedModel.from_points(pts, num_nodes=20), jnp.asarray(pts)


@pytest.mark.parametrize("weight", rd.WEIGHT_FAMILIES)
def test_identity_is_the_rest_pose(weight):
    pts = _cloud()
    model = rd.ReducedModel.from_points(pts, num_nodes=20, weight=weight)
    out = np.asarray(rd.deform(model, rd.RigidTransforms.identity(model.num_nodes), pts))
    rel = np.max(np.abs(out - pts)) / np.max(np.abs(pts))
    assert rel <= 1e-12


@pytest.mark.parametrize("weight", rd.WEIGHT_FAMILIES)
def test_one_global_rigid_motion_moves_everything_rigidly(weight):
    pts = _cloud()
    model = rd.ReducedModel.from_points(pts, num_nodes=20, weight=weight)
    r, t = _rotation(1), np.array([0.3, -1.2, 2.0])
    T = rd.RigidTransforms.identity(model.num_nodes).left_compose_global(model.nodes, r, t)
    out = np.asarray(rd.deform(model, T, pts))
    np.testing.assert_allclose(out, pts @ r.T + t, rtol=0, atol=1e-10)


def test_left_composition_commutes_with_the_blend(setup):
    model, pts = setup
    T = _random_transforms(model.num_nodes, 2)
    r, t = _rotation(3), jnp.array([1.0, 2.0, 3.0])
    moved = rd.deform(model, T.left_compose_global(model.nodes, r, t), pts)
    np.testing.assert_allclose(moved, rd.deform(model, T, pts) @ r.T + t, atol=1e-10)


def test_matches_the_formula(setup):
    model, pts = setup
    T = _random_transforms(model.num_nodes, 4)
    b = model.bind(pts)
    r = np.asarray(T.rotation_matrix)
    g, tr = np.asarray(model.nodes), np.asarray(T.translation)
    idx, phi = np.asarray(b.indices), np.asarray(b.weights)
    x = np.asarray(pts)
    each = np.einsum("nkij,nkj->nki", r[idx], x[:, None] - g[idx]) + g[idx] + tr[idx]
    expected = np.einsum("nk,nki->ni", phi, each)
    np.testing.assert_allclose(np.asarray(rd.deform(model, T, pts)), expected, atol=1e-13)


def test_jit_matches_eager(setup):
    model, pts = setup
    T = _random_transforms(model.num_nodes, 5)
    np.testing.assert_allclose(
        jax.jit(rd.deform)(model, T, pts), rd.deform(model, T, pts), rtol=0, atol=1e-12
    )


def test_vmap_over_transform_sets(setup):
    model, pts = setup
    sets = [_random_transforms(model.num_nodes, s) for s in range(3)]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *sets)
    b = model.bind(pts)
    out = jax.vmap(lambda T: rd.deform(model, T, pts, binding=b))(batch)
    assert out.shape == (3,) + pts.shape
    for i, T in enumerate(sets):
        np.testing.assert_allclose(out[i], rd.deform(model, T, pts), atol=1e-12)


@pytest.mark.slow
def test_grad_matches_central_differences(setup):
    model, pts = setup
    T = _random_transforms(model.num_nodes, 6)
    goal = pts + 0.1
    b = model.bind(pts)

    def loss(translation, nodes):
        m = rd.ReducedModel(nodes, model.sigma, model._pairs, model.family, model.k_support,
                            model.k_neighbors, model.num_components)
        moved = rd.RigidTransforms(T.quat_wxyz, translation)
        return jnp.sum((rd.deform(m, moved, pts, binding=m.bind(pts)) - goal) ** 2)

    g_t, g_n = jax.grad(loss, argnums=(0, 1))(T.translation, model.nodes)
    assert np.all(np.isfinite(g_t)) and np.all(np.isfinite(g_n))
    rng = np.random.default_rng(0)
    for arg, grad in ((0, g_t), (1, g_n)):
        base = [T.translation, model.nodes]
        direction = jnp.asarray(rng.normal(size=base[arg].shape))
        h = 1e-6

        def shifted(s, arg=arg, base=base, direction=direction):
            args = list(base)
            args[arg] = args[arg] + s * direction
            return loss(*args)

        fd = (shifted(h) - shifted(-h)) / (2 * h)
        assert float(jnp.sum(grad * direction)) == pytest.approx(float(fd), rel=1e-6)
    del b


def test_grad_through_quaternions_and_points(setup):
    model, pts = setup
    T = _random_transforms(model.num_nodes, 7)
    b = model.bind(pts)
    f = lambda q: jnp.sum(jnp.sin(rd.deform(model, rd.RigidTransforms(q, T.translation), pts, b)))
    g = jax.grad(f)(T.quat_wxyz)
    d = jnp.asarray(np.random.default_rng(1).normal(size=g.shape))
    h = 1e-6
    fd = (f(T.quat_wxyz + h * d) - f(T.quat_wxyz - h * d)) / (2 * h)
    assert float(jnp.sum(g * d)) == pytest.approx(float(fd), rel=1e-6)


@pytest.mark.parametrize("perturbed", [("table",), ("phi",), ("rel",), ("table", "phi", "rel")])
def test_the_blends_tangent_rule_is_autodiff_of_the_blend(setup, perturbed):
    """The blend's hand-written tangents (`_mix`'s rule, products whose transposes are
    cheap) equal autodiff of its own forward pass, in forward and in reverse mode, for
    each input alone (the others held, symbolic zeros) and for all at once."""
    from reddeform_jax._model.deform import _mix

    model, pts = setup
    b = model.bind(pts)
    rng = np.random.default_rng(3)
    given = {"table": jnp.asarray(rng.normal(size=(model.num_nodes, 12))),
             "phi": b.weights, "rel": jnp.asarray(pts) - jnp.mean(model.nodes, axis=0)}

    def as_function(mix):
        def f(*args):
            full = dict(given, **dict(zip(perturbed, args)))
            return mix(full["table"], b.indices, full["phi"], full["rel"])
        return f

    args = tuple(given[name] for name in perturbed)
    tangents = tuple(jnp.asarray(rng.normal(size=a.shape)) for a in args)
    out, d_out = jax.jvp(as_function(_mix), args, tangents)
    ref, d_ref = jax.jvp(as_function(_mix.fun), args, tangents)
    np.testing.assert_allclose(out, ref, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(d_out, d_ref, rtol=1e-12, atol=1e-12)
    cotangent = jnp.asarray(rng.normal(size=out.shape))
    mine = jax.vjp(as_function(_mix), *args)[1](cotangent)
    theirs = jax.vjp(as_function(_mix.fun), *args)[1](cotangent)
    for a, c in zip(mine, theirs):
        np.testing.assert_allclose(a, c, rtol=1e-12, atol=1e-12)


def test_jacobians_of_deform_in_the_points_agree_forward_and_reverse(setup):
    """`jax.jacfwd` and `jax.jacrev` of `deform` in the points (binding included) agree,
    and match central differences along a random direction."""
    model, pts = setup
    T = _random_transforms(model.num_nodes, 8)
    x = jnp.asarray(pts[:5])
    f = lambda x: rd.deform(model, T, x)
    fwd, rev = jax.jacfwd(f)(x), jax.jacrev(f)(x)
    np.testing.assert_allclose(fwd, rev, rtol=1e-10, atol=1e-12)
    d = jnp.asarray(np.random.default_rng(2).normal(size=x.shape))
    h = 1e-6
    fd = (f(x + h * d) - f(x - h * d)) / (2 * h)
    np.testing.assert_allclose(jnp.einsum("naib,ib->na", fwd, d), fd, rtol=1e-6, atol=1e-8)


def test_wrong_number_of_transforms_is_refused(setup):
    model, pts = setup
    with pytest.raises(ValueError, match="transforms are for 3 nodes"):
        rd.deform(model, rd.RigidTransforms.identity(3), pts)


@pytest.mark.parametrize("bad", [np.zeros((4, 2)), np.full((4, 3), np.nan)])
def test_bad_points_are_refused(setup, bad):
    model, _ = setup
    with pytest.raises(ValueError, match="points"):
        rd.deform(model, rd.RigidTransforms.identity(model.num_nodes), bad)


def test_non_finite_transforms_are_refused(setup):
    model, pts = setup
    bad = rd.RigidTransforms(jnp.full((model.num_nodes, 4), jnp.nan),
                             jnp.zeros((model.num_nodes, 3)))
    with pytest.raises(ValueError, match="NaN or inf"):
        rd.deform(model, bad, pts)


def test_points_may_be_a_list(setup):
    model, pts = setup
    T = rd.RigidTransforms.identity(model.num_nodes)
    np.testing.assert_allclose(rd.deform(model, T, np.asarray(pts).tolist()), pts, atol=1e-12)


def _widened(model, sigma):
    import equinox as eqx

    return eqx.tree_at(lambda m: m.sigma, model, sigma)


def test_a_traced_deform_remembers_its_binding(setup, monkeypatch):
    """With traced points, or a traced model, a program binds once per content: called
    again with the same model and points it fetches the binding from the host; other
    points, or other widths, bind anew. Every call blends as the binding given would."""
    from reddeform_jax._geometry.remembered import Memo

    stores = []
    plain = Memo.store
    monkeypatch.setattr(Memo, "store", lambda self, *a: (stores.append(1), plain(self, *a)))
    model, pts = setup
    T = _random_transforms(model.num_nodes, 3)
    shifted = pts + 1e-3
    wider = _widened(model, 1.05 * model.sigma)
    expect = {id(m): {id(p): rd.deform(m, T, p, m.bind(p)) for p in (pts, shifted)}
              for m in (model, wider)}  # fmt: skip
    by_points = jax.jit(lambda x: rd.deform(model, T, x))
    by_model = jax.jit(lambda m: rd.deform(m, T, pts))
    calls = [(by_points, pts, model, pts), (by_points, pts, model, pts),
             (by_points, shifted, model, shifted), (by_points, shifted, model, shifted),
             (by_model, model, model, pts), (by_model, model, model, pts),
             (by_model, wider, wider, pts)]  # fmt: skip
    counts = []
    for fn, arg, m, p in calls:
        out = fn(arg)
        jax.effects_barrier()
        counts.append(len(stores))
        np.testing.assert_allclose(np.asarray(out), np.asarray(expect[id(m)][id(p)]),
                                   atol=1e-13)  # fmt: skip
    assert counts == [1, 1, 2, 2, 3, 3, 4]
    # A batch of point sets binds in the program, each as its own binding would.
    both = jax.jit(jax.vmap(lambda x: rd.deform(model, T, x)))(jnp.stack([pts, shifted]))
    jax.effects_barrier()
    assert len(stores) == 4
    for out, p in zip(both, (pts, shifted)):
        np.testing.assert_allclose(np.asarray(out), np.asarray(expect[id(model)][id(p)]),
                                   atol=1e-13)  # fmt: skip


def test_a_traced_deform_is_differentiated_through_its_weights(setup):
    """The remembered binding's derivatives are the binding's own: the gradient of a
    traced deform w.r.t. the points and the widths matches central differences."""
    model, pts = setup
    T = _random_transforms(model.num_nodes, 5)
    loss = jax.jit(lambda x, s: jnp.sum(jnp.sin(rd.deform(_widened(model, s), T, x))))
    gx, gs = jax.grad(loss, argnums=(0, 1))(pts, model.sigma)
    rng = np.random.default_rng(2)
    dx, ds = rng.normal(size=pts.shape), rng.normal(size=model.sigma.shape)
    h = 1e-6
    fd = (loss(pts + h * dx, model.sigma + h * ds)
          - loss(pts - h * dx, model.sigma - h * ds)) / (2 * h)  # fmt: skip
    assert float(jnp.sum(gx * dx) + jnp.sum(gs * ds)) == pytest.approx(float(fd), rel=1e-6)
