"""Deformation energies of the paper as pair moments: Sumner (eq. 1/5), Botsch (eq. 2-4),
generalized (eq. 6, eq. 7). One code path: moments -> `pair_residuals` -> sum of squares.

Each energy is a class (`AbstractEnergy`, one module each) holding its options; the
strings are aliases of the built-in ones (`reddeform_jax._energy.registry`):

| class (alias) | paper | terms | density of term (j, k) |
| --- | --- | --- | --- |
| `Sumner()` (`sumner`) | eq. 1 = eq. 5 | both orientations | ``c_jk delta(x - g_k)`` |
| `Botsch()` (`botsch`) | eq. 3 | both orientations | ``c_jk I_{C_k} / 2 vol(C_j ∪ C_k)`` |
| `Botsch(form="union")` | eq. 2 | one per pair | ``c_jk I_{C_j ∪ C_k} / vol(C_j ∪ C_k)`` |
| `Botsch(form="neighborhood")` | eq. 4 | one per pair | ``c_jk I_{V_j ∩ V_k} / vol(V_j ∩ V_k)`` |
| `Generalized()` (`generalized`) | eq. 6 | one per pair | ``c_jk w_j w_k`` |
| `GeneralizedNeighbor()` (`generalized_neighbor`) | eq. 7 | both ways | ``c_jk w_k / int w_k`` |

**Pair weights** ``c_jk`` (`pair_weight=`): `"inverse_overlap"` (the paper's ``tau_jk``),
`"overlap"`, `"uniform"`, `"botsch"` (`reddeform_jax._energy.abstract`). Defaults: `sumner`
-> `"uniform"` (Sumner et al. use ``alpha_jk = 1``); `botsch` -> `"botsch"`; `generalized`
-> `"inverse_overlap"` (the paper); `generalized_neighbor` -> `"overlap"` (the paper's
``tau_jk`` is available, but makes far neighbours dominate), or `"uniform"` where the overlap
is undefined (cells) or has no closed form (analytic Wendland).

**Neighbour set.** `neighbors=None` uses `model.pairs` (the symmetrised K-nearest-neighbour
graph with K = `model.k_neighbors`; face adjacency for cells); pass any `(P, 2)` int array
of node pairs instead (e.g. `overlap_neighbors`). It is structure: a concrete numpy array.

**Methods.** `"analytic"` uses the family's closed forms (`AbstractWeightFamily.node_density`,
`product_density`, `normalized_overlap`: Gaussian products, Gaussian/Wendland single weights,
boxes) and point deltas; `"quadrature"` uses a rule from `reddeform_jax._weights.quadrature`
(`quadrature=None` picks the family's default, exact for quadratics wherever one exists).
Which kinds a family supports follows from what it has (`AbstractEnergy.supports`): a family
without closed forms is integrated by quadrature, one not integrable over R^3 by a
`PointSet` only. The closed forms of `Gaussian` are of the untapered Gaussian (design.md §2).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import scipy.spatial
from jaxtyping import Array, Float

from .._geometry.compiled import jit
from .._geometry.rigid import RigidTransforms
from .._geometry.static import StaticArray
from .._weights.density import PairMoments, pair_residuals
from .._weights.quadrature import AbstractQuadrature
from .abstract import (
    METHODS as METHODS,
    PAIR_WEIGHTS as PAIR_WEIGHTS,
    AbstractEnergy,
    neighbor_pairs,
)
from .registry import (
    BOTSCH_FORMS as BOTSCH_FORMS,
    ENERGIES,
    ENERGY_CLASSES,
    as_energy,
    support_table as support_table,
    supports as supports,
    valid_pair_weights as valid_pair_weights,
    valid_weights as valid_weights,
)

KINDS = ENERGIES
DEFAULT_PAIR_WEIGHT = {name: cls.default_pair_weight for name, cls in ENERGY_CLASSES.items()}


def energy_moments(
    model,
    kind: str | AbstractEnergy = "generalized",
    method: str | None = None,
    pair_weight: str | None = None,
    quadrature: AbstractQuadrature | None = None,
    neighbors=None,
    *,
    botsch_form: str | None = None,
) -> PairMoments:
    """The pair moments of an energy: its terms ``(j, k)``, masses, means and factors.

    **Arguments:**
    - `model`: a `ReducedModel`; traceable as a jit argument and differentiable in
      `model.nodes` and `model.sigma`.
    - `kind`: an energy object (`Sumner()`, `Botsch(form=...)`, `Generalized(...)`,
      `GeneralizedNeighbor(...)` or a subclass of `AbstractEnergy`), or the name of a
      built-in one, `"sumner" | "botsch" | "generalized" | "generalized_neighbor"`, whose
      options are then the keywords below (see the module docstring for each density).
      Per-ordered-neighbour kinds (eq. 1, 3, 7) have two terms per pair, ``(j, k)`` then
      ``(k, j)``: terms ``t`` and ``t + P``.
    - `method`: `"analytic"` (the default) `| "quadrature"`.
    - `pair_weight`: `"inverse_overlap" | "overlap" | "uniform" | "botsch"`, `None` for the
      kind's default.
    - `quadrature`: a rule (`GaussHermite`, `BoxRule`, `MonteCarlo`, `PointSet`) for
      `method="quadrature"`; `None` for the family's default.
    - `neighbors`: `(P, 2)` int numpy array of pairs, `None` for `model.pairs`.
    - `botsch_form`: `"cell"` (eq. 3, default), `"union"` (eq. 2) or `"neighborhood"` (eq. 4).

    With an energy object, `method`, `pair_weight`, `quadrature` and `botsch_form` are its
    own: a keyword that differs from them raises `ValueError`.

    Raises `ValueError` (in Python, before any tracing) for a combination without meaning,
    naming the valid choices. Cost O(P) time and memory (times points per term for
    quadrature); nothing is n x n.
    """
    e = as_energy(kind, method=method, pair_weight=pair_weight, quadrature=quadrature,
                  botsch_form=botsch_form)  # fmt: skip
    return e.moments(model, neighbors)


def energy_residuals(
    model,
    transforms: RigidTransforms,
    kind: str | AbstractEnergy = "generalized",
    method: str | None = None,
    pair_weight: str | None = None,
    quadrature: AbstractQuadrature | None = None,
    neighbors=None,
    *,
    botsch_form: str | None = None,
) -> Float[Array, "T 12"]:
    """Residuals `(T, 12)` whose squared sum is `energy`: `pair_residuals` of
    `energy_moments` (same arguments). Differentiable in the transforms and the model."""
    _check_transforms(model, transforms)
    m = energy_moments(
        model, kind, method, pair_weight, quadrature, neighbors, botsch_form=botsch_form
    )
    return pair_residuals(m, model.nodes, transforms)


def energy(
    model,
    transforms: RigidTransforms,
    kind: str | AbstractEnergy = "generalized",
    method: str | None = None,
    pair_weight: str | None = None,
    quadrature: AbstractQuadrature | None = None,
    neighbors=None,
    *,
    botsch_form: str | None = None,
) -> Float[Array, ""]:
    """The deformation energy (a scalar): the squared sum of `energy_residuals`.

    See `energy_moments` for the arguments and the module docstring for the definitions:
    ``energy(model, T, kind="sumner", pair_weight="uniform")`` is
    ``energy(model, T, Sumner(pair_weight="uniform"))``. Compiled once per (model
    structure, energy, neighbours).
    """
    _check_transforms(model, transforms)
    e = as_energy(kind, method=method, pair_weight=pair_weight, quadrature=quadrature,
                  botsch_form=botsch_form)  # fmt: skip
    key = StaticArray(neighbor_pairs(model, neighbors)) if neighbors is not None else None
    return _energy_jit(model, transforms, e, key)


@jit
def _energy_jit(model, transforms, energy: AbstractEnergy, neighbors):
    nb = None if neighbors is None else neighbors.array
    return jnp.sum(energy.residuals(model, transforms, nb) ** 2)


def _check_transforms(model, transforms):
    if not isinstance(transforms, RigidTransforms):
        raise TypeError(f"transforms must be RigidTransforms, got {type(transforms).__name__}")
    if transforms.quat_wxyz.shape[-2] != model.num_nodes:
        raise ValueError(
            f"transforms are for {transforms.quat_wxyz.shape[-2]} nodes, the model has "
            f"{model.num_nodes}"
        )


def overlap_neighbors(model, min_overlap: float) -> np.ndarray:
    """Pairs ``(j, k)``, ``j < k``, of Gaussian nodes whose normalised overlap
    ``<w_j, w_k> / (|w_j| |w_k|)`` exceeds ``min_overlap`` in ``(0, 1)``: a neighbour set for
    eq. 6/7 built from the weights themselves (computed with numpy, outside jit)."""
    if not model.family.has_closed_overlap:
        raise ValueError(
            f"overlap_neighbors needs weights with a closed-form overlap (weight='gaussian'), "
            f"not {model.weight!r}"
        )
    if not 0 < min_overlap < 1:
        raise ValueError(f"min_overlap must be in (0, 1), got {min_overlap!r}")
    g = np.asarray(model.nodes, np.float64)
    s = np.asarray(model.sigma, np.float64)
    # overlap <= exp(-d^2 / 2 (s_j^2 + s_k^2)) <= exp(-d^2 / 4 s_max^2): a radius bound.
    radius = 2.0 * s.max() * np.sqrt(np.log(1.0 / min_overlap))
    cand = np.array(sorted(scipy.spatial.cKDTree(g).query_pairs(radius)), np.int64).reshape(-1, 2)
    if len(cand) == 0:
        return cand
    ov = np.asarray(
        model.family.normalized_overlap(g[cand[:, 0]], g[cand[:, 1]], s[cand[:, 0]], s[cand[:, 1]])
    )
    return cand[ov > min_overlap]
