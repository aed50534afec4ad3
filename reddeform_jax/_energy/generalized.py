"""The generalized deformation energy, pair form (paper eq. 6)."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from .._weights.density import PairMoments, make_pair_moments
from .._weights.quadrature import AbstractQuadrature
from .abstract import AbstractEnergy


class Generalized(AbstractEnergy):
    """``sum_(j,k) c_jk int w_j w_k |T_j(x) - T_k(x)|^2 dx``, one term per pair: the
    density of term ``(j, k)`` is ``c_jk w_j w_k``.

    With the paper's ``tau_jk = 1 / int w_j w_k`` (`"inverse_overlap"`, the default) every
    term's density has mass 1. For Gaussians ``w_j w_k`` is a Gaussian of variance
    ``s^2 = sigma_j^2 sigma_k^2 / (sigma_j^2 + sigma_k^2)`` about
    ``mu_jk = (sigma_k^2 g_j + sigma_j^2 g_k) / (sigma_j^2 + sigma_k^2)``, so a term is
    ``|Delta(mu_jk)|^2 + s^2 |R_j - R_k|_F^2`` (design.md §3). Not defined for cells (every
    product vanishes); analytically only for families with a closed-form product.

    **Fields:** `pair_weight`, `method`, `quadrature` (`AbstractEnergy`).
    """

    name: ClassVar[str] = "generalized"
    default_pair_weight: ClassVar[str] = "inverse_overlap"

    pair_weight: str | None = eqx.field(static=True, default=None)
    method: str = eqx.field(static=True, default="analytic")
    quadrature: AbstractQuadrature | None = None

    def supports(self, family) -> bool:
        if family.cells:
            return False  # disjoint cells: every product vanishes
        return family.has_closed_product_density if self.method == "analytic" else True

    def pair_moments(self, model, pairs, coefficient) -> PairMoments:
        pj, pk = pairs[:, 0], pairs[:, 1]
        dens = self.densities.product_density(model, pj, pk)
        if self.pair_weight == "inverse_overlap":
            # tau_jk int w_j w_k = 1 by definition (no 0/0 when the overlap underflows).
            if self.quadrature is None:
                mass = jnp.ones_like(dens.mass)
            else:
                mass = (dens.mass > 0).astype(coefficient.dtype)
        else:
            mass = coefficient * dens.mass
        return make_pair_moments(pj, pk, mass, dens)
