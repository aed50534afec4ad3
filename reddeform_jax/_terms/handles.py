"""The handle constraint term (paper eq. 8) and its hand-derived derivatives (design.md §4).

``E_con = lambda sum_l |D(u_l) - u'_l|^2`` with residual ``sqrt(lambda) (D(u_l) - u'_l)``,
three numbers per handle point, touching only the K nodes that support ``u_l``.

Derivatives are written for a *left* increment of every node's transform, in two
parametrisations of the linearised motion ``A_j`` applied after ``T_j``:

- node-centred (what the solvers use): ``A_j(y) = y + v_j + omega_j x (y - p_j)`` with
  ``p_j = T_j(g_j)``; then ``dD(u)/d(v_j, omega_j) = phi_j(u) [ I | -[T_j(u) - p_j]x ]``;
- the paper's world-origin form (§5): ``A_j(y) = y + cbar_j + c_j x y``; then
  ``dD(u)/d(cbar_j, c_j) = phi_j(u) [ I | -[T_j(u)]x ]``.

At the identity pose the gradients of ``|u' - D(u)|^2`` reduce to the paper's §6
expressions ``-2 w_j (u' - D(u))`` and ``-2 w_j u x (u' - D(u))``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._geometry.rigid import RigidTransforms, matrix_to_quat_wxyz, skew
from .._model.deform import blend
from .._weights.families import Binding


class CliquePairs(eqx.Module):
    """The distinct unordered node pairs ``a <= b`` that share a handle, found once.

    Handles couple their K nodes pairwise (a K-clique each), but many handles share the
    same pairs; the handle part of ``J^T J`` is summed per distinct pair (`HandleGram`),
    which costs O(Q) per product instead of O(L K^2).

    **Fields:** `pairs` `(Q, 2)` int, ``a <= b``; `index` `(L, K, K)` int, the pair of
    ``(l, p, q)`` (in either order); `nodes` `(h,)` int, the distinct nodes under some
    handle; `groups` `(G, m)` int, those nodes as the preconditioner inverts them
    together (`handle_groups`), padded with -1.
    """

    pairs: Int[Array, "Q 2"]
    index: Int[Array, "L K K"]
    nodes: Int[Array, " h"]  # the distinct nodes that support some handle
    groups: Int[Array, "G m"]

    @classmethod
    def from_indices(cls, indices) -> CliquePairs:
        """From concrete `(L, K)` handle indices (numpy work, at the Python boundary)."""
        idx = np.asarray(indices, dtype=np.int64)
        n = int(idx.max(initial=0)) + 1
        lo = np.minimum(idx[:, :, None], idx[:, None, :])
        hi = np.maximum(idx[:, :, None], idx[:, None, :])
        code = (lo * n + hi).reshape(-1)  # (a, b) as one integer
        codes, inverse = np.unique(code, return_inverse=True)
        pairs = np.stack([codes // n, codes % n], axis=1)
        index = inverse.reshape(idx.shape + idx.shape[-1:])
        nodes = np.unique(idx)
        return cls(
            jnp.asarray(pairs, jnp.int32), jnp.asarray(index, jnp.int32),
            jnp.asarray(nodes, jnp.int32), jnp.asarray(handle_groups(pairs, nodes), jnp.int32),
        )  # fmt: skip


# The nodes under handles are inverted exactly in groups (`BlockJacobian.handle_block`):
# every connected set of them (nodes that share handles, directly or through others) of up
# to MAX_HANDLE_BLOCK nodes is one piece, a larger one is cut into pieces of at most
# MAX_HANDLE_GROUP neighbours, and the pieces are packed into groups as large as the
# largest. Handles couple nothing across sets, so a group needs no more than the largest
# set: the armadillo's 79 nodes under handles form sets of 32, 20, 19 and 8 nodes, so three
# groups of 192 rows instead of one block of 474, for the same CG iterations (re-solve
# -5%). Cutting sets below MAX_HANDLE_BLOCK costs iterations (the bunny's set of 76 cut in
# two: 27 -> 41 ms per re-solve); keeping very large ones whole costs inversions (the
# 1k-node scaling solve: 193 nodes in one factorised block of 1158 rows 0.64 s, in four
# inverted groups 0.42 s).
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


class Handles(eqx.Module):
    """Handle points bound to the model.

    **Fields:** `sources` `(L, 3)` rest positions ``u_l``; `targets` `(L, 3)` goals
    ``u'_l``; `binding` their sparse weights (`(L, K)` indices and ``phi``);
    `weight` the scalar ``lambda`` of eq. 8; `cliques` (optional) their `CliquePairs`.
    """

    sources: Float[Array, "L 3"]
    targets: Float[Array, "L 3"]
    binding: Binding
    weight: Float[Array, ""]
    cliques: CliquePairs | None = None

    @property
    def indices(self) -> Int[Array, "L K"]:
        return self.binding.indices


def constraint_residuals(handles: Handles, nodes, transforms: RigidTransforms):
    """``sqrt(lambda) (D(u_l) - u'_l)``: `(L, 3)`."""
    d = blend(nodes, transforms, handles.sources, handles.binding)
    return jnp.sqrt(handles.weight) * (d - handles.targets)


def target_moments(handles: Handles, nodes: Float[Array, "n 3"]) -> Float[Array, "n 3 4"]:
    """``B_k = lambda sum_l phi_lk u'_l [u_l - g_k; 1]^T`` per node `(n, 3, 4)`: what the
    targets contribute to the handles' gradient (`reddeform_jax._linear.jacobian.handle_sums`),
    gathered once per set of targets."""
    idx, phi = handles.indices, handles.binding.weights
    rel = handles.sources[:, None, :] - nodes[idx]
    h = jnp.concatenate([rel, jnp.ones_like(rel[..., :1])], -1)  # (L, K, 4)
    goal = (handles.weight * phi)[..., None] * handles.targets[:, None, :]  # (L, K, 3)
    outer = goal[..., :, None] * h[..., None, :]
    return jax.ops.segment_sum(outer.reshape(-1, 3, 4), idx.reshape(-1), nodes.shape[0])


def fitted_start(handles: Handles, nodes: Float[Array, "n 3"]) -> RigidTransforms:
    """The start of a solve from rest: every node that supports handles at the rigid
    motion that best moves them (weighted by ``phi_j(u_l)``) to their targets, every other
    node at the identity.

    Per node a weighted Kabsch fit: ``R_j`` is the rotation nearest the cross-covariance
    ``sum_l phi_j(u_l) (u'_l - ubar'_j)(u_l - ubar_j)^T + mu_j I``, and ``t_j`` takes the
    weighted mean ``ubar_j`` to ``ubar'_j``. ``mu_j`` (1e-3 of the handles' spread, plus a
    floor for a node under one handle point) picks the smallest rotation among those the
    handles leave undetermined (a node under one point, or collinear points) instead of
    an arbitrary one. From the identity, a far-moved group of handles makes the first
    linearised steps over-rotate the nodes under it, which later steps must undo (10k
    nodes, the scaling benchmark's bend: 11 steps from the identity, 7 from here).
    """
    n = nodes.shape[0]
    idx = handles.binding.indices.reshape(-1)
    w = handles.binding.weights.reshape(-1)
    k = handles.binding.indices.shape[1]
    u = jnp.repeat(handles.sources, k, axis=0)
    v = jnp.repeat(handles.targets, k, axis=0)
    total = lambda x: jax.ops.segment_sum(x, idx, num_segments=n)
    mass = total(w)
    has = mass > 0
    safe = jnp.where(has, mass, 1.0)[:, None]
    u_bar, v_bar = total(w[:, None] * u) / safe, total(w[:, None] * v) / safe
    du, dv = u - u_bar[idx], v - v_bar[idx]
    cross = total(w[:, None, None] * dv[:, :, None] * du[:, None, :])
    spread = total(w * jnp.sum(du**2, axis=-1))
    floor = jnp.finfo(nodes.dtype).eps * mass  # normalised units: the spread is O(1)
    eye = jnp.eye(3, dtype=nodes.dtype)
    cross = cross + (1e-3 * spread + floor)[:, None, None] * eye
    left, _, right = jnp.linalg.svd(cross)
    # The nearest rotation, not a reflection: flip the least singular direction.
    left = left.at[:, :, 2].multiply(jnp.sign(jnp.linalg.det(left @ right))[:, None])
    rotation = jnp.where(has[:, None, None], left @ right, eye)
    # T_j(x) = R_j (x - g_j) + g_j + t_j takes u_bar to v_bar.
    moved = jnp.einsum("nab,nb->na", rotation, u_bar - nodes) + nodes
    translation = jnp.where(has[:, None], v_bar - moved, 0.0)
    return RigidTransforms(matrix_to_quat_wxyz(rotation), translation)


def constraint_jacobian_blocks(
    handles: Handles, nodes, transforms: RigidTransforms, *, frame: str = "node"
) -> Float[Array, "L K 3 6"]:
    """Blocks ``d r_l / d(increment of node indices[l, k])`` of the residuals.

    ``frame="node"``: increments ``(v, omega)`` about the current node centre ``p_j``;
    ``frame="world"``: the paper's ``(cbar, c)`` about the world origin.
    """
    idx, phi = handles.binding.indices, handles.binding.weights
    centre = (nodes + transforms.translation)[idx]  # p_j = T_j(g_j)
    rel = handles.sources[:, None, :] - nodes[idx]
    moved = jnp.einsum("lkab,lkb->lka", transforms.rotation_matrix[idx], rel) + centre
    if frame == "node":
        arm = moved - centre
    elif frame == "world":
        arm = moved
    else:
        raise ValueError(f"frame must be 'node' or 'world', got {frame!r}")
    return point_block(jnp.sqrt(handles.weight) * phi, arm)


def point_block(c: Float[Array, "*b"], arm: Float[Array, "*b 3"]) -> Float[Array, "*b 3 6"]:
    """``c [ I | -[arm]x ]``: how a point ``arm`` away from the rotation centre moves under
    a left increment ``(v, omega)``, scaled by ``c``."""
    eye = jnp.broadcast_to(jnp.eye(3, dtype=arm.dtype), arm.shape + (3,))
    return c[..., None, None] * jnp.concatenate([eye, -skew(arm)], axis=-1)


def paper_identity_gradients(handles: Handles):
    """The paper's §6 gradients of ``sum_l |u'_l - D(u_l)|^2`` at the identity pose, per
    node: ``(d/d cbar_j, d/d c_j)`` `(n_used, 3)` each, as `(L, K, 3)` contributions.

    ``d/d cbar_j = -2 w_j (u' - D(u))`` and ``d/d c_j = -2 w_j u x (u' - D(u))`` with
    ``D(u) = u`` at the identity.
    """
    phi = handles.binding.weights[..., None]
    miss = (handles.targets - handles.sources)[:, None, :]
    d_cbar = -2.0 * phi * miss
    d_c = -2.0 * phi * jnp.cross(handles.sources[:, None, :], miss)
    return d_cbar, d_c


class HandleGram(eqx.Module):
    """Per distinct pair ``q = (a, b)`` of `CliquePairs`, the sums over the handles that
    share it, with ``c_l = sqrt(lambda) phi_l`` and ``d_lk = u_l - g_k`` (rest frame):
    ``w = sum c_la c_lb``, ``da = sum c_la c_lb d_la``, ``db = sum c_la c_lb d_lb`` and
    ``m = sum c_la c_lb d_la d_lb^T``. With the arms ``R_k d_lk`` every handle block of
    ``J^T J`` is bilinear in them, so these sums give it exactly (see `BlockJacobian`).

    Each unordered pair is kept once, the block ``(b, a)`` being the transpose of ``(a,
    b)``: the sums run over both orders of every clique entry at half weight, so the
    handle part of ``J^T J`` is ``sum_q (C_q + C_q^T)`` (`reddeform_jax._linear.jacobian.
    RotatedGram`), a node's own block ``(a, a)`` included.
    """

    a: Int[Array, " Q"]
    b: Int[Array, " Q"]
    w: Float[Array, " Q"]
    da: Float[Array, "Q 3"]
    db: Float[Array, "Q 3"]
    m: Float[Array, "Q 3 3"]

    @classmethod
    def build(cls, handles: Handles, nodes) -> HandleGram:
        cl, idx = handles.cliques, handles.indices
        c = jnp.sqrt(handles.weight) * handles.binding.weights
        d = handles.sources[:, None, :] - nodes[idx]
        cc = 0.5 * (c[:, :, None] * c[:, None, :]).reshape(-1)
        shape = idx.shape + idx.shape[-1:] + (3,)
        dp = jnp.broadcast_to(d[:, :, None, :], shape).reshape(-1, 3)
        dq = jnp.broadcast_to(d[:, None, :, :], shape).reshape(-1, 3)
        # Entry (p, q) belongs to the pair (min, max) of its nodes.
        swapped = (idx[:, :, None] > idx[:, None, :]).reshape(-1, 1)
        da, db = jnp.where(swapped, dq, dp), jnp.where(swapped, dp, dq)
        q, num = cl.index.reshape(-1), cl.pairs.shape[0]
        seg = lambda x: jax.ops.segment_sum(x, q, num)
        m = seg(cc[:, None, None] * da[:, :, None] * db[:, None, :])
        return cls(cl.pairs[:, 0], cl.pairs[:, 1], seg(cc), seg(cc[:, None] * da),
                   seg(cc[:, None] * db), m)  # fmt: skip
