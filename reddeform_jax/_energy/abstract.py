"""The abstract deformation energy: what every energy of the paper shares (design.md §3).

Every energy is ``sum_t m0_t (|Delta_t(mu_t)|^2 + |(R_j - R_k) L_t|_F^2)`` over terms
``t = (j, k)`` with ``Delta = T_j - T_k``: its terms' `PairMoments`. A term's density is a
*pair weight* ``c_jk`` times a normalised region of the paper's formula; an energy is the
class that says which region (`AbstractEnergy.pair_moments`), which weight families it is
defined for (`supports`) and which pair weights have a meaning there
(`valid_pair_weights`). The densities come from the family's closed forms
(``method="analytic"``, `ClosedForm`) or from a quadrature rule (``method="quadrature"``).

**Pair weights** ``c_jk`` (the paper's eq. 7 choice is ambiguous, design.md §3):

- `"inverse_overlap"`: ``tau_jk = 1 / int w_j w_k``, the paper as written. In eq. 6 it makes
  every pair's density a probability (mass exactly 1); in eq. 1 and eq. 7 it grows
  exponentially with the distance between Gaussian nodes.
- `"overlap"`: the normalised overlap ``<w_j, w_k> / (|w_j| |w_k|)`` in ``(0, 1]``,
  dimensionless; grows with overlap, like Sumner's ``alpha_jk``.
- `"uniform"`: ``c_jk = 1``.
- `"botsch"`: Botsch et al.'s ``w_jk`` = shared face area / sum of centre-to-face distances
  (cells only).

``pair_weight=None`` is the energy's `default_pair_weight` where that has a meaning for the
model's family, else `"uniform"`.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._geometry.compiled import jit
from .._geometry.rigid import RigidTransforms
from .._geometry.static import StaticArray
from .._weights.box import face_weight
from .._weights.density import Density, PairMoments, pair_residuals
from .._weights.quadrature import AbstractQuadrature
from .._weights.registry import FAMILIES

METHODS = ("analytic", "quadrature")
PAIR_WEIGHTS = ("inverse_overlap", "overlap", "uniform", "botsch")


def choices(xs) -> str:
    """``'a', 'b'``: the valid values, as error messages name them."""
    return ", ".join(map(repr, xs))


class ClosedForm:
    """The family's closed-form densities, with the interface of a quadrature rule."""

    @staticmethod
    def node_density(model) -> Density:
        return model.family.node_density(model.nodes, model.sigma)

    @staticmethod
    def product_density(model, j, k) -> Density:
        g, s = model.nodes, model.sigma
        return model.family.product_density(g[j], g[k], s[j], s[k])


class AbstractEnergy(eqx.Module):
    """A deformation energy of node transforms, as pair moments.

    **Options** (fields of every energy; all static but the rule):
    - `pair_weight`: one of `pair_weights`, or `None` for the energy's default
      (`default_pair_weight` where it has a meaning for the family, else `"uniform"`).
    - `method`: `"analytic"` (the family's closed forms) or `"quadrature"`.
    - `quadrature`: the rule (`GaussHermite`, `BoxRule`, `MonteCarlo`, `PointSet`) for
      ``method="quadrature"``; `None` for the family's default. A `PointSet`'s arrays are
      traced data: the energy is a pytree.

    **What an energy answers:**
    - `supports(family)`: whether it is defined for the weight family by its `method`.
    - `valid_pair_weights(family)`: the pair weights that have a meaning there (default:
      the overlap weights where the family has them, `"uniform"` and `"botsch"` for cells).
    - `pair_coefficient(model, j, k)`: ``c_jk`` `(P,)` (default: the four of the module
      docstring).
    - `pair_moments(model, pairs, coefficient)`: its terms' `PairMoments` (abstract).

    `moments(model, neighbors)` checks the options against the model, fills in the
    defaults (`for_model`) and asks the last two. **Class attributes:** `name` (its alias
    and the name in messages), `default_pair_weight`, `pair_weights` (those it knows).
    To add an energy, subclass this in one file; pass an instance as ``energy=`` to
    `reddeform_jax.solve` or ``kind=`` to `reddeform_jax.energy`.
    """

    name: ClassVar[str] = "custom"
    default_pair_weight: ClassVar[str] = "uniform"
    pair_weights: ClassVar[tuple[str, ...]] = PAIR_WEIGHTS

    pair_weight: eqx.AbstractVar[str | None]
    method: eqx.AbstractVar[str]
    quadrature: eqx.AbstractVar[AbstractQuadrature | None]

    def __check_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {choices(METHODS)}; got {self.method!r}")
        if self.pair_weight is not None and self.pair_weight not in self.pair_weights:
            raise ValueError(
                f"pair_weight must be one of {choices(self.pair_weights)}; got "
                f"{self.pair_weight!r}"
            )
        if self.quadrature is not None:
            if not isinstance(self.quadrature, AbstractQuadrature):
                raise TypeError(
                    f"quadrature must be a quadrature rule, got {type(self.quadrature).__name__}"
                )
            if self.method != "quadrature":
                raise ValueError("quadrature= is only used with method='quadrature'")

    @abc.abstractmethod
    def supports(self, family) -> bool:
        """Whether the energy is defined for `family` by its `method`: what the family's
        closed forms and integrability allow."""

    def valid_pair_weights(self, family) -> tuple[str, ...]:
        """The pair weights that have a meaning (and, analytically, a closed form) for
        `family` by this energy's `method`."""
        if family.cells:
            # Face-adjacent cells have zero overlap: tau and the normalised overlap are undefined.
            return ("uniform", "botsch")
        if self.method == "analytic" and not (
            family.has_closed_product_density and family.has_closed_overlap
        ):
            return ("uniform",)
        return ("inverse_overlap", "overlap", "uniform")

    @abc.abstractmethod
    def pair_moments(self, model, pairs: np.ndarray, coefficient) -> PairMoments:
        """The terms' moments over the unique node pairs `pairs` `(P, 2)` (numpy), with
        ``c_jk`` `coefficient` `(P,)`. Called on the energy `for_model` gives: its
        `pair_weight` is a string, its `quadrature` the rule (`None`: closed forms).
        Energies written per ordered neighbour have two terms per pair, ``(j, k)`` then
        ``(k, j)`` (`both_orientations`)."""

    @property
    def densities(self):
        """Where the moments come from: the rule, or the family's `ClosedForm`."""
        return ClosedForm() if self.quadrature is None else self.quadrature

    def pair_coefficient(self, model, j, k) -> Float[Array, " P"]:
        """``c_jk`` for the unique pairs ``(j, k)`` (numpy index arrays `(P,)`)."""
        g, s = model.nodes, model.sigma
        if self.pair_weight == "uniform":
            return jnp.ones(len(j), g.dtype)
        if self.pair_weight == "botsch":
            return face_weight(g[j], g[k], s[j], s[k])
        if self.quadrature is None and self.pair_weight == "overlap":
            return model.family.normalized_overlap(g[j], g[k], s[j], s[k])
        overlap = self.densities.product_density(model, j, k).mass
        if self.pair_weight == "inverse_overlap":
            return 1.0 / overlap
        n = np.arange(model.num_nodes)
        self_overlap = self.densities.product_density(model, n, n).mass
        return overlap / jnp.sqrt(self_overlap[j] * self_overlap[k])

    def for_model(self, model) -> AbstractEnergy:
        """This energy checked against `model`'s family, its defaults filled in (the pair
        weight, the family's default rule). Raises `ValueError` for a combination without
        meaning, naming the valid choices."""
        family = model.family
        if not self.supports(family):
            other = [m for m in METHODS if m != self.method and self._by(m).supports(family)]
            hint = f"; method={other[0]!r} supports it" if other else ""
            valid = [alias for alias, cls in FAMILIES.items() if self.supports(cls())]
            raise ValueError(
                f"kind={self.name!r} with method={self.method!r} is not defined for weight="
                f"{family.name!r}: valid weights are {choices(valid)}{hint}"
            )
        valid = self.valid_pair_weights(family)
        pair_weight = self.pair_weight
        if pair_weight is None:
            pair_weight = self.default_pair_weight
            if pair_weight not in valid:
                pair_weight = "uniform"  # documented: where the default has no meaning
        if pair_weight not in valid:
            raise ValueError(
                f"pair_weight={pair_weight!r} has no meaning for kind={self.name!r}, weight="
                f"{model.weight!r}, method={self.method!r}: valid pair weights are "
                f"{choices(valid)}"
            )
        rule = self.quadrature
        if self.method == "quadrature":
            if rule is None:
                rule = family.default_quadrature()
            if rule is None:
                raise ValueError(
                    f"weight={model.weight!r} has no default quadrature rule: pass "
                    "quadrature=PointSet(points, weights) with samples of the shape"
                )
            rule.check_family(family)
        return dataclasses.replace(self, pair_weight=pair_weight, quadrature=rule)

    def _by(self, method: str) -> AbstractEnergy:
        return dataclasses.replace(self, method=method, quadrature=None)

    def moments(self, model, neighbors=None) -> PairMoments:
        """The pair moments of the energy on `model`: its terms ``(j, k)``, masses, means
        and factors, over `neighbors` (`(P, 2)` int numpy pairs; `None`: `model.pairs`).
        Cost O(P) (times points per term for quadrature); nothing is n x n."""
        energy = self.for_model(model)
        return _moments(energy, model, StaticArray(neighbor_pairs(model, neighbors)))

    def residuals(self, model, transforms: RigidTransforms, neighbors=None):
        """Residuals `(T, 12)` whose squared sum is the energy at `transforms`."""
        return pair_residuals(self.moments(model, neighbors), model.nodes, transforms)


# One program wherever it is called: called eagerly, its array operations would each
# compile a program of their own (36 for the Gaussian generalised energy).
@jit
def _moments(energy: AbstractEnergy, model, pairs: StaticArray) -> PairMoments:
    p = pairs.array
    return energy.pair_moments(model, p, energy.pair_coefficient(model, p[:, 0], p[:, 1]))


def both_orientations(pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(j, k)`` of the terms ``(j, k)`` then ``(k, j)`` of every pair: `(2P,)` each."""
    pj, pk = pairs[:, 0], pairs[:, 1]
    return np.concatenate([pj, pk]), np.concatenate([pk, pj])


def twice(x):
    """`x` `(P, ...)` for both orientations: `(2P, ...)`."""
    return jnp.concatenate([x, x], axis=0)


def neighbor_pairs(model, neighbors) -> np.ndarray:
    """The energy's node pairs: `model.pairs`, or `neighbors` checked (a concrete `(P, 2)`
    int array of distinct nodes of the model)."""
    if neighbors is None:
        return model.pairs
    if isinstance(neighbors, jax.core.Tracer):
        raise TypeError("neighbors is structure: pass a concrete (P, 2) int array, not a tracer")
    pairs = np.asarray(neighbors)
    if pairs.ndim != 2 or pairs.shape[1] != 2 or not np.issubdtype(pairs.dtype, np.integer):
        raise ValueError(f"neighbors must be a (P, 2) int array, got {pairs.shape} {pairs.dtype}")
    if pairs.size and (pairs.min() < 0 or pairs.max() >= model.num_nodes):
        raise ValueError(f"neighbors index nodes outside 0..{model.num_nodes - 1}")
    if np.any(pairs[:, 0] == pairs[:, 1]):
        raise ValueError("neighbors must not pair a node with itself")
    return pairs
