"""The compiled size of prepared solves and the value of every energy (not a suite of
`python -m benchmarks`): a refactoring of how an energy is chosen must leave both alone.

``python -m benchmarks.compiled_size > out.json`` prints, as JSON, per energy the size
of the optimised HLO of `PreparedSolve.solve` and of the set-up (`prepare`'s
program, model and sources traced) on a small bar, as the number of instructions and a
digest of their text, and per (weight, kind, method, pair weight, Botsch form) the energy
of fixed random node motions. It uses only the string call forms, so it runs on any
commit: ``cd /tmp && PYTHONPATH=OTHER python REPO/benchmarks/compiled_size.py`` measures
the checkout OTHER (``python -m`` puts the working folder first on the path); compare the
two files.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re

import numpy as np

_INSTRUCTION = re.compile(r"^\s*(ROOT )?%?[\w.-]+ = ")


def _hlo_instructions(fn, *args) -> tuple[int, str]:
    """The number of instructions of the optimised HLO and a digest of their text with
    names and source locations removed. (The text's line count also holds
    tables of the Python files and functions that traced it, which move with the code.)"""
    import jax

    text = jax.jit(fn).lower(*args).compile().as_text()
    lines = [line for line in text.splitlines() if _INSTRUCTION.match(line)]
    norm = [re.sub(r"%[\w.-]+", "%", re.sub(r", metadata=\{[^}]*\}", "", x)) for x in lines]
    return len(lines), hashlib.sha256("\n".join(norm).encode()).hexdigest()[:16]


def main() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import trimesh

    import reddeform_jax as rd
    from reddeform_jax._energy import energy as energy_module

    pts = np.asarray(trimesh.creation.box(extents=(4, 1, 1)).subdivide_to_size(0.5).vertices)
    ends = np.flatnonzero(np.abs(pts[:, 0]) > 1.99)
    sources, targets = pts[ends], pts[ends].copy()
    targets[pts[ends, 0] > 0, 2] += 1.0
    models = {
        "gaussian": rd.ReducedModel.from_points(pts, 20, weight=rd.Gaussian(cutoff=None)),
        "cells": rd.ReducedModel.from_points(pts, 12, weight="cells"),
    }
    out = {"hlo_instructions": {}, "energies": {}}
    solves = [
        ("gaussian", "generalized", {}),
        ("gaussian", "sumner", {}),
        ("gaussian", "generalized_neighbor", {"method": "quadrature"}),
        ("cells", "botsch", {}),
    ]
    for weight, kind, kw in solves:
        model = models[weight]
        prepared = rd.prepare(model, sources, energy=kind, **kw)
        label = f"{weight}/{kind}/{kw.get('method', 'analytic')}"
        out["hlo_instructions"][label + "/solve"] = _hlo_instructions(
            lambda p, t: p.solve(t).transforms, prepared, jnp.asarray(targets)
        )
        out["hlo_instructions"][label + "/prepare"] = _hlo_instructions(
            lambda m, s: rd.prepare(m, s, energy=kind, constraint_weight=1e4, **kw).problem,
            model, jnp.asarray(sources),
        )

    rng = np.random.default_rng(0)
    for weight in ("gaussian", "wendland", "embedded", "cells"):
        fam = rd.Gaussian(cutoff=None) if weight == "gaussian" else weight
        model = rd.ReducedModel.from_points(pts, 12 if weight == "cells" else 10, weight=fam)
        n = model.num_nodes
        q = rng.normal(size=(n, 4))
        T = rd.RigidTransforms(jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True)),
                               jnp.asarray(0.3 * rng.normal(size=(n, 3))))
        for kind, method in itertools.product(energy_module.KINDS, energy_module.METHODS):
            if weight not in energy_module.valid_weights(kind, method):
                continue
            quad = None
            if method == "quadrature" and weight == "embedded":
                quad = rd.PointSet(pts, jnp.full(len(pts), 0.01))
            forms = ("cell", "union", "neighborhood") if kind == "botsch" else ("cell",)
            pws = (None, *energy_module.valid_pair_weights(kind, weight, method))
            for pw, form in itertools.product(pws, forms):
                e = rd.energy(model, T, kind=kind, method=method, pair_weight=pw,
                              quadrature=quad, botsch_form=form)
                out["energies"][f"{weight}/{kind}/{method}/{pw}/{form}"] = float(e)
    print(json.dumps(out, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
