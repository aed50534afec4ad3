"""The nearest-node search and the binding the ways users call `deform`: under `jax.jit`
(points and model closed over, or traced), `jax.vmap` and autodiff.

The structural tests read the program, not the clock: a jit closing over its points must
compile to the blend alone, and a traced search must be the host KD-tree callback, with no
`top_k` and no `(N, n)` array of distances anywhere.
"""

import re

import jax
import jax.extend.core as jcore
import jax.numpy as jnp
import numpy as np
import pytest

import reddeform_jax as rd
from reddeform_jax._geometry import neighbours as _neighbours
from reddeform_jax._weights import families as _weights

N_POINTS, N_NODES, K = 517, 37, 6  # N * n matches the size of no other array here


def _random(n, seed, scale=1.0):
    return np.random.default_rng(seed).uniform(-scale, scale, size=(n, 3))


def _transforms(n, seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4)) * np.array([1, 0.2, 0.2, 0.2])
    q[:, 0] = np.abs(q[:, 0]) + 1.0
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return rd.RigidTransforms(jnp.asarray(q), jnp.asarray(0.1 * rng.normal(size=(n, 3))))


def _eqns(jaxpr):
    """Every equation of ``jaxpr``, those of its sub-jaxprs (jit, cond, scan, ...) too."""
    for eqn in jaxpr.eqns:
        yield eqn
        for value in eqn.params.values():
            for item in value if isinstance(value, (tuple, list)) else (value,):
                if isinstance(item, jcore.ClosedJaxpr):
                    yield from _eqns(item.jaxpr)
                elif isinstance(item, jcore.Jaxpr):
                    yield from _eqns(item)


def _primitives(fn, *args) -> set:
    return {e.primitive.name for e in _eqns(jax.make_jaxpr(fn)(*args).jaxpr)}


def _jaxpr_sizes(fn, *args) -> set:
    """Element counts of every array an equation of ``fn``'s jaxpr produces."""
    return {
        int(np.prod(v.aval.shape))
        for e in _eqns(jax.make_jaxpr(fn)(*args).jaxpr)
        for v in e.outvars
        if hasattr(v.aval, "shape")
    }


def _lowered_sizes(text: str) -> set:
    """Element counts of every tensor type in a lowered (StableHLO) module."""
    return {
        int(np.prod([int(d) for d in m.split("x")]))
        for m in re.findall(r"tensor<((?:\d+x)+)[a-z]", text)
        for m in [m.rstrip("x")]
    }


@pytest.fixture(scope="module")
def cloud():
    pts = _random(N_POINTS, 0)
    # The untapered Gaussian binds exactly its K nearest nodes: these tests are about the
    # search, and K fixes the shapes they check.
    model = rd.ReducedModel.from_points(pts, num_nodes=N_NODES, k_support=K,
                                        weight=rd.Gaussian(cutoff=None))
    return model, pts


# --------------------------------------------------------------------------------------
# The search itself
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["callback", "brute_force", "auto"])
def test_traced_search_equals_the_kdtree(method):
    nodes, pts = _random(N_NODES, 1), _random(N_POINTS, 2, scale=1.5)
    expected = _neighbours.host_nearest(nodes, pts, K)
    got = jax.jit(lambda g, x: _weights.nearest_nodes(g, x, K, method=method))(
        jnp.asarray(nodes), jnp.asarray(pts)
    )
    assert got.dtype == jnp.int32
    np.testing.assert_array_equal(got, expected)


def test_concrete_inputs_are_searched_while_tracing():
    nodes, pts = jnp.asarray(_random(N_NODES, 1)), _random(N_POINTS, 2)
    seen = []

    def f(x):
        idx = _weights.nearest_nodes(nodes, pts, K)
        seen.append(isinstance(idx, jax.core.Tracer))
        return x + idx.sum()

    jax.jit(f)(1)
    assert seen == [False]
    prims = _primitives(lambda: _weights.nearest_nodes(nodes, pts, K))
    assert not prims & {"pure_callback", "top_k", "cond"}


def test_traced_search_on_cpu_is_the_callback_alone():
    nodes, pts = jnp.asarray(_random(N_NODES, 1)), jnp.asarray(_random(N_POINTS, 2))
    f = lambda x: _weights.nearest_nodes(nodes, x, K)
    assert "pure_callback" in _primitives(f, pts)
    assert "top_k" not in _primitives(f, pts)
    text = jax.jit(f).lower(pts).as_text()
    assert "python_cpu_callback" in text
    assert "top_k" not in text and "stablehlo.sort" not in text and "while" not in text
    assert N_POINTS * N_NODES not in _lowered_sizes(text)


def test_brute_force_blocks_and_never_sorts():
    nodes, pts = jnp.asarray(_random(300, 1)), jnp.asarray(_random(5000, 2))
    f = lambda x: _neighbours.blocked_nearest(nodes, x, 8)
    assert not _primitives(f, pts) & {"top_k", "sort"}
    assert max(_jaxpr_sizes(f, pts)) < 5000 * 300


def test_vmap_over_point_sets_is_one_host_query(monkeypatch):
    nodes = jnp.asarray(_random(N_NODES, 1))
    sets = jnp.asarray(np.stack([_random(N_POINTS, s) for s in range(3)]))
    calls = []
    real = _neighbours.host_nearest
    monkeypatch.setattr(_neighbours, "host_nearest", lambda *a: calls.append(1) or real(*a))
    got = jax.jit(jax.vmap(lambda x: _weights.nearest_nodes(nodes, x, K)))(sets)
    assert len(calls) == 1
    for i in range(3):
        np.testing.assert_array_equal(got[i], real(np.asarray(nodes), np.asarray(sets[i]), K))


def _node_and_point_sets():
    """Two node sets and three point sets: ``(nodes (2, n, 3), points (3, N, 3))``."""
    nodes = jnp.asarray(np.stack([_random(N_NODES, s) for s in range(2)]))
    pts = jnp.asarray(np.stack([_random(N_POINTS, 10 + s) for s in range(3)]))
    return nodes, pts


def _search(g, x):
    return _weights.nearest_nodes(g, x, K)


def test_vmap_over_node_sets():
    nodes, pts = _node_and_point_sets()
    by_nodes = jax.jit(jax.vmap(_search, in_axes=(0, None)))(nodes, pts[0])
    assert by_nodes.shape == (2, N_POINTS, K)
    for i in range(2):
        g = np.asarray(nodes[i])
        np.testing.assert_array_equal(by_nodes[i], _neighbours.host_nearest(g, pts[0], K))


def test_nested_vmap_over_node_and_point_sets():
    nodes, pts = _node_and_point_sets()
    both = jax.jit(jax.vmap(jax.vmap(_search, in_axes=(None, 0)), in_axes=(0, None)))(nodes, pts)
    assert both.shape == (2, 3, N_POINTS, K)
    for i in range(2):
        g = np.asarray(nodes[i])
        for j in range(3):
            np.testing.assert_array_equal(both[i, j], _neighbours.host_nearest(g, pts[j], K))


def test_a_repeated_query_is_answered_from_memory_and_a_new_one_is_not(monkeypatch):
    nodes = jnp.asarray(_random(N_NODES, 1))
    a, b = jnp.asarray(_random(N_POINTS, 2)), jnp.asarray(_random(N_POINTS, 3))
    calls = []
    real = _neighbours.host_nearest
    monkeypatch.setattr(_neighbours, "host_nearest", lambda *x: calls.append(1) or real(*x))
    f = jax.jit(lambda x: _weights.nearest_nodes(nodes, x, K))
    for x, queries in ((a, 1), (a, 1), (b, 2), (a, 3)):
        np.testing.assert_array_equal(f(x), real(np.asarray(nodes), np.asarray(x), K))
        assert len(calls) == queries


def test_new_points_against_the_same_nodes_reuse_their_tree(monkeypatch):
    """A fit's rounds: one target cloud, new points each round; the tree is built once
    and rebuilt for new nodes, and every answer is a fresh search's."""
    import scipy.spatial

    nodes, other = jnp.asarray(_random(N_NODES, 1)), jnp.asarray(_random(N_NODES, 4))
    built = []
    real = scipy.spatial.cKDTree
    monkeypatch.setattr(_neighbours.scipy.spatial, "cKDTree",
                        lambda x: built.append(1) or real(x))  # fmt: skip
    f = jax.jit(lambda g, x: _weights.nearest_nodes(g, x, K))
    for seed, g, trees in ((2, nodes, 1), (3, nodes, 1), (5, nodes, 1), (6, other, 2)):
        x = jnp.asarray(_random(N_POINTS, seed))
        expected = real(np.asarray(g)).query(np.asarray(x), k=K)[1]
        np.testing.assert_array_equal(f(g, x), expected)
        assert len(built) == trees


def test_bad_methods_are_refused():
    nodes, pts = jnp.asarray(_random(N_NODES, 1)), jnp.asarray(_random(10, 2))
    with pytest.raises(ValueError, match="method must be one of"):
        _weights.nearest_nodes(nodes, pts, K, method="octree")
    with pytest.raises(ValueError, match="concrete"):
        jax.jit(lambda x: _weights.nearest_nodes(nodes, x, K, method="kdtree"))(pts)
    with pytest.raises(ValueError, match="only 37"):
        _weights.nearest_nodes(nodes, pts, 38)


# --------------------------------------------------------------------------------------
# deform, the ways users call it
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("as_jax", [False, True], ids=["numpy", "jax"])
def test_jit_closing_over_the_points_compiles_the_blend_alone(cloud, as_jax):
    model, pts = cloud
    pts = jnp.asarray(pts) if as_jax else pts
    T = _transforms(model.num_nodes, 1)
    f = lambda T: rd.deform(model, T, pts)
    prims = _primitives(f, T)
    # No search and no weights (exp) in the program: the binding was made while tracing.
    assert not prims & {"top_k", "sort", "pure_callback", "cond", "exp"}
    assert N_POINTS * N_NODES not in _jaxpr_sizes(f, T)


@pytest.mark.parametrize("traced", ["points", "model", "both"])
def test_jit_with_traced_inputs_searches_by_callback(cloud, traced):
    model, pts = cloud
    T, x = _transforms(model.num_nodes, 1), jnp.asarray(pts)
    f = {
        "points": lambda T, m, x: rd.deform(model, T, x),
        "model": lambda T, m, x: rd.deform(m, T, pts),
        "both": lambda T, m, x: rd.deform(m, T, x),
    }[traced]
    prims = _primitives(f, T, model, x)
    assert "pure_callback" in prims and "top_k" not in prims
    text = jax.jit(f).lower(T, model, x).as_text()
    assert "top_k" not in text and "stablehlo.sort" not in text
    assert N_POINTS * N_NODES not in _lowered_sizes(text)


@pytest.mark.slow
def test_every_way_of_calling_deform_gives_the_same_binding_and_vertices(cloud):
    model, pts = cloud
    T, x = _transforms(model.num_nodes, 2), jnp.asarray(pts)
    b = model.bind(pts)
    expected = rd.deform(model, T, pts, binding=b)
    np.testing.assert_array_equal(jax.jit(lambda m, x: m.bind(x).indices)(model, x), b.indices)
    outs = [
        jax.jit(lambda T: rd.deform(model, T, pts))(T),
        jax.jit(lambda T: rd.deform(model, T, x))(T),
        jax.jit(lambda T, x: rd.deform(model, T, x))(T, x),
        jax.jit(lambda m, T: rd.deform(m, T, pts))(model, T),
        jax.jit(rd.deform)(model, T, x),
    ]
    for out in outs:
        np.testing.assert_allclose(out, expected, rtol=0, atol=1e-13)


def test_vmap_over_transforms_without_a_binding(cloud):
    model, pts = cloud
    sets = [_transforms(model.num_nodes, s) for s in range(3)]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *sets)
    by_T = jax.jit(jax.vmap(lambda T: rd.deform(model, T, pts)))(batch)
    for i in range(3):
        np.testing.assert_allclose(by_T[i], rd.deform(model, sets[i], pts), atol=1e-13)


def test_vmap_over_point_sets_without_a_binding(cloud):
    model, pts = cloud
    T = _transforms(model.num_nodes, 0)
    moved = jnp.asarray(np.stack([pts + 0.01 * s for s in range(3)]))
    by_x = jax.jit(jax.vmap(lambda x: rd.deform(model, T, x)))(moved)
    for i in range(3):
        np.testing.assert_allclose(by_x[i], rd.deform(model, T, moved[i]), atol=1e-13)


@pytest.fixture(scope="module")
def value_and_grads(cloud):
    """A loss through `deform` (the search inside it) and its gradient in the transforms,
    the points and the model, under jit and eagerly, and the same loss with the binding
    fixed (the search taken out): ``(jit, eager, fixed)``, each ``(value, grads)``."""
    model, pts = cloud
    T, x = _transforms(model.num_nodes, 3), jnp.asarray(pts)
    idx = model.bind(pts).indices

    def loss(T, x, m):
        return jnp.sum(jnp.sin(3.0 * rd.deform(m, T, x)))

    def fixed(T, x, m):
        b = _weights.bind(m.family, m.nodes, m.sigma, x, m.k_support, idx)
        return jnp.sum(jnp.sin(3.0 * rd.deform(m, T, x, binding=b)))

    vg = jax.value_and_grad(loss, argnums=(0, 1, 2))
    ref = jax.value_and_grad(fixed, argnums=(0, 1, 2))(T, x, model)
    return jax.jit(vg)(T, x, model), vg(T, x, model), ref


def _assert_same_value_and_grads(got, ref):
    (v, g), (v_ref, g_ref) = got, ref
    assert float(v) == pytest.approx(float(v_ref), rel=1e-13)
    leaves = jax.tree_util.tree_leaves
    assert len(leaves(g)) == len(leaves(g_ref))
    for a, r in zip(leaves(g), leaves(g_ref)):
        np.testing.assert_allclose(a, r, rtol=1e-11, atol=1e-11)


@pytest.mark.slow
def test_value_and_grad_under_jit_are_those_of_a_fixed_binding(value_and_grads):
    jitted, _, fixed = value_and_grads
    _assert_same_value_and_grads(jitted, fixed)


@pytest.mark.slow
def test_value_and_grad_eagerly_are_those_of_a_fixed_binding(value_and_grads):
    _, eager, fixed = value_and_grads
    _assert_same_value_and_grads(eager, fixed)


@pytest.mark.slow
def test_the_widths_get_a_gradient_through_deform(value_and_grads):
    (_, g_jit), _, _ = value_and_grads
    assert float(jnp.max(jnp.abs(g_jit[2].sigma))) > 0


def test_closed_over_points_outside_the_support_are_refused_while_tracing(cloud):
    model, _ = cloud
    far = np.full((4, 3), 100.0)
    with pytest.raises(ValueError, match="outside every node's support"):
        jax.jit(lambda T: rd.deform(model, T, far))(_transforms(model.num_nodes, 4))
