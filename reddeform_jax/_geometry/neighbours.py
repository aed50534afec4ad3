"""The ``k`` nearest nodes of every point: a host KD-tree, also from inside a trace.

Three ways to find them, all exact (they differ at most in how ties are broken):

- concrete inputs (numpy, Python, or jax Arrays that are not tracers, also when they are
  closed over by a `jax.jit`): scipy's KD-tree, run at once; the indices are concrete.
- traced inputs on CPU: the same KD-tree query through `jax.pure_callback`, O(N log n).
  The callback remembers its last query, so a compiled function called again with the
  same nodes and points skips the search.
- traced inputs elsewhere (GPU, TPU), where a host callback would copy the points to the
  host and synchronise: a brute-force search in blocks of points, O(N n).

XLA's CPU backend runs `lax.top_k` over `(N, n)` very slowly (43k points, 300 nodes:
2.7 s, against 33 ms for the KD-tree and 0.35 s for the blocked search below), which is why
the CPU never takes the brute-force path unless asked to.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.spatial
from jaxtyping import Array, ArrayLike, Int

METHODS = ("auto", "kdtree", "callback", "brute_force")

# Elements of one block of squared distances in the brute-force search: 2 MiB of float64,
# small enough for a CPU's cache (larger blocks measured slower there).
_BLOCK_ELEMENTS = 2**18


def is_concrete(*xs) -> bool:
    """No argument is a tracer (checked on the arguments as given, before any jnp op)."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def host_nearest(nodes: np.ndarray, points: np.ndarray, k: int, tree=None) -> np.ndarray:
    """KD-tree query on the host: `(n, 3)`, `(N, 3)` -> `(N, k)` int32, nearest first;
    `tree`, when given, is `nodes`' own `scipy.spatial.cKDTree`."""
    if tree is None:
        tree = scipy.spatial.cKDTree(np.asarray(nodes, dtype=np.float64))
    # Every core: the query is per point (43k points, 300 nodes, 2 cores: 1.4x faster).
    _, idx = tree.query(np.asarray(points, dtype=np.float64), k=k, workers=-1)
    return np.asarray(idx, dtype=np.int32).reshape(len(points), k)


class _HostSearch:
    """The host side of the traced search, batched by leading axes.

    Called by `jax.pure_callback` with ``nodes`` `(..., n, 3)` and ``points`` `(..., N, 3)`
    whose leading (vmap) axes broadcast; returns `(..., N, k)`. One tree per distinct node
    set: with the nodes unbatched, all points go to one query.

    It keeps copies of its last inputs and result and answers a repeated query from them,
    so a compiled function with traced points skips the search while they do not change
    (one copy of the last inputs and indices), and the tree of its last unbatched nodes,
    so that new points against the same nodes (a fit's rounds against one scan) skip
    building it (8.9k scan points: 2.5-3 ms a round). The buffers it is handed are not
    its own, so it keeps copies; the indices it returns it may hand out again, since XLA
    copies a callback's answer into a buffer of its own. One instance belongs to one
    traced call site, never shared.
    """

    def __init__(self, k: int):
        self.k = k
        self._last = None  # (nodes, points, indices); replaced whole, so reads are atomic
        self._tree = None  # (nodes, their tree): a fit's rounds query one target cloud

    def __call__(self, nodes: ArrayLike, points: ArrayLike) -> np.ndarray:
        nodes, points = np.asarray(nodes), np.asarray(points)  # the callback's are jax's
        last = self._last
        if (
            last is not None
            and np.array_equal(last[0], nodes)
            and np.array_equal(last[1], points)
        ):
            return last[2]
        out = self._search(nodes, points)
        self._last = (np.array(nodes), np.array(points), out.copy())
        return out

    def _search(self, nodes: np.ndarray, points: np.ndarray) -> np.ndarray:
        batch = np.broadcast_shapes(nodes.shape[:-2], points.shape[:-2])
        n_pts = points.shape[-2]
        if nodes.ndim == 2 or all(s == 1 for s in nodes.shape[:-2]):
            flat = np.broadcast_to(points, batch + points.shape[-2:]).reshape(-1, 3)
            nodes = nodes.reshape(-1, 3)
            kept = self._tree
            if kept is None or not np.array_equal(kept[0], nodes):
                kept = (np.array(nodes), scipy.spatial.cKDTree(np.asarray(nodes, np.float64)))
                self._tree = kept
            return host_nearest(nodes, flat, self.k, kept[1]).reshape(batch + (n_pts, self.k))
        nodes_b = np.broadcast_to(nodes, batch + nodes.shape[-2:]).reshape((-1,) + nodes.shape[-2:])
        points_b = np.broadcast_to(points, batch + points.shape[-2:]).reshape(-1, n_pts, 3)
        out = [host_nearest(g, x, self.k) for g, x in zip(nodes_b, points_b)]
        return np.stack(out).reshape(batch + (n_pts, self.k))


def callback_nearest(nodes, points, k: int) -> Int[Array, "N k"]:
    """The KD-tree search as a `jax.pure_callback`; works under jit, vmap and autodiff
    (the indices are piecewise constant: no gradient flows through them)."""
    nodes = jax.lax.stop_gradient(jnp.asarray(nodes))
    points = jax.lax.stop_gradient(jnp.asarray(points))
    shape = jax.ShapeDtypeStruct(points.shape[:-1] + (k,), jnp.int32)
    # "expand_dims": under vmap the callback sees the batch as leading axes (size 1 on
    # unbatched inputs) and answers it in one call, not one host call per batch element.
    return jax.pure_callback(_HostSearch(k), shape, nodes, points, vmap_method="expand_dims")


def blocked_nearest(nodes, points, k: int) -> Int[Array, "N k"]:
    """Exact brute-force search in blocks of points, O(N n) time, O(block n) memory.

    Each block selects its ``k`` nearest by ``k`` rounds of "smallest distance, then the
    first node attaining it", not `lax.top_k`, which XLA's CPU backend runs as a sort
    (43k points, 300 nodes on 2 CPU cores: 0.35 s against 1.7 s).
    """
    nodes = jax.lax.stop_gradient(jnp.asarray(nodes))
    points = jax.lax.stop_gradient(jnp.asarray(points))
    n, num_points = nodes.shape[0], points.shape[0]
    block = max(1, min(num_points, _BLOCK_ELEMENTS // max(n, 1)))
    num = -(-num_points // block)
    padded = jnp.pad(points, ((0, num * block - num_points), (0, 0)))
    iota = jnp.arange(n, dtype=jnp.int32)

    def one(x):
        d2 = jnp.sum((x[:, None, :] - nodes[None]) ** 2, axis=-1)  # (block, n)
        picked = []
        for _ in range(k):
            smallest = jnp.min(d2, axis=1, keepdims=True)
            j = jnp.min(jnp.where(d2 == smallest, iota, n), axis=1)
            picked.append(j)
            d2 = jnp.where(iota == j[:, None], jnp.inf, d2)
        return jnp.stack(picked, axis=1)

    idx = jax.lax.map(one, padded.reshape(num, block, 3))
    return idx.reshape(-1, k)[:num_points].astype(jnp.int32)


def nearest_nodes(nodes, points, k: int, method: str = "auto") -> Int[Array, "N k"]:
    """Indices `(N, k)` int32 of the ``k`` nearest ``nodes`` `(n, 3)` of every point of
    ``points`` `(N, 3)`, nearest first.

    ``method``:
    - `"auto"`: the KD-tree at once when neither input is a tracer (pass the arguments as
      the caller got them: a jnp op inside a trace turns even a constant into a tracer);
      otherwise the KD-tree through a host callback on CPU and `blocked_nearest` on other
      platforms (a host callback there is a device synchronisation and a copy).
    - `"kdtree"`: concrete inputs only. `"callback"`, `"brute_force"`: that traced path.

    Indices are piecewise constant, so gradients never flow through them.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    n = nodes.shape[0]
    if k > n:
        raise ValueError(f"asked for {k} nearest nodes but the model has only {n}")
    concrete = is_concrete(nodes, points)
    if method == "kdtree" and not concrete:
        raise ValueError("method='kdtree' needs concrete nodes and points, not tracers")
    if method in ("auto", "kdtree") and concrete:
        idx = host_nearest(np.asarray(nodes), np.asarray(points), k)
        with jax.ensure_compile_time_eval():  # concrete even inside a trace
            return jnp.asarray(idx)
    if method == "callback":
        return callback_nearest(nodes, points, k)
    if method == "brute_force":
        return blocked_nearest(nodes, points, k)
    return jax.lax.platform_dependent(
        jnp.asarray(nodes),
        jnp.asarray(points),
        cpu=lambda g, x: callback_nearest(g, x, k),
        default=lambda g, x: blocked_nearest(g, x, k),
    )
