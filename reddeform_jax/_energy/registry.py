"""The string aliases of the built-in energies (``kind="generalized"``) and the keyword
form of their options (``method=``, ``pair_weight=``, ``quadrature=``, ``botsch_form=``)."""

from __future__ import annotations

import dataclasses

from .._weights.registry import FAMILIES, resolve_family
from .abstract import METHODS, AbstractEnergy, choices
from .botsch import FORMS as BOTSCH_FORMS, Botsch
from .generalized import Generalized
from .generalized_neighbor import GeneralizedNeighbor
from .sumner import Sumner

ENERGY_CLASSES = {cls.name: cls for cls in (Sumner, Botsch, Generalized, GeneralizedNeighbor)}
ENERGIES = tuple(ENERGY_CLASSES)
# The keyword form's name of each option, and the field it sets.
_OPTIONS = {"method": "method", "pair_weight": "pair_weight", "quadrature": "quadrature",
            "botsch_form": "form"}  # fmt: skip


def as_energy(energy: str | AbstractEnergy = "generalized", *, argument: str = "kind",
              **options) -> AbstractEnergy:  # fmt: skip
    """The energy object for `energy`, an `AbstractEnergy` or one of the strings of
    `ENERGIES`, with the keyword options that are not None (``method``, ``pair_weight``,
    ``quadrature``, ``botsch_form``).

    A name takes them as its options (``method`` defaults to ``"analytic"``;
    ``botsch_form`` is checked and used by ``"botsch"`` only, as it always was). An
    object has its options already: a keyword that repeats one of them is accepted, one
    that differs or that the energy does not have raises `ValueError`. `argument` is the
    name of the caller's parameter, for messages (``kind`` or ``energy``).
    """
    unknown = sorted(set(options) - set(_OPTIONS))
    if unknown:
        raise TypeError(f"unknown energy option {', '.join(unknown)}")
    given = {k: v for k, v in options.items() if v is not None}
    if isinstance(energy, str):
        if energy not in ENERGY_CLASSES:
            raise ValueError(
                f"{argument} must be one of {choices(ENERGIES)} or an energy object; got "
                f"{energy!r}"
            )
        method = given.get("method", "analytic")
        if method not in METHODS:
            raise ValueError(f"method must be one of {choices(METHODS)}; got {method!r}")
        form = given.get("botsch_form", "cell")
        if form not in BOTSCH_FORMS:
            raise ValueError(f"botsch_form must be one of {choices(BOTSCH_FORMS)}; got {form!r}")
        cls = ENERGY_CLASSES[energy]
        fields = {f.name for f in dataclasses.fields(cls)}
        kw = {_OPTIONS[k]: v for k, v in given.items() if _OPTIONS[k] in fields}
        return cls(**kw)
    if not isinstance(energy, AbstractEnergy):
        raise TypeError(
            f"{argument} must be an energy's name or an AbstractEnergy, got "
            f"{type(energy).__name__}"
        )
    fields = {f.name for f in dataclasses.fields(energy)}
    for key, value in given.items():
        field = _OPTIONS[key]
        if field not in fields:
            name = type(energy).__name__
            raise ValueError(f"{key}={value!r} given, but {name} has no option {field}")
        own = getattr(energy, field)
        same = own is value if field == "quadrature" else own == value
        if not same:
            shown = "own quadrature" if field == "quadrature" else f"{field}={own!r}"
            raise ValueError(
                f"{key}={value!r} conflicts with the {type(energy).__name__} object's "
                f"{shown}: set an energy object's options on the object only"
            )
    return energy


def supports(family, kind: str, method: str) -> bool:
    """Whether the energy `kind` is defined for `family` by `method`."""
    return ENERGY_CLASSES[kind](method=method).supports(family)


def valid_pair_weights(kind: str, weight, method: str) -> tuple[str, ...]:
    """The pair weights that have a meaning (and, analytically, a closed form) for the
    energy `kind` by `method`; ``weight`` is a family or its alias."""
    return ENERGY_CLASSES[kind](method=method).valid_pair_weights(resolve_family(weight))


def valid_weights(kind: str, method: str) -> tuple[str, ...]:
    """The built-in weight families (by alias) for which `kind` is defined by `method`."""
    return tuple(name for name, cls in FAMILIES.items() if supports(cls(), kind, method))


def support_table() -> str:
    """Markdown table: which weight family supports which energy by which method."""
    fams = tuple(FAMILIES)
    lines = [
        "| energy | method | " + " | ".join(fams) + " |",
        "| --- | --- | " + " | ".join("---" for _ in fams) + " |",
    ]
    for kind in ENERGIES:
        for method in METHODS:
            cells = []
            for f in fams:
                if f not in valid_weights(kind, method):
                    cells.append("—")
                    continue
                pw = valid_pair_weights(kind, f, method)
                text = "all pair weights" if len(pw) >= 3 else ", ".join(pw)
                if method == "quadrature":
                    rule = FAMILIES[f]().default_quadrature()
                    name = "PointSet only" if rule is None else type(rule).__name__
                    if kind == "sumner":
                        text = f"point deltas exact, overlaps by {name}; {text}"
                    elif rule is not None and rule.exact_for(FAMILIES[f]()):
                        text = f"exact ({name}); {text}"
                    else:
                        text = f"{name}; {text}"
                cells.append(text)
            lines.append(f"| `{kind}` | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
