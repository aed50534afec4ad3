"""Weight families and the sparse binding: partition of unity, support, shapes."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import reddeform_jax as rd


def _cloud(n=300, seed=0):
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 3))


@pytest.mark.parametrize("weight", rd.WEIGHT_FAMILIES)
def test_partition_of_unity(weight):
    pts = _cloud()
    # K is the family's own (derived for ball supports): a budget of 6 would cut these.
    model = rd.ReducedModel.from_points(pts, num_nodes=20, weight=weight)
    b = model.bind(pts)
    k = b.indices.shape[1]
    assert b.indices.shape == b.weights.shape == (len(pts), k)
    w = np.asarray(b.weights)
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, rtol=0, atol=1e-14)
    assert np.all(np.asarray(b.raw_sum) > 0)


def test_binding_is_nearest_first():
    """Each row holds its nodes of positive weight nearest first, then nodes of weight 0."""
    pts = _cloud()
    model = rd.ReducedModel.from_points(pts, num_nodes=20)
    b = model.bind(pts)
    nodes = np.asarray(model.nodes)
    d = np.linalg.norm(pts[:, None, :] - nodes[np.asarray(b.indices)], axis=-1)
    positive = np.asarray(b.weights) > 0
    assert np.all(positive[:, :-1] | ~positive[:, 1:])  # no positive after a zero
    step = np.diff(d, axis=1)
    assert np.all((step >= -1e-12) | ~positive[:, 1:])
    nearest = np.argmin(np.linalg.norm(pts[:, None] - nodes[None], axis=-1), axis=1)
    np.testing.assert_array_equal(np.asarray(b.indices)[:, 0], nearest)


def test_a_concrete_binding_keeps_only_the_slots_some_point_fills():
    """For ball supports the concrete binding has as many columns as the most nodes of
    positive weight at any point, fewer than `k_support`, and blends exactly as the full
    binding computed under a trace does."""
    pts = _cloud(400)
    model = rd.ReducedModel.from_points(pts, num_nodes=60, seed=0)
    small = model.bind(pts)
    full = eqx.filter_jit(lambda m, p: m.bind(p))(model, jnp.asarray(pts))
    assert full.indices.shape[1] == model.k_support
    slots = int(np.max(np.sum(np.asarray(full.weights) > 0, axis=1)))
    assert small.indices.shape[1] == slots < model.k_support
    rng = np.random.default_rng(0)
    q = rng.normal(size=(model.num_nodes, 4))
    pose = rd.RigidTransforms(jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True)),
                              jnp.asarray(rng.normal(size=(model.num_nodes, 3))))  # fmt: skip
    np.testing.assert_allclose(rd.deform(model, pose, pts, binding=small),
                               rd.deform(model, pose, pts, binding=full), atol=1e-13)  # fmt: skip


def test_gaussian_weights_match_the_formula():
    """The untapered Gaussian bound to every node is the formula (the tapered default is
    checked against its own formula in test_families)."""
    pts = _cloud(50)
    model = rd.ReducedModel.from_points(pts, num_nodes=10, k_support=10,
                                        weight=rd.Gaussian(cutoff=None))
    b = model.bind(pts)
    nodes, sigma = np.asarray(model.nodes), np.asarray(model.sigma)
    w = np.exp(-np.sum((pts[:, None] - nodes[None]) ** 2, -1) / (2 * sigma[None] ** 2))
    phi = w / w.sum(1, keepdims=True)
    expected = np.take_along_axis(phi, np.asarray(b.indices), axis=1)
    np.testing.assert_allclose(np.asarray(b.weights), expected, rtol=1e-12)
