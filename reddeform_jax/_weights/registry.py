"""The string aliases of the built-in weight families (``weight="gaussian"``)."""

from __future__ import annotations

from .cells import Cells
from .embedded import Embedded
from .family import AbstractWeightFamily
from .gaussian import Gaussian
from .wendland import Wendland

FAMILIES = {"gaussian": Gaussian, "wendland": Wendland, "embedded": Embedded, "cells": Cells}
WEIGHT_FAMILIES = tuple(FAMILIES)


def resolve_family(weight) -> AbstractWeightFamily:
    """A family from ``weight``: an `AbstractWeightFamily` as it is, or an alias of
    `WEIGHT_FAMILIES` (the family with its default parameters). Raises `ValueError` for an
    unknown alias and `TypeError` for anything else."""
    if isinstance(weight, AbstractWeightFamily):
        return weight
    if isinstance(weight, str):
        if weight not in FAMILIES:
            raise ValueError(
                f"weight must be one of {', '.join(map(repr, WEIGHT_FAMILIES))} or a weight "
                f"family object; got {weight!r}"
            )
        return FAMILIES[weight]()
    raise TypeError(
        f"weight must be a family name or an AbstractWeightFamily, got {type(weight).__name__}"
    )
