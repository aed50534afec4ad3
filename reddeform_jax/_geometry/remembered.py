"""Values computed inside a trace and remembered on the host by the content of what they
depend on, and `one_at_a_time`, which runs a function once per element under `jax.vmap`.

A traced call (a caller's `jax.jit` of traced arguments) recomputes everything on every
call, although a pipeline often calls it again with the same model and points. `remembered`
sends the key to the host, where a `Memo` answers with the value it computed last for
equal content; on a miss the program computes the value and hands it to the memo. One memo
per traced call site, made while tracing and held by the compiled program alone.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap
from jax.experimental import io_callback


class Memo:
    """The host side of `remembered`: one value and the key it was computed from (copies),
    replaced whole, and handed out as they are (XLA copies a callback's answer). One
    instance per traced call site, never shared."""

    def __init__(self):
        self._last = None

    def lookup(self, shapes, *key):
        last = self._last
        if last is not None and len(last[0]) == len(key) and all(
            np.shape(a) == np.shape(b) and np.array_equal(a, b) for a, b in zip(last[0], key)
        ):
            return (np.bool_(True), *last[1])
        return (np.bool_(False), *(np.zeros(x.shape, x.dtype) for x in shapes))

    def store(self, num_key, *arrays):
        key, value = arrays[:num_key], arrays[num_key:]
        self._last = (tuple(np.array(a) for a in key), tuple(np.array(v) for v in value))


def remembered(build: Callable, key, memo: Memo):
    """``build()`` (a pytree of arrays, without gradients), computed in the program only
    when the host `memo` does not hold the value of a key with the content of `key` (a
    pytree of arrays); a computed value is handed to `memo`. Correct only when the value
    is a function of `key` alone. On every call, the key goes to the host and the value
    (or zeros) comes back: worth it for values that are dear to compute."""
    key = jax.tree_util.tree_leaves(key)
    shapes, tree = jax.tree_util.tree_flatten(jax.eval_shape(build))
    out = (jax.ShapeDtypeStruct((), jnp.bool_), *shapes)
    hit, *stored = jax.pure_callback(functools.partial(memo.lookup, shapes), out, *key,
                                     vmap_method="sequential")  # fmt: skip

    def compute():
        leaves = jax.tree_util.tree_leaves(jax.lax.stop_gradient(build()))
        io_callback(functools.partial(memo.store, len(key)), None, *key, *leaves)
        return leaves

    return jax.tree_util.tree_unflatten(tree, jax.lax.cond(hit, lambda: stored, compute))


def one_at_a_time(fn: Callable, *args):
    """``fn(*args)``, whose `jax.vmap` runs ``fn`` once per batch element, one after
    another (`lax.map`), rather than batching its body.

    A solver's loops and branches under `jax.vmap` run every branch for the whole batch
    (a `lax.cond` on a batched predicate becomes a `select`) and every loop until its
    slowest element is done: the batched re-solve of the armadillo rebuilt its
    preconditioner and ran the Gauss–Newton fallback solve at every step. One solve per
    element takes each element's own path: the same steps and the same answer as a loop
    of single solves. Arguments the vmap leaves unbatched (a prepared problem) are shared,
    not copied per element. ``args``' non-array leaves are static.
    """
    dynamic, static = eqx.partition(args, eqx.is_array)

    @custom_vmap
    def run(dynamic):
        return fn(*eqx.combine(dynamic, static))

    @run.def_vmap
    def _rule(axis_size, in_batched, dynamic):
        (batched,) = in_batched
        leaves, treedef = jax.tree_util.tree_flatten(dynamic)
        flags = treedef.flatten_up_to(batched)
        mapped = [x for x, b in zip(leaves, flags) if b]

        def one(xs):
            it = iter(xs)
            picked = [next(it) if b else x for x, b in zip(leaves, flags)]
            return run(jax.tree_util.tree_unflatten(treedef, picked))

        out = jax.lax.map(one, mapped)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return run(dynamic)
