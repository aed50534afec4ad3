"""The binding of points to the nodes that support them (design.md §2).

A point binds to K nodes, its K nearest (indices and normalised weights), computed once per
point set, so that deforming N points costs O(N K). For a family whose weights vanish
outside a ball about each node (`AbstractWeightFamily.support_radius`), K is chosen by the
model so that the K nearest nodes hold every node that reaches the point (`needed_support`):
then the normalised weights are exactly ``w_j / sum_k w_k`` over all nodes, as continuous as
the family. A point that some node beyond its K nearest still reaches is reported
(`Binding.dropped`) rather than silently cut.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import scipy.spatial
from jaxtyping import Array, Float, Int, UInt8

from .._geometry.compiled import jit
from .._geometry.neighbours import nearest_nodes
from .._geometry.triangles import closest_barycentric


class Binding(eqx.Module):
    """Points bound to their K supporting nodes, computed once per point set.

    **Fields:**
    - `indices`: `(N, K)` int, the nodes that support each point (nearest first; a
      concrete binding of a family with ball supports from `ReducedModel.bind` has only
      as many columns as some point has nodes of positive weight, `compacted`).
    - `weights`: `(N, K)` normalised weights ``phi_j(x) = w_j(x) / sum_k w_k(x)``; each row
      sums to 1. Differentiable in the points and in the model's ``nodes`` and ``sigma``.
    - `raw_sum`: `(N,)` the un-normalised ``sum_k w_k(x)`` (0 means "outside every support").
    - `dropped`: `(N,)` the un-normalised weight of the (K+1)-th nearest node, which the
      binding leaves out: 0 where the K nodes hold every node that reaches the point (for a
      family with ball supports, as far as the (K+1)-th nearest node tells; always 0 for
      families supported by their K nearest nodes). Positive means the budget K was too
      small there and the weights are cut (the blend may jump).
    """

    indices: Int[Array, "N K"]
    weights: Float[Array, "N K"]
    raw_sum: Float[Array, " N"]
    dropped: Float[Array, " N"]


class SurfaceSupport(eqx.Module):
    """How the points of a mesh model weigh their nodes: each point lies nearest to one
    face, and binds to the union of its three corners' node sets, a node counted with
    the share ``m_j(x) = sum_v beta_v(x) [j in S_v]`` of the corners whose set holds it,
    ``beta`` the barycentric coordinates of the face's point closest to ``x``. Its weight
    is ``m_j(x) w_j(x)`` before normalisation.

    **Fields:**
    - `held`: `(N, U)` uint8, bit ``v`` set where corner ``v``'s set holds the slot's node
      (a padding slot has none: its share and weight are 0).
    - `corners`: `(N, 3, 3)` the corners of each point's face.
    - `far`: `(N, 3)` int, each corner's first node beyond its set (for families with
      `extra_lookup`, whose reach is then ``sum_v beta_v reach_v``), or None;
      `every_node_bound` (static): the sets hold every node, and `far` is their last.
    """

    held: UInt8[Array, "N U"]
    corners: Float[Array, "N 3 3"]
    far: Int[Array, "N 3"] | None = None
    every_node_bound: bool = eqx.field(static=True, default=False)

    def shares(self, points) -> tuple[Float[Array, "N U"], Float[Array, "N 3"]]:
        """``m_j(x)`` `(N, U)` of every slot, and the barycentric coordinates `(N, 3)`."""
        beta = closest_barycentric(self.corners, points)
        # Three masks of (N, U), not a product over a minor axis of 3 (2.4x slower).
        share = sum(beta[:, v, None] * ((self.held >> v) & 1).astype(beta.dtype)
                    for v in range(3))  # fmt: skip
        return share, beta

    def reordered(self, order: np.ndarray) -> SurfaceSupport:
        """The slots taken in ``order`` `(N, U')` (concrete)."""
        held = np.take_along_axis(np.asarray(self.held), order, axis=1)
        return SurfaceSupport(jnp.asarray(held), self.corners, self.far, self.every_node_bound)


def has_ball_support(family) -> bool:
    """Whether the family's weights vanish outside a ball about each node."""
    return family.support_radius(np.ones(1)) is not None


def support_size(family, k_support: int, num_nodes: int) -> int:
    """How many nearest nodes `bind` looks up per point: K, and one more where the family
    uses it (Sumner's ``d_max``, or the budget check of ball supports) and there is one."""
    k = min(k_support, num_nodes)
    extra = max(family.extra_lookup, 1 if has_ball_support(family) else 0)
    return min(k + extra, num_nodes)


def bind(family, nodes, sigma, points, k_support: int, indices=None,
         surface: SurfaceSupport | None = None) -> Binding:
    """Bind ``points`` `(N, 3)` to their ``k_support`` nearest nodes with normalised weights.

    ``family`` is an `AbstractWeightFamily`. Cost O(N K) to evaluate (plus the neighbour
    search, skipped when ``indices`` `(N, k)` from `nearest_nodes` with
    ``k = support_size(...)`` are given); the result is reused by every deformation of
    the same points. With ``surface`` (a mesh model's `SurfaceSupport`), ``indices`` are
    its ``U = k_support`` slots and each weight is multiplied by the slot's share.
    """
    n = nodes.shape[0]
    k = min(k_support, n)
    if indices is None:
        indices = nearest_nodes(nodes, points, support_size(family, k_support, n))
    return _bound(family, nodes, sigma, points, indices, k, surface)


def compacted(binding: Binding) -> Binding:
    """A concrete `binding` with its columns cut to the most nodes of positive weight any
    point has, `(N, K')` with ``K' <= K``: each row's nodes of positive weight first, in
    the order they had (nearest first), then nodes of weight 0. The same blend, with
    fewer slots to gather: a ball-support K is the rank of the farthest node that reaches
    some point, which is more than the nodes reaching any one point (1000 tapered
    Gaussian nodes, 1M points in their box: K = 20, 13 columns kept, the deform 55 -> 29
    ms; XLA's CPU backend gathers much more slowly past about 12 slots). Host code."""
    w = np.asarray(binding.weights)
    order = positive_first(w > 0)
    if order is None:
        return binding
    take = lambda a: jnp.asarray(np.take_along_axis(np.asarray(a), order, axis=1))
    return Binding(take(binding.indices), take(w), binding.raw_sum, binding.dropped)


def compacted_support(family, nodes, sigma, points, k_support: int, indices, surface=None):
    """For concrete arguments: the support table ``indices`` `(N, k)` (as
    `reddeform_jax._model.model.ReducedModel.support_indices` gives it) with its first
    ``K = min(k_support, num_nodes)`` columns cut to ``K' <= K`` slots as `compacted`
    cuts a binding (each row's nodes of positive weight first), the columns after them
    (the budget column of ball supports) kept after the slots; and the mask `(N, K')` of
    positive weights in the slots. Binding with ``k_support = K'`` gives the same blend.
    Host code, for ball-support families (elsewhere no weight is exactly 0). With a
    ``surface`` (whose slots are all the columns), returns its slots reordered too, as a
    third value."""
    b = bind(family, nodes, sigma, points, k_support, indices, surface)
    positive = np.asarray(b.weights) > 0
    order = positive_first(positive)
    if order is None:
        return (indices, positive) if surface is None else (indices, positive, surface)
    table = np.asarray(indices)
    slots = positive.shape[1]
    head = np.take_along_axis(table[:, :slots], order, axis=1)
    out = (jnp.asarray(np.concatenate([head, table[:, slots:]], 1)),
           np.take_along_axis(positive, order, axis=1))  # fmt: skip
    return out if surface is None else out + (surface.reordered(order),)


def positive_first(positive: np.ndarray) -> np.ndarray | None:
    """For a mask `(N, K)` of positive weights, the column order `(N, K')` that puts each
    row's positive entries first, in their order, and keeps as many columns as the
    fullest row has (at least one); None where that is all ``K``."""
    slots = max(int(positive.sum(axis=1).max(initial=0)), 1)
    if slots >= positive.shape[1]:
        return None
    return np.argsort(~positive, axis=1, kind="stable")[:, :slots]


# One program wherever it is called: called eagerly, its array operations would each
# compile a program of their own (about 30 per family and shape).
@jit
def _bound(family, nodes, sigma, points, indices, k: int, surface=None) -> Binding:
    idx = indices[:, :k]
    d_max = share = None
    if surface is not None:
        share, beta = surface.shares(points)
    if family.extra_lookup:
        if surface is None:
            far = indices[:, -1]
            d_max = family.reach(points, nodes[far], sigma[far], k == nodes.shape[0])
        else:  # each corner's reach, blended as the shares are
            far, every = surface.far, surface.every_node_bound
            reach = [family.reach(points, nodes[far[:, v]], sigma[far[:, v]], every)
                     for v in range(3)]  # fmt: skip
            d_max = sum(beta[:, v] * reach[v] for v in range(3))
    w = family.weight_at_points(nodes[idx], sigma[idx], points, d_max)
    if share is not None:
        w = w * share
    dropped = jnp.zeros(w.shape[:1], w.dtype)
    if has_ball_support(family) and indices.shape[1] > k:
        far = indices[:, k]
        dropped = family.weight(points - nodes[far], sigma[far])
    total = jnp.sum(w, axis=-1)
    safe = jnp.where(total > 0, total, 1.0)
    return Binding(idx, w / safe[:, None], total, dropped)


def needed_support(family, nodes, sigma, points) -> np.ndarray:
    """For each of ``points`` `(N, 3)`, the smallest K whose K nearest nodes hold every node
    with a positive weight there: `(N,)` int, 0 for a point no node reaches. Exact (a
    KD-tree ball query of the largest support radius, then the family's own weights);
    host code, for concrete arrays of a family with ball supports."""
    g = np.asarray(nodes, dtype=np.float64)
    s = np.asarray(sigma, dtype=np.float64)
    x = np.asarray(points, dtype=np.float64)
    radius = float(np.max(np.asarray(family.support_radius(s))))
    tree = scipy.spatial.cKDTree(g)
    # The candidates of a point are every node within the largest radius, so every node
    # nearer than a candidate is a candidate too: a candidate's rank among them, in
    # distance order, is its rank among all nodes.
    count = np.asarray(tree.query_ball_point(x, radius, return_length=True))
    width = int(count.max(initial=0))
    if width == 0:
        return np.zeros(len(x), np.int64)
    need = np.zeros(len(x), np.int64)
    rows = np.arange(len(x))
    for start in range(0, len(x), 8192):  # bounded memory: a block of points at a time
        sl = slice(start, start + 8192)
        d, j = tree.query(x[sl], k=min(width, len(g)))
        d, j = d.reshape(len(d), -1), j.reshape(len(j), -1)
        inside = np.isfinite(d)
        j = np.where(inside, j, 0)
        w = np.asarray(_weights(family, x[sl, None, :] - g[j], s[j]))
        positive = inside & (w > 0)
        last = np.where(positive, np.arange(1, j.shape[1] + 1)[None, :], 0).max(axis=1)
        # Nodes tied in distance with the farthest one needed may come in either order
        # from another neighbour search (the binding's): count every one of them.
        far = np.take_along_axis(d, np.maximum(last - 1, 0)[:, None], axis=1)
        tied = np.sum(inside & (d <= far * (1 + 1e-12)), axis=1)
        need[rows[sl]] = np.where(last > 0, np.maximum(last, tied), 0)
    return need


@jit
def _weights(family, offsets, sigma):
    return family.weight(offsets, sigma)


def face_node_sets(faces: np.ndarray, vertex_sets: np.ndarray, num_nodes: int):
    """For every face `(F, 3)`, the union of its corners' node sets ``vertex_sets`` `(V, K)`
    (distinct nodes, corner 0's set first, in its order, then what corners 1 and 2 add),
    padded to the widest union ``U`` with distinct nodes that no corner holds; and which
    corners hold each slot's node. Returns `(F, U)` int32 and `(F, U)` uint8 with bit
    ``v`` set where corner ``v`` holds it (a padding slot is held by none, so its share
    and weight are 0). Host code."""
    faces = np.asarray(faces, dtype=np.int64)
    sets = np.asarray(vertex_sets, dtype=np.int64)
    k = sets.shape[1]
    joined = sets[faces].reshape(len(faces), 3 * k)  # corner by corner
    order = np.argsort(joined, axis=1, kind="stable")
    ranked = np.take_along_axis(joined, order, axis=1)
    first = np.ones(ranked.shape, dtype=bool)
    first[:, 1:] = ranked[:, 1:] != ranked[:, :-1]
    # Each distinct node at its first position in `joined`, those positions in order.
    at = np.sort(np.where(first, order, 3 * k), axis=1)
    width = int(first.sum(axis=1).max(initial=1))
    at = at[:, :width]
    real = at < 3 * k
    union = np.take_along_axis(joined, np.minimum(at, 3 * k - 1), axis=1)
    held = np.zeros(union.shape, dtype=np.uint8)
    for start in range(0, len(faces), 4096):  # bounded memory
        rows = slice(start, start + 4096)
        corner = (union[rows, :, None, None] == sets[faces[rows]][:, None, :, :]).any(-1)
        held[rows] = (corner & real[rows, :, None]) @ np.array([1, 2, 4], dtype=np.uint8)
    if not real.all():
        # Padding: the lowest node ids that the row lacks (among the first 2U ids, or all
        # nodes where there are fewer, at least U - |union| of them are missing).
        ids = np.arange(min(num_nodes, 2 * width))
        for start in range(0, len(faces), 4096):  # bounded memory
            rows = slice(start, start + 4096)
            lacks = ~((union[rows, :, None] == ids) & real[rows, :, None]).any(axis=1)
            spare = ids[np.argsort(~lacks, axis=1, kind="stable")]
            # The j-th padding slot of a row takes the row's j-th spare id.
            slot = np.cumsum(~real[rows], axis=1) - 1
            pad = np.take_along_axis(spare, np.maximum(slot, 0), axis=1)
            union[rows] = np.where(real[rows], union[rows], pad)
    return union.astype(np.int32), held
