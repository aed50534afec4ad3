"""Botsch et al.'s rigid cells (paper eq. 2-4)."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._weights.box import common_cells
from .._weights.density import Density, PairMoments, combine_densities, make_pair_moments
from .._weights.quadrature import AbstractQuadrature
from .abstract import AbstractEnergy, both_orientations, choices, twice

FORMS = ("cell", "union", "neighborhood")


class Botsch(AbstractEnergy):
    """``T_j - T_k`` integrated over rigid cells ``C_j`` (``weight="cells"`` only), in one
    of the paper's three forms (`form`):

    | form | paper | terms | density of term (j, k) |
    | --- | --- | --- | --- |
    | `"cell"` (default) | eq. 3 | both orientations | ``c_jk I_{C_k} / 2 vol(C_j ∪ C_k)`` |
    | `"union"` | eq. 2 | one per pair | ``c_jk I_{C_j ∪ C_k} / vol(C_j ∪ C_k)`` |
    | `"neighborhood"` | eq. 4 | one per pair | ``c_jk I_{V_j ∩ V_k} / vol(V_j ∩ V_k)`` |

    As written, eq. 3 is half of eq. 2 (each orientation integrates one cell of the union),
    and eq. 4 equals eq. 2 on a cubic grid (`reddeform_jax._weights.box.common_cells`).
    The default pair weight is Botsch et al.'s `"botsch"` (shared face area over the sum
    of centre-to-face distances); `"uniform"` is the other choice.

    **Fields:** `form`, and `pair_weight`, `method`, `quadrature` (`AbstractEnergy`).
    """

    name: ClassVar[str] = "botsch"
    default_pair_weight: ClassVar[str] = "botsch"

    form: str = eqx.field(static=True, default="cell")
    pair_weight: str | None = eqx.field(static=True, default=None)
    method: str = eqx.field(static=True, default="analytic")
    quadrature: AbstractQuadrature | None = None

    def __check_init__(self):
        if self.form not in FORMS:
            raise ValueError(f"form must be one of {choices(FORMS)}; got {self.form!r}")

    def supports(self, family) -> bool:
        return family.cells

    def valid_pair_weights(self, family) -> tuple[str, ...]:
        return ("botsch", "uniform")

    def pair_moments(self, model, pairs, coefficient) -> PairMoments:
        pj, pk = pairs[:, 0], pairs[:, 1]
        node = self.densities.node_density(model)
        if self.form == "cell":
            oj, ok = both_orientations(pairs)
            vol = node.mass[pj] + node.mass[pk]
            safe = jnp.where(vol > 0, vol, 1.0)
            sub = Density(*(f[ok] for f in node))
            return make_pair_moments(oj, ok, twice(coefficient / (2.0 * safe)) * sub.mass, sub)
        if self.form == "union":
            idx, mask = np.stack([pj, pk], axis=1), np.ones((len(pj), 2), bool)
        else:
            idx, mask = common_cells(model.num_nodes, pairs)
        region = combine_densities(Density(*(f[idx] for f in node)), jnp.asarray(mask))
        return make_pair_moments(pj, pk, coefficient * (region.mass > 0).astype(coefficient.dtype),
                                 region)
