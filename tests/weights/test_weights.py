"""Weight families and the sparse binding: partition of unity, support, shapes."""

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
    pts = _cloud()
    model = rd.ReducedModel.from_points(pts, num_nodes=20)
    b = model.bind(pts)
    nodes = np.asarray(model.nodes)
    d = np.linalg.norm(pts[:, None, :] - nodes[np.asarray(b.indices)], axis=-1)
    assert np.all(np.diff(d, axis=1) >= -1e-12)
    nearest = np.argmin(np.linalg.norm(pts[:, None] - nodes[None], axis=-1), axis=1)
    np.testing.assert_array_equal(np.asarray(b.indices)[:, 0], nearest)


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
