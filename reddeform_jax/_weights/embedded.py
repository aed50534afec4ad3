"""Sumner et al.'s embedded-deformation weights ``(1 - |x - g_j| / d_max(x))^2``.

``d_max(x)`` is the distance from x to its (K+1)-th nearest node, so exactly the K nearest
nodes have positive weights. The blend is continuous: ``d_max`` is an order statistic of the
distances, continuous in x, and the K-th node's weight is 0 where it swaps with the
(K+1)-th. It is not C1 (the weights have kinks where nodes swap order and at the centres).
"""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from .family import AbstractWeightFamily, safe_norm


class Embedded(AbstractWeightFamily):
    """Sumner et al.'s ``(1 - |x - g_j| / d_max(x))^2``, clamped at 0 beyond ``d_max``.

    The binding looks up one node more than it keeps (`extra_lookup`), whose distance is
    ``d_max``. A model of exactly K nodes has no (K+1)-th: ``d_max`` is then 1.5 times
    the K-th node's distance, and at least that node's width (else a point at the only
    node of a one-node model would have ``d_max = 0`` and no weight). ``sigma_j`` is the
    node spacing, reported only. Integrable only over a shape (beyond the outermost nodes
    ``d_max`` grows with ``|x|`` and ``w_j`` decays like ``|x|^-2``): the energies
    integrate it with a `PointSet`.
    """

    name: ClassVar[str] = "embedded"
    integrable: ClassVar[bool] = False
    extra_lookup: ClassVar[int] = 1

    def weight(self, offset, width):
        """``width`` is ``d_max``."""
        return jnp.maximum(1.0 - safe_norm(offset) / width, 0.0) ** 2

    def reach(self, points, far_node, far_width, every_node_bound: bool):
        """``d_max`` `(N,)` from the first node looked up beyond K, `(N, 3)`."""
        d = safe_norm(far_node - points)
        return jnp.maximum(1.5 * d, far_width) if every_node_bound else d

    def weight_at_points(self, nodes, width, points, d_max=None):
        return self.weight(points[:, None, :] - nodes, d_max[:, None])

    def default_width(self, spacing):
        return np.asarray(spacing, dtype=np.float64)

    def proposal_scale(self, width, k_support):
        # d_max ~ sigma (K+1)^{1/3} (the radius holding K+1 nodes) and the kernel
        # (1 - r/d)^2 has standard deviation sqrt(2/21) d ~ 0.31 d per axis.
        return width * 0.31 * (k_support + 1) ** (1.0 / 3.0)
