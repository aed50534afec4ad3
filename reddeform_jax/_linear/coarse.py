"""A coarse level for the normal equations: clusters of nodes that move rigidly together.

Block Jacobi resolves what is local and leaves the smooth, long-range modes (a long shape
bending slowly) to CG, whose iterations then grow with the number of nodes; near a
minimiser the gradient is made of little else. The coarse space gives every cluster one
rigid increment ``(V, Omega)`` about its centre ``c``; node ``i`` of the cluster moves by
``(v_i, omega_i) = (V + Omega x (p_i - c), Omega)`` (``p_i`` the node's current centre),
which is exactly how a rigid motion of the cluster moves its nodes, so a global rigid
motion is in the coarse space and costs no energy there.

In the arms-and-scales form of the terms' Jacobians the coarse Jacobian ``J P`` is again a
`BlockJacobian`, over the clusters: every term re-measures each arm from its cluster's
centre instead of the node centre ``p_i`` (``a -> a + p_i - c``,
`AbstractTermJacobian.coarsened`). Its normal matrix
``P^T J^T J P`` is small, assembled densely and factorised once per linear solve; the
preconditioner adds its correction ``P (P^T J^T J P)^-1 P^T`` to block Jacobi (two-level
additive Schwarz).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.tree_util import Partial
from jaxtyping import Array, Float, Int

from .._terms.term import point_gram
from .jacobian import BlockJacobian
from .spd import spd_solver

NODES_PER_CLUSTER = 8
# `CoarseLevel._rigid_floor`'s share of a cluster's energy stiffness.
RIGID_FLOOR = 1e-3


class Clusters(eqx.Module):
    """A partition of the nodes: `labels` `(n,)` in ``[0, num)``."""

    labels: Int[Array, " n"]
    num: int = eqx.field(static=True)

    @classmethod
    def farthest_point(cls, nodes: Float[Array, "n 3"], num: int) -> Clusters:
        """``num`` farthest-point centres among the nodes (the first node first), every
        node in the cluster of its nearest centre. Traceable: O(num n) work, no host step,
        so it runs inside the compiled solve whatever the nodes."""
        nodes = jax.lax.stop_gradient(nodes)
        dist2 = lambda i: jnp.sum((nodes - nodes[i]) ** 2, axis=-1)

        def pick(i, state):
            chosen, d2 = state
            nxt = jnp.argmax(d2).astype(jnp.int32)
            return chosen.at[i].set(nxt), jnp.minimum(d2, dist2(nxt))

        chosen = jnp.zeros(num, jnp.int32)
        chosen, _ = jax.lax.fori_loop(1, num, pick, (chosen, dist2(0)))
        centres = nodes[chosen]
        d2 = jnp.sum((nodes[:, None, :] - centres[None, :, :]) ** 2, axis=-1)
        # Each centre is a node at distance 0 from itself: no cluster is empty.
        return cls(jnp.argmin(d2, axis=1).astype(jnp.int32), num)

    @staticmethod
    def size_for(num_nodes: int, max_clusters: int) -> int:
        """How many clusters for ``num_nodes`` nodes: about ``2 sqrt(n)``, with at least
        `NODES_PER_CLUSTER` nodes each and at most ``max_clusters`` (the coarse level is
        inverted densely, at a cost cubic in its size, once per preconditioner build).
        Measured on the scaling and armadillo cases: n / 8 clusters suit 300 nodes, n / 16
        to n / 24 suit 1,000 (0.45 s -> 0.32 s for the full solve; n / 32 is slower)."""
        by_size = round(2.0 * num_nodes**0.5)
        return max(1, min(max_clusters, num_nodes // NODES_PER_CLUSTER, by_size))


class CoarseLevel(eqx.Module):
    """The clusters with their centres ``c`` `(num, 3)` and every node's offset
    ``d_i = p_i - c`` from its cluster's centre."""

    clusters: Clusters
    centre: Float[Array, "c 3"]
    offset: Float[Array, "n 3"]

    @classmethod
    def build(cls, clusters: Clusters, centres: Float[Array, "n 3"]) -> CoarseLevel:
        lab, num = clusters.labels, clusters.num
        count = jax.ops.segment_sum(jnp.ones_like(centres[:, 0]), lab, num)
        mean = jax.ops.segment_sum(centres, lab, num) / count[:, None]
        return cls(clusters, mean, centres - mean[lab])

    def prolong(self, xc: Float[Array, "c 6"]) -> Float[Array, "n 6"]:
        """``P xc``: every node moved by its cluster's rigid increment."""
        x = xc[self.clusters.labels]
        return jnp.concatenate([x[:, :3] + jnp.cross(x[:, 3:], self.offset), x[:, 3:]], -1)

    def restrict(self, r: Float[Array, "n 6"]) -> Float[Array, "c 6"]:
        """``P^T r``: forces summed per cluster, with their torques about its centre."""
        torque = r[:, 3:] + jnp.cross(self.offset, r[:, :3])
        rc = jnp.concatenate([r[:, :3], torque], -1)
        return jax.ops.segment_sum(rc, self.clusters.labels, self.clusters.num)

    def jacobian(self, jac: BlockJacobian) -> BlockJacobian:
        """``J P`` as a `BlockJacobian` over the clusters (every term's arms re-measured
        from the cluster centres)."""
        lab, d, num = self.clusters.labels, self.offset, self.clusters.num
        return BlockJacobian(tuple(t.coarsened(lab, d, num) for t in jac.terms), None, None, num)

    def gram(self) -> Float[Array, "c 6 6"]:
        """``P^T P`` per cluster (the coarse image of a damping ``mu I``)."""
        eye = jnp.zeros((6, 6), self.offset.dtype).at[3:, 3:].set(jnp.eye(3))
        blocks = point_gram(jnp.ones_like(self.offset[:, 0]), self.offset) + eye
        return jax.ops.segment_sum(blocks, self.clusters.labels, self.clusters.num)

    def correction(self, jac: BlockJacobian, damping=0.0, precision="single") -> Partial:
        """``r -> P (P^T (J^T J + damping I) P)^-1 P^T r``, factorised once; `precision`
        of its stored inverse as for `reddeform_jax._linear.spd.spd_solver`."""
        num = self.clusters.num
        mat = self.jacobian(jac).dense_normal()
        damp = jnp.zeros((num, num, 6, 6), mat.dtype).at[jnp.arange(num), jnp.arange(num)].set(
            damping * self.gram()
        )
        mat = mat + jnp.transpose(damp, (0, 2, 1, 3)).reshape(6 * num, 6 * num)
        mat = mat + self._rigid_floor(jac, mat)
        # Clusters that nothing constrains (or a rank-deficient cluster) keep it invertible.
        scale = jnp.trace(mat) / mat.shape[0]
        eye = jnp.eye(6 * num, dtype=mat.dtype)
        mat = mat + (1e-10 * scale + jnp.finfo(mat.dtype).tiny) * eye
        return Partial(_correct, self, spd_solver(mat[None], precision))

    def _rigid_floor(
        self, jac: BlockJacobian, mat: Float[Array, "dof dof"]
    ) -> Float[Array, "dof dof"]:
        """``Q U diag(max(nu - s, 0)) U^T Q^T``, for ``Q`` an orthonormal basis of the
        global rigid motions in the coarse space, ``Q^T mat Q = U diag(s) U^T`` the
        stiffness of the coarse matrix ``mat`` along them and ``nu`` `RIGID_FLOOR` of a
        cluster's energy stiffness: it lifts every rigid motion stiffer than ``nu`` by
        nothing and the others to ``nu``.

        Handles that pin fewer than three independent points leave some global rigid
        motions free: the coarse matrix is singular there but for the steps' tiny
        regularisation, and its inverse, stored in single precision (`spd_solver`),
        would round every other mode away against the ``1 / mu`` of those. Lifting them
        to about the energy's stiffness keeps the inverse accurate. Where the handles pin
        the rigid motions the floor is zero and the preconditioner that of the plain
        coarse matrix: a floor of ``nu`` on every rigid motion, pinned or not, spoilt the
        inverse of the soft modes that overlap them (the scaling box at 500 nodes: 111
        CG iterations per solve against 138 with it). The rhs of a step has no component
        along a free motion, so CG need not resolve it."""
        num, dtype = self.clusters.num, self.offset.dtype
        eye = jnp.eye(3, dtype=dtype)
        c = self.centre - jnp.mean(self.centre, axis=0)
        # Translations: (e_a, 0) in every cluster; rotations: (e_a x c, e_a).
        eyes = jnp.broadcast_to(eye, (num, 3, 3))
        arms = jnp.swapaxes(jnp.cross(eye[None], c[:, None, :]), 1, 2)  # [:, :, a] = e_a x c
        move = jnp.concatenate([eyes, jnp.zeros_like(eyes)], 1)
        turn = jnp.concatenate([arms, eyes], 1)
        q, _ = jnp.linalg.qr(jnp.concatenate([move, turn], -1).reshape(6 * num, 6))
        nu = RIGID_FLOOR * jac.stiffness() * (jac.num_nodes / num)
        # A preconditioner's part: never differentiated (and eigh's derivative is not
        # defined where the pinned stiffnesses coincide).
        s, u = jnp.linalg.eigh(q.T @ jax.lax.stop_gradient(mat) @ q)
        lifted = q @ u
        return (lifted * jnp.maximum(nu - s, 0.0)) @ lifted.T


def _correct(level: CoarseLevel, solver, r):
    xc = solver(level.restrict(r).reshape(1, -1))
    return level.prolong(xc.reshape(level.clusters.num, 6))
