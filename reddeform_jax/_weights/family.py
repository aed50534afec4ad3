"""The abstract weight family: what the model, the binding, the energies and the quadrature
rules ask of a family of node weights ``w_j(x) = w(x - g_j, sigma_j)`` (design.md §2).

A family is an `equinox.Module` without array fields: hashable, so that a model keeps it as
static data. Its parameters (a cut-off, say) are plain numbers. To add a family, subclass
`AbstractWeightFamily` in one file and pass an instance as ``weight=``; the string aliases of
the built-in families are in `reddeform_jax._weights.registry`.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .density import Density


def safe_norm(d: Float[Array, "... 3"]) -> Float[Array, "..."]:
    """``|d|`` over the last axis with a zero (not NaN) gradient at ``d = 0``."""
    d2 = jnp.sum(d * d, axis=-1)
    pos = d2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, d2, 1.0)), 0.0)


def smooth_cutoff(q: Float[Array, "..."], start: float) -> Float[Array, "..."]:
    """A C2 step from 1 (``q <= start``) to 0 (``q >= 1``): ``1 - s(u)`` with Perlin's
    quintic ``s(u) = 6u^5 - 15u^4 + 10u^3``, ``u = (q - start) / (1 - start)``, whose first
    and second derivatives vanish at both ends. Written in ``q = r^2 / rho^2`` (not ``r``),
    it is smooth at the centre too."""
    u = jnp.clip((q - start) / (1.0 - start), 0.0, 1.0)
    return 1.0 - u**3 * (10.0 + u * (-15.0 + 6.0 * u))


class AbstractWeightFamily(eqx.Module):
    """A family of node weights. Every method works on arrays of any leading shape.

    **What a family answers** (abstract unless a default is given):
    - `weight(offset, width)`: the un-normalised ``w`` of an offset ``x - g_j`` `(..., 3)`
      for the node's width `(...)`: exactly the function the blend normalises.
    - `default_width(spacing)`: the width rule from the node spacing `(n,)` (numpy).
    - `support_radius(width)`: `(n,)` radii beyond which ``w`` is exactly 0, or `None`
      for a family whose support is not a ball about each node (a point then binds to its
      `k_support` nearest nodes).
    - `proposal_scale(width, k_support)`: the standard deviation of a Gaussian that
      covers ``w``, for the importance-sampling quadrature rules.
    - `node_density(nodes, width)`, `product_density(g_j, g_k, s_j, s_k)`: closed-form
      moments of ``w_k`` and of ``w_j w_k`` (`Density`), or `None` (default) where there
      is none and the energies integrate by quadrature.
    - `normalized_overlap(g_j, g_k, s_j, s_k)`: ``<w_j, w_k> / (|w_j| |w_k|)`` in closed
      form, or `None` (default).
    - `default_quadrature()`: the rule for ``method="quadrature"``, or `None` when the
      weights are integrable only over a shape (then a `PointSet` must be given).
    - `quadrature_exact(rule)`: whether ``rule`` integrates the energies' quadratic
      integrands exactly for this family (default False).

    **Class attributes:** `name` (the alias used in messages and tables), `integrable`
    (``w`` has finite moments over R^3), `cells` (disjoint cells: Botsch et al.'s energy,
    products that vanish), `extra_lookup` (nearest nodes the binding looks up beyond the
    K it keeps: Sumner's ``d_max`` needs one).
    """

    name: ClassVar[str] = "custom"
    integrable: ClassVar[bool] = True
    cells: ClassVar[bool] = False
    extra_lookup: ClassVar[int] = 0

    @abc.abstractmethod
    def weight(self, offset: Float[Array, "... 3"], width: Float[Array, "..."]):
        """Un-normalised ``w(offset)`` `(...)`."""

    @abc.abstractmethod
    def default_width(self, spacing: np.ndarray) -> np.ndarray:
        """Widths `(n,)` from the mean distance of each node to its three nearest others."""

    @abc.abstractmethod
    def proposal_scale(self, width: Float[Array, " n"], k_support: int) -> Float[Array, " n"]:
        """Standard deviation per node of a Gaussian proposal covering ``w``."""

    def support_radius(self, width):
        """Radii `(n,)` outside which ``w = 0``, or `None` (support by nearest nodes)."""
        return None

    def node_density(self, nodes, width) -> Density | None:
        """Closed-form moments of every ``w_k``, or `None`."""
        return None

    def product_density(self, g_j, g_k, s_j, s_k) -> Density | None:
        """Closed-form moments of ``w_j w_k`` per term, or `None`."""
        return None

    def normalized_overlap(self, g_j, g_k, s_j, s_k):
        """Closed-form ``<w_j, w_k> / (|w_j| |w_k|)`` per term, or `None`."""
        return None

    def default_quadrature(self):
        """The default quadrature rule, or `None`."""
        from .quadrature import MonteCarlo

        return MonteCarlo(512, 0) if self.integrable else None

    def quadrature_exact(self, rule) -> bool:
        """Whether ``rule`` is exact for this family's quadratic integrands."""
        return False

    def weight_at_points(self, nodes, width, points, d_max=None):
        """``w`` of ``points`` `(N, 3)` for each of their nodes: ``nodes`` `(N, K, 3)`,
        ``width`` `(N, K)`. ``d_max`` `(N,)` is the distance to the first node looked up
        beyond K (only for families with `extra_lookup`)."""
        del d_max
        return self.weight(points[:, None, :] - nodes, width)

    @property
    def has_closed_node_density(self) -> bool:
        return type(self).node_density is not AbstractWeightFamily.node_density

    @property
    def has_closed_product_density(self) -> bool:
        return type(self).product_density is not AbstractWeightFamily.product_density

    @property
    def has_closed_overlap(self) -> bool:
        return type(self).normalized_overlap is not AbstractWeightFamily.normalized_overlap

    def __str__(self):
        return self.name
