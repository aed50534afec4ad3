"""Clique structure of point terms: node pairs that share points, summed once.

A point bound to K nodes couples them pairwise (a K-clique), but many points share the
same pairs. `CliquePairs` finds the distinct pairs once per set of bound points (host
work, from concrete indices); `HandleGram` sums the points' share of ``J^T J`` per pair in
the rest frame, so that at any pose it costs O(Q) per product instead of O(L K^2)
(`reddeform_jax._terms.points.PointJacobian`). `handle_groups` cuts the nodes under the
points into the groups the preconditioner inverts exactly.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int


class CliquePairs(eqx.Module):
    """The distinct unordered node pairs ``a <= b`` that share a handle, found once.

    Handles couple their K nodes pairwise (a K-clique each), but many handles share the
    same pairs; the handle part of ``J^T J`` is summed per distinct pair (`HandleGram`),
    which costs O(Q) per product instead of O(L K^2).

    **Fields:** `pairs` `(Q, 2)` int, ``a <= b``; `index` `(L, K, K)` int, the pair of
    ``(l, p, q)`` (in either order); `nodes` `(h,)` int, the distinct nodes under some
    handle; `groups` `(G, m)` int, those nodes as the preconditioner inverts them
    together (`handle_groups`), padded with -1. Where the tables are padded to static
    bounds (found under a trace), `filled` is the number of real pairs, which come first,
    and `groups_filled` `(2,)` the rows and columns the groups fill, from the top left
    (see `reddeform_jax._terms.term.over_filled`); else both are None. `entries` `(E,
    4)` int, where found from concrete indices: the entries ``(l, p, q)``, ``p <= q``,
    that may add to a pair (both of positive weight, `clique_tables`), each with its
    pair; `HandleGram.build` sums those alone. None: every entry of `index`.
    """

    pairs: Int[Array, "Q 2"]
    index: Int[Array, "L K K"]
    nodes: Int[Array, " h"]  # the distinct nodes that support some handle
    groups: Int[Array, "G m"]
    filled: Int[Array, ""] | None = None
    groups_filled: Int[Array, "2"] | None = None
    entries: Int[Array, "E 4"] | None = None

    @classmethod
    def from_indices(cls, indices, positive=None) -> CliquePairs:
        """From concrete `(L, K)` handle indices (numpy work, at the Python boundary);
        `positive` `(L, K)` bool, where given, marks the entries of positive weight, and
        the others couple nothing (`clique_tables`)."""
        pairs, index, nodes, entries = _clique_tables(indices, positive)
        return cls(
            jnp.asarray(pairs, jnp.int32), jnp.asarray(index, jnp.int32),
            jnp.asarray(nodes, jnp.int32), jnp.asarray(handle_groups(pairs, nodes), jnp.int32),
            entries=jnp.asarray(entries, jnp.int32),
        )  # fmt: skip


def clique_tables(indices, positive=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The `pairs` `(Q, 2)`, `index` `(L, K, K)` and `nodes` `(h,)` of `CliquePairs`, in
    numpy, from `(L, K)` indices.

    With `positive` `(L, K)` bool (the entries of positive weight), an entry of weight 0
    is counted as the row's first positive one: its Gram sums are zero whatever pair it
    is filed under, so it adds no pair and no node. A binding sized for ball supports
    holds many such entries (1000 tapered Gaussian nodes, K = 20: 69% of the handles'):
    left in, they tripled the pairs and joined far-apart nodes in the preconditioner's
    groups (the prepared solve there 0.40 -> 0.30 s without them). Valid where the
    weights and their first derivatives vanish together, as they do outside a tapered
    support; a row with no positive entry is kept whole."""
    return _clique_tables(indices, positive)[:3]


def _clique_tables(indices, positive) -> tuple[np.ndarray, ...]:
    """`clique_tables` and the `entries` `(E, 4)` of `CliquePairs`: the kept entries
    ``(l, p, q)``, ``p <= q``, each with its pair."""
    idx = np.asarray(indices, dtype=np.int64)
    kept = np.ones(idx.shape, dtype=bool)
    if positive is not None and idx.size:
        kept = np.asarray(positive, dtype=bool) | ~np.any(positive, axis=1, keepdims=True)
        first = np.take_along_axis(idx, np.argmax(kept, axis=1)[:, None], axis=1)
        idx = np.where(kept, idx, first)
    n = int(idx.max(initial=0)) + 1
    # Entries (p, q) and (q, p) are the same pair: the upper triangle is searched, then
    # mirrored.
    p, q = np.triu_indices(idx.shape[1])
    a, b = idx[:, p], idx[:, q]
    code = np.minimum(a, b) * n + np.maximum(a, b)  # (a, b) as one integer
    # The distinct pairs are those of kept entries (the others file under them). Where
    # the n^2 codes are few against the entries, a table of them ranks every entry in
    # O(n^2 + entries); else a search among the distinct codes is cheaper than the
    # inverse of a sort of every entry (2268 handles on 11 slots: the unique codes and
    # the search 4.5 ms, the table 0.3 ms at 250 nodes and 5.1 ms at 1000).
    both = kept[:, p] & kept[:, q]
    ours = code[both]
    if n * n <= 4 * max(code.size, 2**16):
        seen = np.zeros(n * n, bool)
        seen[ours] = True
        codes = np.flatnonzero(seen)
        found = (np.cumsum(seen, dtype=np.int64) - 1)[code]
    else:
        codes = np.unique(ours)
        found = np.searchsorted(codes, code)
    pairs = np.stack([codes // n, codes % n], axis=1)
    index = np.empty(idx.shape + idx.shape[1:], np.int64)
    index[:, p, q] = index[:, q, p] = found
    # Entries of weight 0 add 0 wherever they are filed, and a binding sized for ball
    # supports pads every handle to the fullest one's slots: at 500 nodes 72% of the
    # scaling box's entries are such (13 slots, 6.4 of positive weight on average).
    point, e = np.nonzero(both)
    entries = np.stack([point, p[e], q[e], found[point, e]], axis=1)
    nodes = np.flatnonzero(np.bincount(idx.reshape(-1), minlength=n))
    return pairs, index, nodes, entries


# The nodes under handles are inverted exactly in groups (`BlockJacobian.grouped_block` of
# `reddeform_jax._linear.jacobian`): every connected set of them (nodes that share handles,
# directly or through others) of up to MAX_HANDLE_BLOCK nodes is one piece, a larger one is
# cut into pieces of at most MAX_HANDLE_GROUP neighbours, and the pieces are packed into
# groups as large as the largest. Handles couple nothing across sets, so a group needs no
# more than the largest set: the armadillo's 79 nodes under handles form sets of 32, 20, 19
# and 8 nodes, so three groups of 192 rows instead of one block of 474, for the same CG
# iterations (re-solve -5%). Cutting sets below MAX_HANDLE_BLOCK costs iterations (the
# bunny's set of 76 cut in two: 27 -> 41 ms per re-solve); keeping very large ones whole
# costs inversions (the 1k-node scaling solve: 193 nodes in one factorised block of 1158
# rows 0.64 s, in four inverted groups 0.42 s).
MAX_HANDLE_BLOCK = 128
MAX_HANDLE_GROUP = 64


def handle_groups(pairs: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Groups `(G, m)` of the nodes under handles, padded with -1, from the node pairs
    `(Q, 2)` that share a handle (see `MAX_HANDLE_BLOCK`): connected sets in reverse
    Cuthill–McKee order (neighbours together), cut where too large, packed first-fit by
    decreasing size."""
    from scipy import sparse
    from scipy.sparse import csgraph

    h = len(nodes)
    if h == 0:
        return np.full((0, 1), -1, np.int64)
    local = np.searchsorted(nodes, pairs)
    graph = sparse.coo_matrix((np.ones(len(pairs)), (local[:, 0], local[:, 1])), (h, h))
    graph = (graph + graph.T).tocsr()
    num, label = csgraph.connected_components(graph, directed=False)
    order = csgraph.reverse_cuthill_mckee(graph, symmetric_mode=True)
    pieces = []
    for c in range(num):
        members = order[label[order] == c]
        cuts = 1 if len(members) <= MAX_HANDLE_BLOCK else -(-len(members) // MAX_HANDLE_GROUP)
        pieces += np.array_split(members, cuts)
    pieces.sort(key=len, reverse=True)
    size = len(pieces[0])
    groups: list[list] = []
    for piece in pieces:
        room = [g for g in groups if sum(map(len, g)) + len(piece) <= size]
        if room:
            room[0].append(piece)
        else:
            groups.append([piece])
    out = np.full((len(groups), size), -1, np.int64)
    for i, g in enumerate(groups):
        members = nodes[np.concatenate(g)]
        out[i, : len(members)] = members
    return out


# The symmetric 3x3 products d_i d_j by their upper triangle (i <= j), and where each of
# the nine entries of the matrix finds its product.
_SYM = np.triu_indices(3)
_SYM_INDEX = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])


class HandleGram(eqx.Module):
    """Per distinct pair ``q = (a, b)`` of `CliquePairs`, the sums over the points that
    share it, with ``c_lk = sqrt(lambda w_l) phi_lk`` (`PointTerm.scales`) and ``d_lk =
    u_l - g_k`` (rest frame): ``w = sum c_la c_lb``, ``da = sum c_la c_lb d_la``, ``db =
    sum c_la c_lb d_lb`` and ``m = sum c_la c_lb d_la d_lb^T``. With the arms ``R_k d_lk``
    every block of the points' ``J^T J`` is bilinear in them, so these sums give it exactly
    (`reddeform_jax._terms.points.rotated_gram`).

    Each unordered pair is kept once, the block ``(b, a)`` being the transpose of ``(a,
    b)``: the sums run over both orders of every clique entry at half weight, so the
    points' part of ``J^T J`` is ``sum_q (C_q + C_q^T)`` (`reddeform_jax._terms.term.
    RotatedGram`), a node's own block ``(a, a)`` included. `filled`: as for `CliquePairs`.
    """

    a: Int[Array, " Q"]
    b: Int[Array, " Q"]
    w: Float[Array, " Q"]
    da: Float[Array, "Q 3"]
    db: Float[Array, "Q 3"]
    m: Float[Array, "Q 3 3"]
    filled: Int[Array, ""] | None = None

    @classmethod
    def build(cls, handles, nodes) -> HandleGram:
        """From a `reddeform_jax._terms.points.PointTerm` with `cliques`, unprojected."""
        cl, idx = handles.cliques, handles.indices
        c = handles.scales
        d = handles.sources[:, None, :] - nodes[idx]
        # Each entry (p, q), p <= q, of a clique adds to its pair (a, b), a <= b, its
        # weight c_lp c_lq (half where p = q: one order of two) times 1, d_la and
        # d_la d_la^T, with d_la the arm of the smaller node; d_lb = d_la + g_a - g_b
        # gives db and m from those after the sum. That is 10 numbers per entry where
        # the sums themselves take 16, and one scatter over the pairs where filing swapped
        # arms apart took two (over the whole table of 2268 handles on 13 slots: 21 ->
        # 6 ms; on 11: 3.7 -> 3.3).
        i, j = _SYM
        moments = jnp.concatenate([d, d[..., i] * d[..., j]], -1)  # (L, K, 9)
        if cl.entries is not None:  # the entries that may add anything, listed
            point, p, q, pair = cl.entries.T
            half = jnp.where(p == q, 0.5, 1.0).astype(c.dtype)
            weight = (half * c[point, p] * c[point, q])[:, None]
            arm = moments[point, jnp.where(idx[point, p] <= idx[point, q], p, q)]
        else:  # every entry of the table, entries first and points second: the gathers'
            # own order (XLA's CPU backend transposed the other way at a third of the speed)
            p, q = np.triu_indices(idx.shape[-1])
            half = np.where(p == q, 0.5, 1.0).astype(c.dtype)[:, None]
            moments = jnp.swapaxes(moments, 0, 1)
            c, idx = c.T, idx.T  # (K, L)
            weight = (half * (c[p] * c[q]))[..., None]
            arm = jnp.where((idx[p] <= idx[q])[..., None], moments[p], moments[q])
            pair = cl.index[:, p, q].T
        rows = jnp.concatenate([weight, weight * arm], -1).reshape(-1, 10)
        num = cl.pairs.shape[0]
        s = jax.ops.segment_sum(rows, pair.reshape(-1), num)
        w, da = s[:, 0], s[:, 1:4]
        gap = nodes[cl.pairs[:, 0]] - nodes[cl.pairs[:, 1]]
        m = s[:, 4 + _SYM_INDEX] + da[:, :, None] * gap[:, None, :]
        return cls(cl.pairs[:, 0], cl.pairs[:, 1], w, da, da + w[:, None] * gap, m,
                   cl.filled)  # fmt: skip
