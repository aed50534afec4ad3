"""The set-up of a solve with traced model and sources keeps the handles' clique
structure (found on the host through a callback, padded to static sizes), so the traced
solve takes the steps of the concrete one and gives its answer."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import turned_bar

import reddeform_jax as rd
from reddeform_jax._solvers import solve as _solve
from reddeform_jax._terms.handles import CliquePairs
from reddeform_jax._weights.binding import bind


@pytest.mark.parametrize("cut, weighed", [(False, False), (True, False), (False, True)])
def test_traced_cliques_are_the_concrete_ones_padded(cut, weighed, monkeypatch):
    """Pairs, index and nodes are the concrete ones followed by padding; the groups are
    the concrete rows (or, when those do not fit the static layout, the same nodes packed
    into rows of `MAX_HANDLE_BLOCK`), each node once. Also with the entries of positive
    weight marked (the others couple nothing)."""
    pts, model, src, _ = turned_bar()
    if cut:  # tiny pieces: more concrete rows than the static layout has
        monkeypatch.setattr("reddeform_jax._terms.cliques.MAX_HANDLE_BLOCK", 2)
        monkeypatch.setattr("reddeform_jax._terms.cliques.MAX_HANDLE_GROUP", 1)
    indices = np.asarray(model.support_indices(src))[:, : model.k_support]
    positive = None
    if weighed:
        binding = bind(model.family, model.nodes, model.sigma, jnp.asarray(src),
                       model.k_support, model.support_indices(src))  # fmt: skip
        positive = np.asarray(binding.weights) > 0
        assert not positive.all()
    ref = CliquePairs.from_indices(indices, positive)
    traced = jax.jit(lambda i, p: _solve.traced_cliques(i, model.num_nodes, p))
    got = traced(jnp.asarray(indices), None if positive is None else jnp.asarray(positive))
    num, k = indices.shape
    n = model.num_nodes
    q = len(ref.pairs)
    assert got.pairs.shape == (min(n * (n + 1) // 2, num * k * (k + 1) // 2), 2)
    np.testing.assert_array_equal(got.pairs[:q], ref.pairs)
    assert not np.any(np.asarray(got.pairs[q:]))
    np.testing.assert_array_equal(got.index, ref.index)
    h = len(ref.nodes)
    np.testing.assert_array_equal(got.nodes[:h], ref.nodes)
    assert np.all(np.asarray(got.nodes[h:]) == -1)
    groups = np.asarray(got.groups)
    members = groups[groups >= 0]
    np.testing.assert_array_equal(np.sort(members), np.asarray(ref.nodes))
    if not cut:
        g, m = ref.groups.shape
        np.testing.assert_array_equal(groups[:g, :m], ref.groups)
        assert np.all(groups[g:] == -1) and np.all(groups[:, m:] == -1)


@pytest.mark.slow
def test_solve_with_traced_model_and_sources_takes_the_concrete_steps():
    pts, model, src, tg = turned_bar()
    concrete = rd.solve(model, src, tg)
    traced = jax.jit(lambda m, s, t: rd.solve(m, s, t))(model, jnp.asarray(src), jnp.asarray(tg))
    assert bool(traced.converged)
    assert int(traced.num_steps) == int(concrete.num_steps)
    binding = model.bind(pts)
    moved = rd.deform(model, traced.transforms, pts, binding=binding)
    ref = rd.deform(model, concrete.transforms, pts, binding=binding)
    scale = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    assert float(jnp.max(jnp.abs(moved - ref))) <= 1e-9 * scale


def test_a_concrete_set_up_binds_handles_to_the_slots_they_fill():
    """A concrete set-up of ball supports binds its handles to as many slots as some
    handle has nodes of positive weight, with each row's nodes and weights those of the
    full binding (which a traced set-up keeps)."""
    _, model, src, _ = turned_bar()
    got = rd.prepare(model, src).problem.handles.binding
    full = bind(model.family, model.nodes, model.sigma, jnp.asarray(src), model.k_support,
                model.support_indices(src))  # fmt: skip
    w_full = np.asarray(full.weights)
    slots = int(np.max(np.sum(w_full > 0, axis=1)))
    assert got.indices.shape[1] == slots < model.k_support

    def dense(b):  # (L, n): each handle's weight on every node
        out = np.zeros((len(src), model.num_nodes))
        np.add.at(out, (np.arange(len(src))[:, None], np.asarray(b.indices)), b.weights)
        return out

    np.testing.assert_allclose(dense(got), dense(full), rtol=1e-13, atol=1e-15)


def test_a_set_up_inside_a_callers_trace_compiles_whole_programs():
    """`prepare` of a concrete model inside a caller's `jax.jit` (here through `rd.solve`)
    runs outside that trace: it compiles its own program whole (under
    `jax.ensure_compile_time_eval`, every operation on constants inside it compiled on its
    own: 159 programs for this model, against 7). That the compiled solve then gives the
    concrete answer is checked by `test_solve.py`'s tests of a jit closing over a model."""
    from benchmarks._common import CompileCounter

    _, model, src, tg = turned_bar(num_nodes=81)
    with CompileCounter() as compiled:
        jax.jit(lambda t: rd.solve(model, src, t).energy).trace(
            jax.ShapeDtypeStruct(tg.shape, tg.dtype))
    assert compiled.count <= 15, compiled.count


@pytest.mark.parametrize("x64", [False, True])
def test_set_up_outside_traces_keeps_the_callers_precision(x64):
    from reddeform_jax._geometry.validate import outside_traces

    def dtype_inside(_):
        return outside_traces(lambda: jnp.zeros(()) + 1.0).dtype

    with jax.enable_x64(x64):
        seen = []
        jax.jit(lambda x: seen.append(dtype_inside(x)) or x)(1.0)
    assert seen == [jnp.float64 if x64 else jnp.float32]


def test_traced_cliques_count_what_they_fill():
    """`filled` is the number of real pairs, and `groups_filled` the rows and columns that
    hold every group's node (each row filled from the left)."""
    _, model, src, _ = turned_bar()
    indices = np.asarray(model.support_indices(src))[:, : model.k_support]
    ref = CliquePairs.from_indices(indices)
    got = jax.jit(lambda i: _solve.traced_cliques(i, model.num_nodes))(jnp.asarray(indices))
    assert int(got.filled) == len(ref.pairs) < got.pairs.shape[0]
    rows, cols = (int(x) for x in got.groups_filled)
    groups = np.asarray(got.groups)
    assert np.all(groups[rows:] == -1) and np.all(groups[:, cols:] == -1)
    assert np.any(groups[rows - 1] >= 0) and np.any(groups[:, cols - 1] >= 0)


@functools.cache
def _padded_handles():
    """The turned bar's prepared problem, a pose, and the same problem with the handles'
    Gram table padded past the size `over_filled` cuts (`RotatedGram.filled`)."""
    _, model, src, _ = turned_bar()
    problem = rd.prepare(model, src).problem
    n = model.num_nodes
    q = np.random.default_rng(1).normal(size=(n, 4)) * [1.0, 0.3, 0.3, 0.3]
    pose = rd.RigidTransforms(jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True)),
                              jnp.asarray(0.01 * np.random.default_rng(2).normal(size=(n, 3))))
    gram = problem.handles.gram
    from reddeform_jax._terms.term import filled_sizes

    size = 40 * gram.w.shape[0] + 8192
    assert len(filled_sizes(size)) > 1
    pad = lambda x: jnp.concatenate([x, jnp.zeros((size - x.shape[0],) + x.shape[1:], x.dtype)])
    padded = eqx.tree_at(lambda g: g.filled, jax.tree_util.tree_map(pad, gram),
                         jnp.int32(gram.w.shape[0]), is_leaf=lambda x: x is None)  # fmt: skip
    with_padded = problem.with_term(
        problem.handle_index, eqx.tree_at(lambda h: h.gram, problem.handles, padded))
    return problem, with_padded, problem.to_local(pose)


def test_a_padded_gram_gives_the_products_of_the_unpadded_one():
    """`J^T J x`, its diagonal blocks and the gradient (the Gram route's sums), over the
    filled pairs of a padded table, are those of the table without padding."""
    problem, padded, pose = _padded_handles()
    x = jnp.asarray(np.random.default_rng(3).normal(size=(problem.nodes.shape[0], 6)))
    ref, got = problem.jacobian(pose), padded.jacobian(pose)
    assert got.terms[1].gram.filled is not None
    np.testing.assert_allclose(got.assembled().mv(x), ref.assembled().mv(x), rtol=1e-12,
                               atol=1e-12 * float(jnp.max(jnp.abs(ref.assembled().mv(x)))))
    np.testing.assert_allclose(got.block_diagonal(), ref.block_diagonal(), rtol=1e-12,
                               atol=1e-12 * float(jnp.max(jnp.abs(ref.block_diagonal()))))
    g_ref, _ = problem.gradient(ref, pose, problem.residuals(pose))
    g_got, _ = padded.gradient(got, pose, padded.residuals(pose))
    scale = float(jnp.max(jnp.abs(g_ref)))
    np.testing.assert_allclose(g_got, g_ref, rtol=1e-10, atol=1e-10 * scale)


def test_a_padded_gram_counts_only_its_filled_pairs_for_staleness():
    """Padding pairs a node with itself, which never turns: the share of turned pairs that
    decides a rebuild is that of the real pairs (else a padded table was never stale)."""
    from reddeform_jax._solvers.optimistix_gn import is_stale

    problem, padded, pose = _padded_handles()
    n = problem.nodes.shape[0]
    ref, got = problem.jacobian(pose), padded.jacobian(pose)
    rng = np.random.default_rng(4)
    far = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    answers = []
    for m in range(0, n, max(1, n // 12)):
        turn = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        turn[rng.permutation(n)[:m]] = far
        answers.append((bool(is_stale(ref, jnp.asarray(turn))),
                        bool(is_stale(got, jnp.asarray(turn)))))  # fmt: skip
    assert [a for a, _ in answers] == [b for _, b in answers]
    assert any(a for a, _ in answers) and not all(a for a, _ in answers)


def test_traced_groups_wider_than_the_table_are_cut_into_neighbours(monkeypatch):
    """A concrete group wider than the traced table (`TRACED_GROUP_WIDTH`) is cut into
    pieces that fit: every node under a handle is in the table once, no row is wider."""
    monkeypatch.setattr("reddeform_jax._solvers.solve.TRACED_GROUP_WIDTH", 3)
    _, model, src, _ = turned_bar()
    indices = np.asarray(model.support_indices(src))[:, : model.k_support]
    ref = CliquePairs.from_indices(indices)
    assert ref.groups.shape[1] > 3
    got = jax.jit(lambda i: _solve.traced_cliques(i, model.num_nodes))(jnp.asarray(indices))
    groups = np.asarray(got.groups)
    assert groups.shape[1] == 3
    np.testing.assert_array_equal(np.sort(groups[groups >= 0]), np.asarray(ref.nodes))
