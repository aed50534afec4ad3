"""The set-up of a solve with traced model and sources keeps the handles' clique
structure (found on the host through a callback, padded to static sizes), so the traced
solve takes the steps of the concrete one and gives its answer."""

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
