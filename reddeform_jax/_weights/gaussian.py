"""Closed-form moments of Gaussian weights and of their pairwise products (paper eq. 6, 7).

With ``w_j(x) = exp(-|x - g_j|^2 / 2 sigma_j^2)`` (design.md §3):

- ``int w_k = (2 pi sigma_k^2)^{3/2}``, mean ``g_k``, covariance ``sigma_k^2 I`` (eq. 7);
- ``w_j w_k = c_jk exp(-|x - mu_jk|^2 / 2 s_jk^2)`` with
  ``s_jk^2 = sigma_j^2 sigma_k^2 / (sigma_j^2 + sigma_k^2)``,
  ``mu_jk = (sigma_k^2 g_j + sigma_j^2 g_k) / (sigma_j^2 + sigma_k^2)``,
  ``c_jk = exp(-|g_j - g_k|^2 / 2 (sigma_j^2 + sigma_k^2))``, so
  ``int w_j w_k = c_jk (2 pi s_jk^2)^{3/2}``, mean ``mu_jk``, covariance ``s_jk^2 I`` (eq. 6).

Everything is smooth in ``g`` and ``sigma`` (no square roots of quantities that can vanish).

The family `Gaussian` multiplies the Gaussian by a C2 cut-off at ``cutoff sigma_j`` so that
its support is a ball and the binding can hold every node that reaches a point (a
continuous blend, design.md §2). The closed forms above are of the *untapered* Gaussian; the
energies' ``method="analytic"`` uses them, ``method="quadrature"`` integrates the tapered
weights themselves (design.md §2 gives the measured difference).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .density import Density, isotropic_density
from .family import AbstractWeightFamily, smooth_cutoff
from .quadrature import GaussHermite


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


class Gaussian(AbstractWeightFamily):
    """``exp(-|x - g_j|^2 / 2 sigma_j^2)``, tapered to 0 at ``cutoff sigma_j``.

    **Fields:**
    - `cutoff`: the support radius in widths (default 1.25), or `None` for the untapered
      Gaussian, which a point sees only through its `k_support` nearest nodes (the
      truncation makes the blend discontinuous where the K-th and (K+1)-th nearest nodes
      swap: kept for comparison and for exact closed forms).
    - `taper_start`: where the taper begins, as a share of the support radius (default
      0: the taper spans the whole support): the weight is exactly the Gaussian inside
      ``taper_start cutoff sigma_j`` and falls to 0 with two continuous derivatives at
      ``cutoff sigma_j``.

    The default keeps the binding about as small as the 8 nearest nodes of the untapered
    family (on a surface sampled by farthest points, a point is reached by about 5 nodes
    on average and K, the most any vertex needs, is 10 to 12), so deforming and solving
    cost about what they did; a wider support (``cutoff=2``: K about 33) is smoother and
    nearer the Gaussian's closed forms, and costs several times more (design.md §2).

    ``sigma_j`` is the standard deviation; the default is the node spacing.
    """

    cutoff: float | None = eqx.field(static=True, default=1.25)
    taper_start: float = eqx.field(static=True, default=0.0)
    name: ClassVar[str] = "gaussian"

    def __check_init__(self):
        if self.cutoff is not None and not (np.isfinite(self.cutoff) and self.cutoff > 0):
            raise ValueError(f"cutoff must be a positive number or None, got {self.cutoff!r}")
        if not 0 <= self.taper_start < 1:
            raise ValueError(f"taper_start must be in [0, 1), got {self.taper_start!r}")

    def weight(self, offset, width):
        r2 = jnp.sum(offset**2, axis=-1)
        w = jnp.exp(-r2 / (2.0 * width**2))
        if self.cutoff is None:
            return w
        q = r2 / (self.cutoff * width) ** 2
        return w * smooth_cutoff(q, self.taper_start**2)

    def default_width(self, spacing):
        return np.asarray(spacing, dtype=np.float64)

    def support_radius(self, width):
        return None if self.cutoff is None else self.cutoff * width

    def proposal_scale(self, width, k_support):
        return width

    def node_density(self, nodes, width):
        return gaussian_node_density(nodes, width)

    def product_density(self, g_j, g_k, s_j, s_k):
        return gaussian_product_density(g_j, g_k, s_j, s_k)

    def normalized_overlap(self, g_j, g_k, s_j, s_k):
        return gaussian_normalized_overlap(g_j, g_k, s_j, s_k)

    def default_quadrature(self):
        # Order 3 is exact for the untapered Gaussian; the tapered one is not a Gaussian
        # times a polynomial and converges slowly (generalized energy, bunny, 300 nodes:
        # order 8 is 6% from a converged grid rule, order 12 1%; design.md §2).
        return GaussHermite(3 if self.cutoff is None else 8)

    def quadrature_exact(self, rule):
        return self.cutoff is None and isinstance(rule, GaussHermite) and rule.order >= 2
