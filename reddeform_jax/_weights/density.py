"""Pair moments: the one abstraction behind every energy (design.md §3).

For affine maps ``T(x) = M x + b`` and any weighting density ``rho``,

    int rho(x) |A x + c|^2 dx = m0 (|A mu + c|^2 + tr(A Sigma A^T)),

with mass ``m0``, mean ``mu`` and covariance ``Sigma = L L^T`` of ``rho``. Taking
``A = M_j - M_k`` and ``c = b_j - b_k``, a pair term is exactly the squared norm of the
12-number residual ``sqrt(m0) [A mu + c ; vec(A L)]``. Energies differ only in how their
moments are computed (closed form or quadrature): see `reddeform_jax._energy.energy`.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._geometry.compiled import jit
from .._geometry.rigid import RigidTransforms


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
        """T, the number of energy terms (2P for per-ordered-neighbour kinds, else P)."""
        return self.mass.shape[0]


@jit  # one program when called eagerly, not one per array operation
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
    # NaN-safe sqrt: a zero-mass term (no material, an underflowed overlap) has a zero
    # residual and zero gradient, not inf * 0 = NaN.
    pos = moments.mass > 0
    root = jnp.where(pos, jnp.sqrt(jnp.where(pos, moments.mass, 1.0)), 0.0)
    return root[:, None] * jnp.concatenate([first, second], axis=1)


# --- Construction helpers: densities described by (mass, mean, covariance) --------------------


class Density(NamedTuple):
    """Moments of one density per term, before any pair weight is folded in.

    `mass` `(T,)`, `mean` `(T, 3)`, `cov` `(T, 3, 3)` and `chol` `(T, 3, 3)` with
    ``chol chol^T = cov`` (exact where a closed form gives it, else `safe_cholesky`).
    """

    mass: Float[Array, " T"]
    mean: Float[Array, "T 3"]
    cov: Float[Array, "T 3 3"]
    chol: Float[Array, "T 3 3"]


def isotropic_density(mass, mean, std) -> Density:
    """A density with covariance ``std^2 I``: the factor is ``std I`` exactly."""
    eye = jnp.eye(3, dtype=mean.dtype)
    return Density(mass, mean, (std**2)[:, None, None] * eye, std[:, None, None] * eye)


def safe_cholesky(cov: Float[Array, "T 3 3"], noise=0.0) -> Float[Array, "T 3 3"]:
    """A factor ``L`` of ``cov`` that stays finite (values and gradients) when ``cov`` is
    singular (planar or single-point samples) or zero (point masses).

    Factors ``cov + (eps tr(cov)/3 + noise) I`` with ``eps = 1e-13`` (float64) or ``1e-6``
    (float32): the energy's rotational part changes by that relative amount at most.
    ``noise`` `(T,)` or scalar is the size of the round-off of a covariance computed from
    samples (`sample_noise`): a covariance no larger than it is a point mass rounded (one
    sample carrying all the weight gives ``1e-33`` with eigenvalues of either sign, which
    factor to NaN), and gets the factor 0, as one of trace 0 does. The `where`
    substitutes the identity before factoring so that the unused branch has no NaN
    gradient either.
    """
    eps = 1e-13 if cov.dtype == jnp.float64 else 1e-6
    eye = jnp.eye(3, dtype=cov.dtype)
    scale = jnp.trace(cov, axis1=-2, axis2=-1) / 3.0
    noise = jnp.broadcast_to(jnp.asarray(noise, cov.dtype), scale.shape)
    ok = scale > noise
    shift = eps * scale + noise
    safe = jnp.where(ok[:, None, None], cov + shift[:, None, None] * eye, eye)
    return jnp.where(ok[:, None, None], jnp.linalg.cholesky(safe), 0.0)


def sample_noise(points: Float[Array, "T S 3"]) -> Float[Array, " T"]:
    """Round-off size of a covariance of ``points`` per term: ``(100 ulp(|x|))^2``, with
    ``|x|`` the largest coordinate (a centred square of numbers known to an ulp)."""
    ulp = jnp.finfo(points.dtype).eps * jnp.max(jnp.abs(points), axis=(-2, -1))
    return jax.lax.stop_gradient((100.0 * ulp) ** 2)


def _safe_divide(num, den):
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def moments_from_samples(points: Float[Array, "T S 3"], weights: Float[Array, "T S"]) -> Density:
    """Moments of the empirical densities ``sum_i weights[t, i] delta(x - points[t, i])``.

    Two passes (mean, then centred covariance) for accuracy. The identity of
    `pair_residuals` holds exactly for any such measure, so quadrature goes through here.
    A term of zero mass gets mean 0 and a zero factor (its residual is zero).
    """
    mass = jnp.sum(weights, axis=1)
    mean = _safe_divide(jnp.einsum("ts,tsa->ta", weights, points), mass[:, None])
    d = points - mean[:, None, :]
    cov = _safe_divide(jnp.einsum("ts,tsa,tsb->tab", weights, d, d), mass[:, None, None])
    return Density(mass, mean, cov, safe_cholesky(cov, sample_noise(points)))


def combine_densities(parts: Density, mask: Bool[Array, "T B"]) -> Density:
    """The sum of ``B`` densities per term (``parts`` fields `(T, B, ...)`), those with
    ``mask`` false left out: masses add, means average, covariances combine by the
    parallel-axis rule ``Sigma = sum m_b (Sigma_b + (mu_b - mu)(mu_b - mu)^T) / m``."""
    m = jnp.where(mask, parts.mass, 0.0)
    mass = jnp.sum(m, axis=1)
    mean = _safe_divide(jnp.einsum("tb,tba->ta", m, parts.mean), mass[:, None])
    d = parts.mean - mean[:, None, :]
    second = parts.cov + d[..., :, None] * d[..., None, :]
    cov = _safe_divide(jnp.einsum("tb,tbxy->txy", m, second), mass[:, None, None])
    return Density(mass, mean, cov, safe_cholesky(cov, sample_noise(parts.mean)))


def make_pair_moments(j, k, mass, density: Density) -> PairMoments:
    """`PairMoments` for terms ``(j, k)`` with total masses ``mass`` (pair weight folded in)
    and the mean and factor of ``density``."""
    return PairMoments(
        jnp.asarray(j, dtype=jnp.int32),
        jnp.asarray(k, dtype=jnp.int32),
        mass,
        density.mean,
        density.chol,
    )
