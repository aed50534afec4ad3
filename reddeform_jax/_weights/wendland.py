"""Closed-form moments of one Wendland C2 weight ``(1-r)^4 (4r+1)``, ``r = |x - g|/h``.

Expanding, ``(1-r)^4 (4r+1) = 1 - 10 r^2 + 20 r^3 - 15 r^4 + 4 r^5``, so
``int w = 4 pi h^3 int_0^1 (...) r^2 dr = 4 pi h^3 / 42`` and
``int x_a^2 w = (4 pi h^5 / 3) int_0^1 (...) r^4 dr = 4 pi h^5 / 630``: the covariance is
``h^2 / 15 I``. Products of two Wendland weights have no such closed form (use quadrature).
"""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .density import Density, isotropic_density
from .family import AbstractWeightFamily, safe_norm


def wendland_node_density(nodes: Float[Array, "n 3"], radius: Float[Array, " n"]) -> Density:
    """Moments of every ``w_k``: mass ``2 pi h^3 / 21``, mean ``g_k``, std ``h / sqrt(15)``."""
    return isotropic_density(2.0 * jnp.pi * radius**3 / 21.0, nodes, radius / jnp.sqrt(15.0))


class Wendland(AbstractWeightFamily):
    """Wendland's C2 function ``(1-r)^4 (4r+1)``, ``r = |x - g_j| / h_j < 1``, else 0.

    ``sigma_j`` is the support radius ``h_j`` (default 2.5 times the node spacing). The
    weight is compactly supported and C2 as it is, so the binding holds every node whose
    ball contains the point and the blend is C2 wherever the weights' sum is positive.
    """

    name: ClassVar[str] = "wendland"

    def weight(self, offset, width):
        r = jnp.minimum(safe_norm(offset) / width, 1.0)
        return (1.0 - r) ** 4 * (4.0 * r + 1.0)

    def default_width(self, spacing):
        return 2.5 * np.asarray(spacing, dtype=np.float64)

    def support_radius(self, width):
        return width

    def proposal_scale(self, width, k_support):
        return width * 15.0**-0.5

    def node_density(self, nodes, width):
        return wendland_node_density(nodes, width)
