"""Sumner et al.'s embedded deformation energy (paper eq. 1 = eq. 5)."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from .._weights.density import Density, PairMoments, make_pair_moments, moments_from_samples
from .._weights.quadrature import AbstractQuadrature
from .abstract import AbstractEnergy, both_orientations, twice


class Sumner(AbstractEnergy):
    """``sum_(j,k) c_jk |T_j(g_k) - T_k(g_k)|^2`` over both orientations of every pair:
    the density of term ``(j, k)`` is the point mass ``c_jk delta(x - g_k)``.

    Defined for every weight family. The default pair weight is `"uniform"` (Sumner et
    al.'s ``alpha_jk = 1``). The point masses are exact by either method; with
    ``method="quadrature"`` the rule integrates only the overlaps of the pair weights
    `"inverse_overlap"` and `"overlap"`.

    **Fields:** `pair_weight`, `method`, `quadrature` (`AbstractEnergy`).
    """

    name: ClassVar[str] = "sumner"
    default_pair_weight: ClassVar[str] = "uniform"

    pair_weight: str | None = eqx.field(static=True, default=None)
    method: str = eqx.field(static=True, default="analytic")
    quadrature: AbstractQuadrature | None = None

    def supports(self, family) -> bool:
        return True

    def pair_moments(self, model, pairs, coefficient) -> PairMoments:
        oj, ok = both_orientations(pairs)
        # eq. 5: the density alpha_jk I_{g_k} is a one-point measure.
        dens = moments_from_samples(model.nodes[ok][:, None, :], twice(coefficient)[:, None])
        if self.quadrature is None:
            zero = jnp.zeros((len(ok), 3, 3), model.nodes.dtype)
            dens = Density(dens.mass, model.nodes[ok], zero, zero)
        return make_pair_moments(oj, ok, dens.mass, dens)
