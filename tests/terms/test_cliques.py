"""Clique structure of point terms: entries of zero weight couple nothing, so leaving them
out of the pairs changes no product of the handles' ``J^T J``."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import turned_bar

import reddeform_jax as rd
from reddeform_jax._terms.cliques import CliquePairs, HandleGram, clique_tables
from reddeform_jax._terms.points import PointTerm
from reddeform_jax._weights.families import bind


@pytest.fixture(scope="module")
def tapered():
    """Handles on a bar of 80 tapered Gaussian nodes, whose binding holds many entries of
    weight 0 (K is what the worst point needs)."""
    pts, model, src, tg = turned_bar()
    binding = bind(model.family, model.nodes, model.sigma, jnp.asarray(src), model.k_support)
    positive = np.asarray(binding.weights) > 0
    assert 0.2 < 1 - positive.mean() < 0.9  # the case this is about
    rng = np.random.default_rng(0)
    pose_q = rng.normal(size=(model.num_nodes, 4))
    pose = rd.RigidTransforms(
        jnp.asarray(pose_q / np.linalg.norm(pose_q, axis=1, keepdims=True)),
        jnp.asarray(0.1 * rng.normal(size=(model.num_nodes, 3))),
    )
    return model, jnp.asarray(src), jnp.asarray(tg), binding, positive, pose


def test_the_pairs_are_those_sharing_a_point_of_positive_weight(tapered):
    """With `positive`, the pairs are exactly the node pairs that share a point of positive
    weight on both: fewer than without it."""
    _, _, _, binding, positive, _ = tapered
    idx = np.asarray(binding.indices)
    pairs, _, _ = clique_tables(idx, positive)
    want = {(min(a, b), max(a, b)) for row, ok in zip(idx, positive)
            for a in row[ok] for b in row[ok]}  # fmt: skip
    assert {tuple(p) for p in pairs} == want
    assert len(pairs) < len(clique_tables(idx)[0])


def test_the_nodes_are_those_under_some_points_positive_weight(tapered):
    _, _, _, binding, positive, _ = tapered
    idx = np.asarray(binding.indices)
    _, _, nodes = clique_tables(idx, positive)
    np.testing.assert_array_equal(nodes, np.unique(idx[positive]))


def test_every_entry_of_positive_weight_is_filed_under_its_own_pair(tapered):
    _, _, _, binding, positive, _ = tapered
    idx = np.asarray(binding.indices)
    pairs, index, _ = clique_tables(idx, positive)
    both = positive[:, :, None] & positive[:, None, :]
    lo = np.minimum(idx[:, :, None], idx[:, None, :])
    hi = np.maximum(idx[:, :, None], idx[:, None, :])
    np.testing.assert_array_equal(pairs[index][both], np.stack([lo, hi], -1)[both])


def test_the_table_of_codes_and_the_search_among_them_agree(tapered):
    """Few nodes take a table of every pair code, many a search among the distinct ones:
    the same indices spread over 1000 times the node numbers take the search, and give
    the same tables, relabelled."""
    _, _, _, binding, positive, _ = tapered
    idx = np.asarray(binding.indices)
    table = clique_tables(idx, positive)
    search = clique_tables(1000 * idx, positive)
    entries = max(len(idx) * idx.shape[1] * (idx.shape[1] + 1) // 2, 2**16)
    assert (idx.max() + 1) ** 2 <= 4 * entries < (1000 * idx.max() + 1) ** 2  # each path
    np.testing.assert_array_equal(search[0], 1000 * table[0])
    np.testing.assert_array_equal(search[1], table[1])
    np.testing.assert_array_equal(search[2], 1000 * table[2])


@pytest.fixture(scope="module")
def pruned(tapered):
    """The handles' term summed over its points, and on the Gram route with pruned cliques:
    ``(plain, pruned)``."""
    model, src, tg, binding, positive, _ = tapered
    lam = jnp.asarray(7.0)
    plain = PointTerm(src, tg, binding, lam)
    pruned = PointTerm(src, tg, binding, lam, CliquePairs.from_indices(binding.indices, positive))
    return plain, pruned.prepared(model.nodes)


def test_pruned_cliques_give_the_same_normal_products(tapered, pruned):
    """The Gram route with pruned cliques gives the normal products, block diagonal,
    gradient and curvature sums of the term summed over its points."""
    model, _, _, _, _, pose = tapered
    plain, pruned = pruned
    assert pruned.gram is not None
    n = model.num_nodes
    jac, ref = pruned.jacobian(model.nodes, pose), plain.jacobian(model.nodes, pose)
    x = jnp.asarray(np.random.default_rng(1).normal(size=(n, 6)))
    scale = float(np.max(np.abs(ref.normal_mv(x))))
    np.testing.assert_allclose(jac.normal_mv(x), ref.normal_mv(x), atol=1e-12 * scale)
    np.testing.assert_allclose(jac.block_diagonal(), ref.block_diagonal(), atol=1e-12 * scale)
    r = pruned.residuals(model.nodes, pose)
    grad, sums = pruned.gradient(model.nodes, pose, jac, r)
    np.testing.assert_allclose(grad, ref.rmv(r), atol=1e-12 * scale)
    np.testing.assert_allclose(sums, ref.curvature_sums(r), atol=1e-12 * scale)


def test_the_listed_entries_give_the_gram_sums_of_the_whole_table(tapered, pruned):
    """Concrete cliques list the entries that may add to a pair, fewer than the table's;
    the Gram sums over them equal those over every entry of the table (traced cliques)."""
    model, _, _, binding, _, _ = tapered
    term = pruned[1]
    listed = term.cliques.entries
    k = binding.indices.shape[1]
    assert listed is not None and len(listed) < len(binding.indices) * k * (k + 1) // 2
    table = eqx.tree_at(lambda t: t.cliques.entries, term, None)
    a, b = HandleGram.build(term, model.nodes), HandleGram.build(table, model.nodes)
    for name in ("w", "da", "db", "m"):
        want = np.asarray(getattr(b, name))
        np.testing.assert_allclose(getattr(a, name), want, atol=1e-13 * np.max(np.abs(want)))


def test_the_preconditioners_groups_hold_the_nodes_under_positive_weight_only(tapered, pruned):
    _, _, _, binding, positive, _ = tapered
    members = np.asarray(pruned[1].cliques.groups)
    np.testing.assert_array_equal(np.sort(members[members >= 0]), np.unique(
        np.asarray(binding.indices)[positive]))  # fmt: skip
