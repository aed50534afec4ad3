"""`jax.vmap` over solves: no LAPACK call whose batch jaxlib would split over its thread
pool (that hung the vmapped armadillo re-solve), and every batch element solved on its own
path (branches kept, not turned into selects), so a vmapped solve is a loop of solves."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import turned_bar

import reddeform_jax as rd
from reddeform_jax._linear import spd as _spd

_CALL = re.compile(r"stablehlo\.custom_call @lapack_(\w+?)_ffi\((.*?)\).*?: \((.*?)\) ->")


def _lapack_calls(text: str) -> list[tuple[str, tuple[int, ...]]]:
    """(kernel, shape of its first operand) for every LAPACK custom call in StableHLO."""
    calls = []
    for name, _, types in _CALL.findall(text):
        first = re.match(r"tensor<([0-9x]+)x[a-z]", types)
        calls.append((name, tuple(int(d) for d in first.group(1).split("x"))))
    return calls


def _assert_inline(calls):
    """Each call's batch stays under jaxlib's splitting threshold, or is one matrix."""
    assert calls
    for name, shape in calls:
        batch, d = int(np.prod(shape[:-2])), shape[-1]
        assert batch == 1 or batch * d**3 < _spd._LAPACK_SPLIT, (name, shape)


def _count(jaxpr, name: str) -> int:
    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive.name == name
        for sub in jax.core.jaxprs_in_params(eqn.params):
            n += _count(sub, name)
    return n


def _spd_batch(rng, shape, d):
    a = rng.normal(size=shape + (d, d))
    return a @ np.swapaxes(a, -1, -2) + d * np.eye(d)


@pytest.mark.parametrize("num, d", [(3000, 6), (3, 64), (1, 200)])
def test_vmapped_inverses_keep_every_lapack_call_inline(num, d):
    """Vmapped over 4, the blocks join one batch that is handed to LAPACK in pieces of
    at most `lapack_batch(d)`; plain vmap would have made every call a batch of 4."""
    mats = jnp.asarray(_spd_batch(np.random.default_rng(d), (4, num), d))
    fn = jax.jit(jax.vmap(_spd.spd_inverse))
    _assert_inline(_lapack_calls(fn.lower(mats).as_text()))
    np.testing.assert_allclose(fn(mats), np.linalg.inv(mats), rtol=1e-9, atol=1e-12)


def _bar(num_nodes):
    pts, model, src, tg = turned_bar(num_nodes)
    return pts, model, rd.prepare(model, src), jnp.asarray(tg)


def _check_vmapped_solve(pts, model, prepared, tg):
    """The vmapped prepared solve keeps every branch of the solver a branch (as many
    `cond`s as one solve has: none became a `select`), has no LAPACK call jaxlib would
    split, and gives each target set the answer and step count of its own solve."""
    batch = jnp.stack([tg, tg + 0.05, tg - jnp.asarray([0.0, 0.1, 0.05])])
    one = lambda p, t: p.solve(t)
    vmapped = jax.vmap(one, in_axes=(None, 0))
    conds_one = _count(jax.make_jaxpr(one)(prepared, tg).jaxpr, "cond")
    conds_vmapped = _count(jax.make_jaxpr(vmapped)(prepared, batch).jaxpr, "cond")
    assert conds_one > 0 and conds_vmapped == conds_one
    _assert_inline(_lapack_calls(jax.jit(vmapped).lower(prepared, batch).as_text()))

    out = jax.jit(vmapped)(prepared, batch)
    scale = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    binding = model.bind(pts)
    for i, t in enumerate(batch):
        single = prepared.solve(t)
        assert int(out.num_steps[i]) == int(single.num_steps)
        assert bool(out.converged[i]) and bool(single.converged)
        mine = jax.tree_util.tree_map(lambda x, i=i: x[i], out.transforms)
        moved = rd.deform(model, mine, pts, binding=binding)
        ref = rd.deform(model, single.transforms, pts, binding=binding)
        assert float(jnp.max(jnp.abs(moved - ref))) <= 1e-9 * scale


@pytest.mark.slow
def test_vmapped_dense_solve_is_a_loop_of_solves():
    """A small model (dense Cholesky steps; its vmap once stalled at 30 nodes, a batch
    of 5)."""
    pts, model, prepared, tg = _bar(30)
    assert prepared.spec.options.linear.use_dense(30)
    _check_vmapped_solve(pts, model, prepared, tg)


@pytest.mark.slow
def test_vmapped_pcg_solve_is_a_loop_of_solves():
    """The PCG path: handle blocks and a coarse level inverted in every rebuild."""
    pts, model, prepared, tg = _bar(80)
    assert not prepared.spec.options.linear.use_dense(80)
    _check_vmapped_solve(pts, model, prepared, tg)
