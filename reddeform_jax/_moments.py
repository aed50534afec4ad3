"""Pair moments: the one abstraction behind every energy (DESIGN §3).

For affine maps ``T(x) = M x + b`` and any weighting density ``rho``,

    int rho(x) |A x + c|^2 dx = m0 (|A mu + c|^2 + tr(A Sigma A^T)),

with mass ``m0``, mean ``mu`` and covariance ``Sigma = L L^T`` of ``rho``. Taking
``A = M_j - M_k`` and ``c = b_j - b_k``, a pair term is exactly the squared norm of the
12-number residual ``sqrt(m0) [A mu + c ; vec(A L)]``. Energies differ only in how their
moments are computed (closed form or quadrature): see `reddeform_jax._energy`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._rigid import RigidTransforms


class PairMoments(eqx.Module):
    """Moments of one weighting density per energy term coupling nodes ``j`` and ``k``.

    **Fields** (T terms):
    - `j`, `k`: `(T,)` int node indices of each term.
    - `mass`: `(T,)` ``m0`` (any pair weight folded in), non-negative.
    - `mean`: `(T, 3)` ``mu``.
    - `chol`: `(T, 3, 3)` a factor ``L`` with ``L L^T = Sigma`` (zero for point masses).
    """

    j: Int[Array, " T"]
    k: Int[Array, " T"]
    mass: Float[Array, " T"]
    mean: Float[Array, "T 3"]
    chol: Float[Array, "T 3 3"]

    @property
    def num_terms(self) -> int:
        return self.mass.shape[0]


def pair_residuals(
    moments: PairMoments, nodes: Float[Array, "n 3"], transforms: RigidTransforms
) -> Float[Array, "T 12"]:
    """``sqrt(m0) [ T_j(mu) - T_k(mu) ; vec((R_j - R_k) L) ]`` per term.

    Its squared sum is the energy ``sum m0 (|Delta(mu)|^2 + tr(Delta_M Sigma Delta_M^T))``.
    Written node-centred (``T_j(mu) = R_j (mu - g_j) + g_j + t_j``) for accuracy.
    """
    r = transforms.rotation_matrix
    j, k, mu = moments.j, moments.k, moments.mean

    def at(i):
        return jnp.einsum("tab,tb->ta", r[i], mu - nodes[i]) + nodes[i] + transforms.translation[i]

    first = at(j) - at(k)
    second = jnp.einsum("tab,tbc->tac", r[j] - r[k], moments.chol).reshape(-1, 9)
    return jnp.sqrt(moments.mass)[:, None] * jnp.concatenate([first, second], axis=1)
