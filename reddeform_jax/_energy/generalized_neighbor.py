"""The generalized deformation energy, neighbour form (paper eq. 7)."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx

from .._weights.density import Density, PairMoments, make_pair_moments
from .._weights.quadrature import AbstractQuadrature
from .abstract import AbstractEnergy, both_orientations, twice


class GeneralizedNeighbor(AbstractEnergy):
    """``sum_(j,k) c_jk int w_k |T_j(x) - T_k(x)|^2 dx / int w_k`` over both orientations of
    every pair: the density of term ``(j, k)`` is ``c_jk w_k / int w_k``.

    With ``sigma_k -> 0`` it is `Sumner`'s eq. 1 (design.md §3). The default pair weight is
    `"overlap"`: the paper's ``tau_jk`` is available but makes far neighbours dominate;
    where the overlap has no meaning (cells) or no closed form (analytic Wendland) it is
    `"uniform"`. Analytically defined for families with a closed-form single weight.

    **Fields:** `pair_weight`, `method`, `quadrature` (`AbstractEnergy`).
    """

    name: ClassVar[str] = "generalized_neighbor"
    default_pair_weight: ClassVar[str] = "overlap"

    pair_weight: str | None = eqx.field(static=True, default=None)
    method: str = eqx.field(static=True, default="analytic")
    quadrature: AbstractQuadrature | None = None

    def supports(self, family) -> bool:
        return family.has_closed_node_density if self.method == "analytic" else True

    def pair_moments(self, model, pairs, coefficient) -> PairMoments:
        oj, ok = both_orientations(pairs)
        node = self.densities.node_density(model)
        present = (node.mass[ok] > 0).astype(coefficient.dtype)  # int w_k = 0: no term
        sub = Density(*(f[ok] for f in node))
        return make_pair_moments(oj, ok, twice(coefficient) * present, sub)
