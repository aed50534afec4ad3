"""Deformation energies of the paper as pair moments: Sumner (eq. 1/5), Botsch (eq. 2-4),
generalized (eq. 6, eq. 7). One code path: moments -> `pair_residuals` -> sum of squares.

Every energy is ``sum_t m0_t (|Delta_t(mu_t)|^2 + |(R_j - R_k) L_t|_F^2)`` over terms
``t = (j, k)`` with ``Delta = T_j - T_k`` (design.md §3). A term's density is a *pair weight*
``c_jk`` times a normalised region of the paper's formula:

| kind | paper | terms | density of term (j, k) |
| --- | --- | --- | --- |
| `sumner` | eq. 1 = eq. 5 | both orientations | ``c_jk delta(x - g_k)`` |
| `botsch`, form `cell` | eq. 3 | both orientations | ``c_jk I_{C_k} / 2 vol(C_j ∪ C_k)`` |
| `botsch`, form `union` | eq. 2 | one per pair | ``c_jk I_{C_j ∪ C_k} / vol(C_j ∪ C_k)`` |
| `botsch`, `neighborhood` | eq. 4 | one per pair | ``c_jk I_{V_j ∩ V_k} / vol(V_j ∩ V_k)`` |
| `generalized` | eq. 6 | one per pair | ``c_jk w_j w_k`` |
| `generalized_neighbor` | eq. 7 | both orientations | ``c_jk w_k / int w_k`` |

As written, eq. 3 is half of eq. 2 (each orientation integrates one cell of the union), and
eq. 4 equals eq. 2 on a cubic grid (see `reddeform_jax._weights.box.common_cells`).

**Pair weights** ``c_jk`` (`pair_weight=`; the paper's eq. 7 choice is ambiguous, design.md §3):

- `"inverse_overlap"`: ``tau_jk = 1 / int w_j w_k``, the paper as written. In eq. 6 it makes
  every pair's density a probability (mass exactly 1); in eq. 1 and eq. 7 it grows
  exponentially with the distance between Gaussian nodes.
- `"overlap"`: the normalised overlap ``<w_j, w_k> / (|w_j| |w_k|)`` in ``(0, 1]``,
  dimensionless; grows with overlap, like Sumner's ``alpha_jk``.
- `"uniform"`: ``c_jk = 1``.
- `"botsch"`: Botsch et al.'s ``w_jk`` = shared face area / sum of centre-to-face distances
  (cells only).

Defaults: `sumner` -> `"uniform"` (Sumner et al. use ``alpha_jk = 1``); `botsch` ->
`"botsch"`; `generalized` -> `"inverse_overlap"` (the paper); `generalized_neighbor` ->
`"overlap"` (the paper's ``tau_jk`` is available, but makes far neighbours dominate), or
`"uniform"` where the overlap is undefined (cells) or has no closed form (analytic Wendland).

**Neighbour set.** `neighbors=None` uses `model.pairs` (the symmetrised K-nearest-neighbour
graph with K = `model.k_neighbors`; face adjacency for cells); pass any `(P, 2)` int array
of node pairs instead (e.g. `overlap_neighbors`). It is structure: a concrete numpy array.

**Methods.** `"analytic"` uses the family's closed forms (`AbstractWeightFamily.node_density`,
`product_density`, `normalized_overlap`: Gaussian products, Gaussian/Wendland single weights,
boxes) and point deltas; `"quadrature"` uses a rule from `reddeform_jax._weights.quadrature`
(`quadrature=None` picks the family's default, exact for quadratics wherever one exists).
Which kinds a family supports follows from what it has (`supports`): a family without closed
forms is integrated by quadrature, one not integrable over R^3 by a `PointSet` only. The
closed forms of `Gaussian` are of the untapered Gaussian (design.md §2).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.spatial
from jaxtyping import Array, Float

from .._geometry.rigid import RigidTransforms
from .._weights.box import common_cells, face_weight
from .._weights.density import (
    Density,
    PairMoments,
    combine_densities,
    make_pair_moments,
    moments_from_samples,
    pair_residuals,
)
from .._weights.quadrature import AbstractQuadrature
from .._weights.registry import FAMILIES, resolve_family

KINDS = ("sumner", "botsch", "generalized", "generalized_neighbor")
METHODS = ("analytic", "quadrature")
PAIR_WEIGHTS = ("inverse_overlap", "overlap", "uniform", "botsch")
BOTSCH_FORMS = ("cell", "union", "neighborhood")
DEFAULT_PAIR_WEIGHT = {
    "sumner": "uniform",
    "botsch": "botsch",
    "generalized": "inverse_overlap",
    "generalized_neighbor": "overlap",
}


def _choices(xs) -> str:
    return ", ".join(map(repr, xs))


def valid_pair_weights(kind: str, weight, method: str) -> tuple[str, ...]:
    """The pair weights that have a meaning (and, analytically, a closed form) here;
    ``weight`` is a family or its alias."""
    family = resolve_family(weight)
    if kind == "botsch":
        return ("botsch", "uniform")
    if family.cells:
        # Face-adjacent cells have zero overlap: tau and the normalised overlap are undefined.
        return ("uniform", "botsch")
    if method == "analytic" and not (
        family.has_closed_product_density and family.has_closed_overlap
    ):
        return ("uniform",)
    return ("inverse_overlap", "overlap", "uniform")


def supports(family, kind: str, method: str) -> bool:
    """Whether ``kind`` is defined for ``family`` by ``method``: what the family's closed
    forms and integrability allow."""
    if kind == "botsch":
        return family.cells
    if kind == "sumner":
        return True
    if kind == "generalized":
        if family.cells:
            return False  # disjoint cells: every product vanishes
        return family.has_closed_product_density if method == "analytic" else True
    # generalized_neighbor
    return family.has_closed_node_density if method == "analytic" else True


def valid_weights(kind: str, method: str) -> tuple[str, ...]:
    """The built-in weight families (by alias) for which ``kind`` is defined by ``method``."""
    return tuple(name for name, cls in FAMILIES.items() if supports(cls(), kind, method))


def support_table() -> str:
    """Markdown table: which weight family supports which energy by which method."""
    fams = tuple(FAMILIES)
    lines = [
        "| energy | method | " + " | ".join(fams) + " |",
        "| --- | --- | " + " | ".join("---" for _ in fams) + " |",
    ]
    for kind in KINDS:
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


def _check(model, kind, method, pair_weight, quadrature, botsch_form):
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {_choices(KINDS)}; got {kind!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {_choices(METHODS)}; got {method!r}")
    if botsch_form not in BOTSCH_FORMS:
        raise ValueError(
            f"botsch_form must be one of {_choices(BOTSCH_FORMS)}; got {botsch_form!r}"
        )
    family = model.family
    if not supports(family, kind, method):
        other = [m for m in METHODS if supports(family, kind, m)]
        hint = f"; method={other[0]!r} supports it" if other else ""
        raise ValueError(
            f"kind={kind!r} with method={method!r} is not defined for weight="
            f"{family.name!r}: valid weights are {_choices(valid_weights(kind, method))}{hint}"
        )
    if pair_weight is None:
        pair_weight = DEFAULT_PAIR_WEIGHT[kind]
        if pair_weight not in valid_pair_weights(kind, family, method):
            pair_weight = "uniform"  # documented: where the kind's default has no meaning
    if pair_weight not in PAIR_WEIGHTS:
        raise ValueError(
            f"pair_weight must be one of {_choices(PAIR_WEIGHTS)}; got {pair_weight!r}"
        )
    pws = valid_pair_weights(kind, family, method)
    if pair_weight not in pws:
        raise ValueError(
            f"pair_weight={pair_weight!r} has no meaning for kind={kind!r}, weight="
            f"{model.weight!r}, method={method!r}: valid pair weights are {_choices(pws)}"
        )
    rule = None
    if method == "quadrature":
        rule = family.default_quadrature() if quadrature is None else quadrature
        if rule is None:
            raise ValueError(
                f"weight={model.weight!r} has no default quadrature rule: pass "
                "quadrature=PointSet(points, weights) with samples of the shape"
            )
        if not isinstance(rule, AbstractQuadrature):
            raise TypeError(f"quadrature must be a quadrature rule, got {type(rule).__name__}")
        rule.check_family(family)
    elif quadrature is not None:
        raise ValueError("quadrature= is only used with method='quadrature'")
    return pair_weight, rule


def _neighbor_pairs(model, neighbors) -> np.ndarray:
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


class _Analytic:
    """The family's closed-form densities, with the same interface as a quadrature rule."""

    @staticmethod
    def node_density(model) -> Density:
        return model.family.node_density(model.nodes, model.sigma)

    @staticmethod
    def product_density(model, j, k) -> Density:
        g, s = model.nodes, model.sigma
        return model.family.product_density(g[j], g[k], s[j], s[k])


def _pair_coefficient(model, source, pair_weight, j, k) -> Float[Array, " P"]:
    """``c_jk`` for the unique pairs ``(j, k)``."""
    g, s = model.nodes, model.sigma
    if pair_weight == "uniform":
        return jnp.ones(len(j), g.dtype)
    if pair_weight == "botsch":
        return face_weight(g[j], g[k], s[j], s[k])
    if isinstance(source, _Analytic) and pair_weight == "overlap":
        return model.family.normalized_overlap(g[j], g[k], s[j], s[k])
    overlap = source.product_density(model, j, k).mass
    if pair_weight == "inverse_overlap":
        return 1.0 / overlap
    n = np.arange(model.num_nodes)
    self_overlap = source.product_density(model, n, n).mass
    return overlap / jnp.sqrt(self_overlap[j] * self_overlap[k])


def _both(x):
    return jnp.concatenate([x, x], axis=0)


def energy_moments(
    model,
    kind: str = "generalized",
    method: str = "analytic",
    pair_weight: str | None = None,
    quadrature: AbstractQuadrature | None = None,
    neighbors=None,
    *,
    botsch_form: str = "cell",
) -> PairMoments:
    """The pair moments of an energy: its terms ``(j, k)``, masses, means and factors.

    **Arguments:**
    - `model`: a `ReducedModel`; traceable as a jit argument and differentiable in
      `model.nodes` and `model.sigma`.
    - `kind`: `"sumner" | "botsch" | "generalized" | "generalized_neighbor"` (see the module
      docstring for each density). Per-ordered-neighbour kinds (eq. 1, 3, 7) have two terms
      per pair, ``(j, k)`` then ``(k, j)``: terms ``t`` and ``t + P``.
    - `method`: `"analytic" | "quadrature"`.
    - `pair_weight`: `"inverse_overlap" | "overlap" | "uniform" | "botsch"`, `None` for the
      kind's default.
    - `quadrature`: a rule (`GaussHermite`, `BoxRule`, `MonteCarlo`, `PointSet`) for
      `method="quadrature"`; `None` for the family's default.
    - `neighbors`: `(P, 2)` int numpy array of pairs, `None` for `model.pairs`.
    - `botsch_form`: `"cell"` (eq. 3, default), `"union"` (eq. 2) or `"neighborhood"` (eq. 4).

    Raises `ValueError` (in Python, before any tracing) for a combination without meaning,
    naming the valid choices. Cost O(P) time and memory (times points per term for
    quadrature); nothing is n x n.
    """
    pair_weight, rule = _check(model, kind, method, pair_weight, quadrature, botsch_form)
    source = _Analytic() if rule is None else rule
    pairs = _neighbor_pairs(model, neighbors)
    pj, pk = pairs[:, 0], pairs[:, 1]
    oj, ok = np.concatenate([pj, pk]), np.concatenate([pk, pj])  # both orientations
    coef = _pair_coefficient(model, source, pair_weight, pj, pk)

    if kind == "sumner":
        # eq. 5: the density alpha_jk I_{g_k} is a one-point measure.
        dens = moments_from_samples(model.nodes[ok][:, None, :], _both(coef)[:, None])
        if rule is None:
            zero = jnp.zeros((len(ok), 3, 3), model.nodes.dtype)
            dens = Density(dens.mass, model.nodes[ok], zero, zero)
        return make_pair_moments(oj, ok, dens.mass, dens)

    if kind == "generalized":
        dens = source.product_density(model, pj, pk)
        if pair_weight == "inverse_overlap":
            # tau_jk int w_j w_k = 1 by definition (no 0/0 when the overlap underflows).
            mass = jnp.ones_like(dens.mass) if rule is None else (dens.mass > 0).astype(coef.dtype)
        else:
            mass = coef * dens.mass
        return make_pair_moments(pj, pk, mass, dens)

    node = source.node_density(model)
    if kind == "generalized_neighbor":
        present = (node.mass[ok] > 0).astype(coef.dtype)  # int w_k = 0: no term
        sub = Density(*(f[ok] for f in node))
        return make_pair_moments(oj, ok, _both(coef) * present, sub)

    # Botsch et al.: cells, their disjoint unions and the normalising volumes.
    if botsch_form == "cell":
        vol = node.mass[pj] + node.mass[pk]
        safe = jnp.where(vol > 0, vol, 1.0)
        sub = Density(*(f[ok] for f in node))
        return make_pair_moments(oj, ok, _both(coef / (2.0 * safe)) * sub.mass, sub)
    if botsch_form == "union":
        idx, mask = np.stack([pj, pk], axis=1), np.ones((len(pj), 2), bool)
    else:
        idx, mask = common_cells(model.num_nodes, pairs)
    region = combine_densities(Density(*(f[idx] for f in node)), jnp.asarray(mask))
    return make_pair_moments(pj, pk, coef * (region.mass > 0).astype(coef.dtype), region)


def energy_residuals(
    model,
    transforms: RigidTransforms,
    kind: str = "generalized",
    method: str = "analytic",
    pair_weight: str | None = None,
    quadrature: AbstractQuadrature | None = None,
    neighbors=None,
    *,
    botsch_form: str = "cell",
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
    kind: str = "generalized",
    method: str = "analytic",
    pair_weight: str | None = None,
    quadrature: AbstractQuadrature | None = None,
    neighbors=None,
    *,
    botsch_form: str = "cell",
) -> Float[Array, ""]:
    """The deformation energy (a scalar): the squared sum of `energy_residuals`.

    See `energy_moments` for the arguments and the module docstring for the definitions.
    Compiled once per (model structure, kind, method, pair weight, rule, neighbours).
    """
    _check_transforms(model, transforms)
    key = _Static(_neighbor_pairs(model, neighbors)) if neighbors is not None else None
    return _energy_jit(model, transforms, kind, method, pair_weight, quadrature, key, botsch_form)


class _Static:
    """A numpy array as hashable static jit data."""

    def __init__(self, a):
        self.a = np.array(a)
        self._h = hash((self.a.shape, self.a.tobytes()))

    def __hash__(self):
        return self._h

    def __eq__(self, other):
        return isinstance(other, _Static) and np.array_equal(self.a, other.a)


def _energy_impl(model, transforms, kind, method, pair_weight, quadrature, neighbors, form):
    nb = None if neighbors is None else neighbors.a
    r = energy_residuals(
        model, transforms, kind, method, pair_weight, quadrature, nb, botsch_form=form
    )
    return jnp.sum(r**2)


_energy_jit = eqx.filter_jit(_energy_impl)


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
