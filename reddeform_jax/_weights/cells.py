"""Botsch et al.'s rigid cells: the indicator of the cube ``|x - g_j|_inf <= sigma_j``."""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from .box import box_density, box_intersection, cube_density
from .family import AbstractWeightFamily
from .quadrature import BoxRule


class Cells(AbstractWeightFamily):
    """``1`` inside the closed cube of half edge ``sigma_j`` about ``g_j``, else 0.

    Piecewise constant by definition: the blend jumps across cell faces. Models place the
    nodes at the centres of a voxel grid (`cells`), and the energy is Botsch et al.'s.
    """

    name: ClassVar[str] = "cells"
    cells: ClassVar[bool] = True

    def weight(self, offset, width):
        inside = jnp.max(jnp.abs(offset), axis=-1) <= width
        return inside.astype(offset.dtype)

    def default_width(self, spacing):
        return 0.5 * np.asarray(spacing, dtype=np.float64)

    def proposal_scale(self, width, k_support):
        return width * 3.0**-0.5

    def node_density(self, nodes, width):
        return cube_density(nodes, width)

    def product_density(self, g_j, g_k, s_j, s_k):
        return box_density(*box_intersection(g_j, s_j, g_k, s_k))

    def default_quadrature(self):
        return BoxRule(2)

    def quadrature_exact(self, rule):
        return isinstance(rule, BoxRule) and rule.order >= 2
