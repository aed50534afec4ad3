"""Weight families and the binding, by name (design.md §2): what callers that still pass
a family's alias (``"gaussian"``) use. The families themselves are classes, one per file
(`gaussian.Gaussian`, `wendland.Wendland`, `embedded.Embedded`, `cells.Cells`), on
`family.AbstractWeightFamily`; the binding is `reddeform_jax._weights.binding`.
"""

from __future__ import annotations

# The neighbour search has its own module; importers of this one find it here too.
from .._geometry.neighbours import nearest_nodes as nearest_nodes
from . import binding as _binding
from .binding import Binding as Binding, needed_support as needed_support
from .family import AbstractWeightFamily as AbstractWeightFamily
from .registry import WEIGHT_FAMILIES as WEIGHT_FAMILIES, resolve_family as resolve_family


def support_size(weight, k_support: int, num_nodes: int) -> int:
    """How many nearest nodes `bind` looks up per point (``weight``: a family or its
    alias); see `reddeform_jax._weights.binding.support_size`."""
    return _binding.support_size(resolve_family(weight), k_support, num_nodes)


def bind(weight, nodes, sigma, points, k_support: int, indices=None, surface=None) -> Binding:
    """`reddeform_jax._weights.binding.bind` with ``weight`` a family or its alias."""
    return _binding.bind(resolve_family(weight), nodes, sigma, points, k_support, indices,
                         surface)  # fmt: skip
