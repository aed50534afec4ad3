"""Closed-form moments of Gaussian weights and of their pairwise products (paper eq. 6, 7).

With ``w_j(x) = exp(-|x - g_j|^2 / 2 sigma_j^2)`` (design.md §3):

- ``int w_k = (2 pi sigma_k^2)^{3/2}``, mean ``g_k``, covariance ``sigma_k^2 I`` (eq. 7);
- ``w_j w_k = c_jk exp(-|x - mu_jk|^2 / 2 s_jk^2)`` with
  ``s_jk^2 = sigma_j^2 sigma_k^2 / (sigma_j^2 + sigma_k^2)``,
  ``mu_jk = (sigma_k^2 g_j + sigma_j^2 g_k) / (sigma_j^2 + sigma_k^2)``,
  ``c_jk = exp(-|g_j - g_k|^2 / 2 (sigma_j^2 + sigma_k^2))``, so
  ``int w_j w_k = c_jk (2 pi s_jk^2)^{3/2}``, mean ``mu_jk``, covariance ``s_jk^2 I`` (eq. 6).

Everything is smooth in ``g`` and ``sigma`` (no square roots of quantities that can vanish).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .density import Density, isotropic_density


def gaussian_node_density(nodes: Float[Array, "n 3"], sigma: Float[Array, " n"]) -> Density:
    """Moments of ``w_k`` itself for every node: `(n,)` terms."""
    mass = (2.0 * jnp.pi * sigma**2) ** 1.5
    return isotropic_density(mass, nodes, sigma)


def gaussian_product_density(
    g_j: Float[Array, "T 3"],
    g_k: Float[Array, "T 3"],
    sigma_j: Float[Array, " T"],
    sigma_k: Float[Array, " T"],
) -> Density:
    """Moments of ``w_j w_k`` per term: mass ``int w_j w_k``, mean ``mu_jk``, std ``s_jk``."""
    vj, vk = sigma_j**2, sigma_k**2
    v = vj + vk
    s2 = vj * vk / v
    mean = (vk[:, None] * g_j + vj[:, None] * g_k) / v[:, None]
    c = jnp.exp(-jnp.sum((g_j - g_k) ** 2, axis=-1) / (2.0 * v))
    mass = c * (2.0 * jnp.pi * s2) ** 1.5
    return isotropic_density(mass, mean, sigma_j * sigma_k / jnp.sqrt(v))


def gaussian_normalized_overlap(g_j, g_k, sigma_j, sigma_k) -> Float[Array, " T"]:
    """``<w_j, w_k> / (|w_j| |w_k|) = c_jk (2 sigma_j sigma_k / (sigma_j^2 + sigma_k^2))^{3/2}``,
    in ``(0, 1]``, 1 only for identical Gaussians."""
    v = sigma_j**2 + sigma_k**2
    c = jnp.exp(-jnp.sum((g_j - g_k) ** 2, axis=-1) / (2.0 * v))
    return c * (2.0 * sigma_j * sigma_k / v) ** 1.5
