"""Closed-form moments of one Wendland C2 weight ``(1-r)^4 (4r+1)``, ``r = |x - g|/h``.

Expanding, ``(1-r)^4 (4r+1) = 1 - 10 r^2 + 20 r^3 - 15 r^4 + 4 r^5``, so
``int w = 4 pi h^3 int_0^1 (...) r^2 dr = 4 pi h^3 / 42`` and
``int x_a^2 w = (4 pi h^5 / 3) int_0^1 (...) r^4 dr = 4 pi h^5 / 630``: the covariance is
``h^2 / 15 I``. Products of two Wendland weights have no such closed form (use quadrature).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .density import Density, isotropic_density


def wendland_node_density(nodes: Float[Array, "n 3"], radius: Float[Array, " n"]) -> Density:
    """Moments of every ``w_k``: mass ``2 pi h^3 / 21``, mean ``g_k``, std ``h / sqrt(15)``."""
    return isotropic_density(2.0 * jnp.pi * radius**3 / 21.0, nodes, radius / jnp.sqrt(15.0))
