"""ReducedModel construction: determinism, the energy graph, and bad input."""

import functools

import numpy as np
import pytest

import reddeform_jax as rd


def _cloud(n=200, seed=0):
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 3))


@functools.cache
def _fifteen_nodes():
    return rd.ReducedModel.from_points(_cloud(), num_nodes=15)


def test_a_model_has_the_nodes_it_was_asked_for_and_a_width_each():
    model = _fifteen_nodes()
    assert model.nodes.shape == (15, 3) and model.sigma.shape == (15,)
    assert model.num_nodes == 15


def test_the_pairs_are_a_table_of_two_columns():
    pairs = _fifteen_nodes().pairs
    assert pairs.ndim == 2 and pairs.shape[1] == 2


def test_the_widths_are_positive():
    assert np.all(np.asarray(_fifteen_nodes().sigma) > 0)


@pytest.mark.parametrize("sampling", ["farthest_point", "voxel"])
def test_sampling_is_deterministic_for_a_seed(sampling):
    pts = _cloud()
    a = rd.ReducedModel.from_points(pts, num_nodes=12, seed=3, sampling=sampling)
    b = rd.ReducedModel.from_points(pts, num_nodes=12, seed=3, sampling=sampling)
    np.testing.assert_array_equal(np.asarray(a.nodes), np.asarray(b.nodes))
    np.testing.assert_array_equal(np.asarray(a.sigma), np.asarray(b.sigma))
    np.testing.assert_array_equal(a.pairs, b.pairs)


def test_nodes_are_input_points():
    pts = _cloud()
    model = rd.ReducedModel.from_points(pts, num_nodes=12)
    d = np.min(np.linalg.norm(np.asarray(model.nodes)[:, None] - pts[None], axis=-1), axis=1)
    np.testing.assert_array_equal(d, 0.0)


@functools.cache
def _graph_model(weight):
    return rd.ReducedModel.from_points(_cloud(), num_nodes=25, weight=weight, k_neighbors=5)


@pytest.mark.parametrize("weight", rd.WEIGHT_FAMILIES)
def test_graph_is_symmetric_without_duplicates(weight):
    model = _graph_model(weight)
    pairs = model.pairs
    n = model.num_nodes
    assert len(pairs) > 0
    assert np.all(pairs[:, 0] < pairs[:, 1]), "pairs are written j < k (no self loops)"
    assert np.all((pairs >= 0) & (pairs < n))
    assert len(np.unique(pairs, axis=0)) == len(pairs), "no duplicate pairs"
    adj = np.zeros((n, n), dtype=bool)
    adj[pairs[:, 0], pairs[:, 1]] = True
    sym = adj | adj.T
    assert np.array_equal(sym, sym.T)


@pytest.mark.parametrize("weight", [w for w in rd.WEIGHT_FAMILIES if w != "cells"])
def test_every_node_is_joined_to_its_k_nearest(weight):
    """The graph is the symmetric union of each node's k nearest (the cells' is the grid's)."""
    model = _graph_model(weight)
    pairs, n = model.pairs, model.num_nodes
    adj = np.zeros((n, n), dtype=bool)
    adj[pairs[:, 0], pairs[:, 1]] = True
    sym = adj | adj.T
    nodes = np.asarray(model.nodes)
    d = np.linalg.norm(nodes[:, None] - nodes[None], axis=-1)
    nearest = np.argsort(d, axis=1)[:, 1:6]
    for j in range(n):
        assert sym[j, nearest[j]].all()


def test_model_is_a_pytree_with_differentiable_fields():
    import jax

    model = rd.ReducedModel.from_points(_cloud(), num_nodes=10)
    leaves = jax.tree_util.tree_leaves(model)
    assert len(leaves) == 2  # nodes and sigma; the graph is static structure


BAD_INPUTS = [
    (dict(points=np.zeros((10, 2))), ValueError, r"shape \(N, 3\)"),
    (dict(points=np.zeros((10, 3, 1))), ValueError, r"shape \(N, 3\)"),
    (dict(points=np.zeros((0, 3))), ValueError, "empty"),
    (dict(points="abc"), (ValueError, TypeError), "points"),
    (dict(num_nodes=0), ValueError, "num_nodes must be positive"),
    (dict(num_nodes=-3), ValueError, "num_nodes must be positive"),
    (dict(num_nodes=201), ValueError, "distinct points"),
    (dict(num_nodes=2.5), TypeError, "num_nodes must be an integer"),
    (dict(k_support=0), ValueError, "k_support"),
    (dict(k_neighbors=0), ValueError, "k_neighbors"),
    (dict(weight="bogus"), ValueError, "weight must be one of"),
    (dict(sampling="bogus"), ValueError, "sampling must be one of"),
    (dict(sigma=0.0), ValueError, "positive"),
    (dict(sigma=-1.0), ValueError, "positive"),
    (dict(sigma=np.nan), ValueError, "positive"),
    (dict(width_scale=0.0), ValueError, "width_scale"),
]


@pytest.mark.parametrize("kwargs, error, message", BAD_INPUTS)
def test_bad_input_is_refused_with_a_named_error(kwargs, error, message):
    args = dict(points=_cloud(), num_nodes=10)
    args.update(kwargs)
    with pytest.raises(error, match=message):
        rd.ReducedModel.from_points(**args)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_points_are_refused(bad):
    pts = _cloud()
    pts[7, 1] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        rd.ReducedModel.from_points(pts, num_nodes=10)


def test_num_nodes_counts_distinct_points():
    pts = np.repeat(_cloud(5), 4, axis=0)  # 20 points, 5 distinct
    rd.ReducedModel.from_points(pts, num_nodes=5, k_neighbors=2)
    with pytest.raises(ValueError, match=r"exceeds the number of distinct points \(5\)"):
        rd.ReducedModel.from_points(pts, num_nodes=6)


@pytest.mark.parametrize("weight", ["wendland", "cells"])
def test_points_outside_every_support_are_refused(weight):
    pts = _cloud()
    model = rd.ReducedModel.from_points(pts, num_nodes=10, weight=weight)
    far = np.array([[50.0, 50.0, 50.0], [0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="outside every node's support"):
        model.bind(far)
    with pytest.raises(ValueError, match="outside every node's support"):
        rd.deform(model, rd.RigidTransforms.identity(model.num_nodes), far)


def test_embedded_weights_bind_points_far_from_every_node():
    """Sumner's weights reach to the (K+1)-th node: no point is outside them."""
    model = rd.ReducedModel.from_points(_cloud(), num_nodes=10, weight="embedded")
    model.bind(np.array([[50.0, 50.0, 50.0], [0.0, 0.0, 0.0]]))


def test_outside_support_at_construction():
    pts = _cloud()
    with pytest.raises(ValueError, match="outside every node's support"):
        rd.ReducedModel.from_points(pts, num_nodes=10, weight="wendland", sigma=1e-3)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [(dict(sigma=np.ones(3)), ValueError, r"sigma must be a scalar or have shape \(10,\)"),
     (dict(sigma=np.ones((10, 2))), ValueError, "sigma must be a scalar"),
     (dict(sigma="wide"), TypeError, "sigma must be a number"),
     (dict(seed=-1), ValueError, "seed must be a non-negative integer"),
     (dict(seed=1.5), ValueError, "seed must be a non-negative integer")],
)
def test_bad_sigma_and_seed(kwargs, error, message):
    with pytest.raises(error, match=message):
        rd.ReducedModel.from_points(_cloud(), num_nodes=10, **kwargs)


@pytest.mark.parametrize("weight", ["gaussian", "wendland", "embedded", "cells"])
def test_a_one_node_model_binds_every_point(weight):
    # Sumner's d_max had no (K+1)-th node to use: zero at the node itself, so a one-node
    # embedded model refused its own points as "outside every support".
    pts = np.random.default_rng(0).normal(size=(50, 3))
    model = rd.ReducedModel.from_points(pts, 1, weight=weight)
    weights = np.asarray(model.bind(pts).weights)
    assert np.all(np.isfinite(weights))
    np.testing.assert_allclose(weights.sum(axis=1), 1.0)
