"""Energies as objects: the strings and keyword options are aliases of the very same
objects (same moments, same set-up, same compiled solve); each class checks its own
options; an energy defined outside the package runs through `rd.solve`."""

import functools
import itertools
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
import trimesh
from helpers import lifted_bar

import reddeform_jax as rd
from reddeform_jax._energy.registry import ENERGY_CLASSES, valid_pair_weights
from reddeform_jax.internal import as_energy

PTS = np.random.default_rng(0).uniform(-1, 1, size=(200, 3)) * [2.0, 1.0, 0.8]


@functools.cache
def _model(weight):
    fam = rd.Gaussian(cutoff=None) if weight == "gaussian" else weight
    return rd.ReducedModel.from_points(PTS, num_nodes=8, weight=fam, k_neighbors=3)


@functools.cache
def _transforms(n, seed=0):
    rng = np.random.default_rng(seed)
    q = jax.vmap(lambda p: jaxlie.SO3.exp(p).wxyz)(jnp.asarray(0.4 * rng.normal(size=(n, 3))))
    return rd.RigidTransforms(q, jnp.asarray(0.4 * rng.normal(size=(n, 3))))


def _value(model, T, *args, **kw):
    """The energy eagerly (one compilation per combination would dominate)."""
    m = rd.energy_moments(model, *args, **kw)
    return float(jnp.sum(rd.pair_residuals(m, model.nodes, T) ** 2))


def _combinations():
    """(weight, kind, method): every combination with a meaning."""
    out = []
    for weight, kind, method in itertools.product(
        rd.WEIGHT_FAMILIES, rd.ENERGIES, ("analytic", "quadrature")
    ):
        if weight in rd._energy.energy.valid_weights(kind, method):
            out.append((weight, kind, method))
    return out


def _rule(weight, method):
    if method == "quadrature" and weight == "embedded":
        return rd.PointSet(PTS[::4], jnp.full(50, 0.05))
    if method == "quadrature" and weight == "wendland":
        return rd.MonteCarlo(64, 0)
    return None


@pytest.mark.parametrize("weight,kind,method", _combinations())
def test_object_form_is_the_string_form(weight, kind, method):
    """Every pair weight (and the default) and every Botsch form: the object gives the
    moments and the energy of the string with its keywords, to 1e-12."""
    model = _model(weight)
    T = _transforms(model.num_nodes)
    cls = ENERGY_CLASSES[kind]
    quad = _rule(weight, method)
    forms = ("cell", "union", "neighborhood") if kind == "botsch" else (None,)
    for pw in (None, *valid_pair_weights(kind, weight, method)):
        for form in forms:
            kw = dict(method=method, pair_weight=pw, quadrature=quad, botsch_form=form)
            obj = cls(pair_weight=pw, method=method, quadrature=quad,
                      **({} if form is None else {"form": form}))  # fmt: skip
            if quad is None:  # (a PointSet's arrays do not compare as a bool)
                assert as_energy(kind, **kw) == obj
            want = _value(model, T, kind, **kw)
            assert want > 0
            for got in (_value(model, T, obj), _value(model, T, kind=obj)):
                assert abs(got - want) <= 1e-12 * want
            a, b = rd.energy_moments(model, kind, **kw), rd.energy_moments(model, obj)
            for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_jitted_energy_takes_objects():
    model = _model("gaussian")
    T = _transforms(model.num_nodes, 1)
    want = float(rd.energy(model, T, kind="sumner", pair_weight="overlap"))
    assert float(rd.energy(model, T, rd.Sumner(pair_weight="overlap"))) == pytest.approx(
        want, rel=1e-12
    )


def test_each_class_checks_its_own_options():
    with pytest.raises(ValueError, match="'inverse_overlap', 'overlap', 'uniform', 'botsch'"):
        rd.Sumner(pair_weight="tau")
    with pytest.raises(ValueError, match="'analytic', 'quadrature'"):
        rd.Generalized(method="exact")
    with pytest.raises(ValueError, match="'cell', 'union', 'neighborhood'"):
        rd.Botsch(form="cells")
    with pytest.raises(ValueError, match="only used with method='quadrature'"):
        rd.GeneralizedNeighbor(quadrature=rd.GaussHermite(3))
    with pytest.raises(TypeError, match="quadrature rule"):
        rd.Generalized(method="quadrature", quadrature="gauss")


def test_an_energy_refuses_what_a_models_family_does_not_allow():
    """Against a model, an energy checks what the model's family allows, naming the valid
    choices."""
    T = rd.RigidTransforms.identity(8)
    with pytest.raises(ValueError, match="valid weights are 'gaussian'.*quadrature"):
        rd.energy(_model("wendland"), T, rd.Generalized())
    with pytest.raises(ValueError, match="valid pair weights are 'uniform'"):
        rd.energy(_model("wendland"), T, rd.Sumner(pair_weight="overlap"))
    with pytest.raises(ValueError, match="valid weights are 'cells'"):
        rd.energy(_model("gaussian"), T, rd.Botsch())


def test_the_default_pair_weight_falls_back_to_uniform_where_its_own_has_no_meaning():
    assert rd.GeneralizedNeighbor().for_model(_model("wendland")).pair_weight == "uniform"
    assert rd.GeneralizedNeighbor().for_model(_model("gaussian")).pair_weight == "overlap"


def test_repeating_an_objects_own_options_is_no_conflict():
    model = _model("gaussian")
    T = _transforms(model.num_nodes, 2)
    e = rd.Generalized(pair_weight="overlap", method="quadrature")
    same = _value(model, T, e, method="quadrature", pair_weight="overlap")
    assert same == _value(model, T, e)


def test_a_loose_option_that_conflicts_with_the_object_is_refused():
    model = _model("gaussian")
    T = _transforms(model.num_nodes, 2)
    e = rd.Generalized(pair_weight="overlap", method="quadrature")
    with pytest.raises(ValueError, match="method='analytic' conflicts with the Generalized"):
        rd.energy(model, T, e, method="analytic")
    with pytest.raises(ValueError, match="pair_weight='uniform' conflicts"):
        rd.energy_moments(model, e, pair_weight="uniform")
    with pytest.raises(ValueError, match="own quadrature"):
        rd.energy(model, T, e, quadrature=rd.GaussHermite(3))
    with pytest.raises(ValueError, match="Generalized has no option form"):
        rd.energy(model, T, e, botsch_form="union")
    with pytest.raises(ValueError, match="method='analytic' conflicts"):
        rd.prepare(model, PTS[:3], energy=e, method="analytic")


def test_an_energy_that_is_unknown_or_unsupported_is_refused_before_any_trace():
    model = _model("gaussian")
    T = _transforms(model.num_nodes, 2)
    with pytest.raises(ValueError, match="energy must be one of 'sumner', 'botsch'"):
        rd.prepare(model, PTS[:3], energy="arap")
    with pytest.raises(TypeError, match="AbstractEnergy"):
        rd.energy(model, T, kind=3)
    with pytest.raises(ValueError, match="valid weights are 'cells'"):
        rd.fit(model, PTS, PTS, energy=rd.Botsch())  # at the boundary, before any trace


# --- an energy defined outside the package -----------------------------------------------


class NeighbourCentres(rd.AbstractEnergy):
    """``scale sum |T_j(g_k) - T_k(g_k)|^2`` over both orientations of every pair: Sumner's
    energy with uniform weights, written here from the public `rd.PairMoments` alone, with
    an option of its own."""

    name: ClassVar[str] = "neighbour_centres"
    pair_weights: ClassVar[tuple] = ("uniform",)

    scale: float = eqx.field(static=True, default=1.0)
    pair_weight: str | None = eqx.field(static=True, default=None)
    method: str = eqx.field(static=True, default="analytic")
    quadrature: object = None

    def supports(self, family):
        return True

    def valid_pair_weights(self, family):
        return ("uniform",)

    def pair_moments(self, model, pairs, coefficient):
        j = np.concatenate([pairs[:, 0], pairs[:, 1]])
        k = np.concatenate([pairs[:, 1], pairs[:, 0]])
        mass = self.scale * jnp.concatenate([coefficient, coefficient])
        zero = jnp.zeros((len(k), 3, 3), model.nodes.dtype)
        return rd.PairMoments(jnp.asarray(j, jnp.int32), jnp.asarray(k, jnp.int32), mass,
                              model.nodes[k], zero)  # fmt: skip


@pytest.fixture(scope="module")
def bar():
    return lifted_bar(16, weight=rd.Gaussian(cutoff=None))


def _direct_neighbour_centres(model, T):
    """``sum |T_j(g_k) - T_k(g_k)|^2`` over both orientations of every pair, by a loop."""
    g, R, t = np.asarray(model.nodes), np.asarray(T.rotation_matrix), np.asarray(T.translation)
    at = lambda a, x: R[a] @ (x - g[a]) + g[a] + t[a]
    return sum(np.sum((at(a, g[b]) - at(b, g[b])) ** 2)
               for j, k in model.pairs for a, b in ((j, k), (k, j)))  # fmt: skip


@pytest.mark.slow
def test_an_energy_defined_outside_the_package_is_its_direct_sum(bar):
    model, _, _ = bar
    T = _transforms(model.num_nodes, 3)
    want = _direct_neighbour_centres(model, T)
    assert _value(model, T, NeighbourCentres()) == pytest.approx(want, rel=1e-12)


@pytest.mark.slow
def test_an_energy_defined_outside_the_package_scales_with_its_own_option(bar):
    model, _, _ = bar
    T = _transforms(model.num_nodes, 3)
    want = _direct_neighbour_centres(model, T)
    assert _value(model, T, NeighbourCentres(scale=2.0)) == pytest.approx(2 * want, rel=1e-12)


@pytest.mark.slow
def test_an_energy_defined_outside_the_package_checks_its_pair_weight():
    with pytest.raises(ValueError, match="one of 'uniform'"):
        NeighbourCentres(pair_weight="overlap")


@pytest.fixture(scope="module")
def outside_and_sumner_solves(bar):
    """The bar solved end to end with `NeighbourCentres` and with the built-in Sumner."""
    model, sources, targets = bar
    ours = rd.solve(model, sources, targets, energy=NeighbourCentres())
    theirs = rd.solve(model, sources, targets, energy="sumner")
    return ours, theirs


@pytest.mark.slow
def test_an_energy_defined_outside_the_package_has_sumners_minimiser(bar,
                                                                      outside_and_sumner_solves):
    model, sources, _ = bar
    ours, theirs = outside_and_sumner_solves
    assert bool(ours.converged) and bool(theirs.converged)
    deformed = lambda s: np.asarray(rd.deform(model, s.transforms, sources))
    np.testing.assert_allclose(deformed(ours), deformed(theirs), atol=1e-9)


@pytest.mark.slow
def test_the_solve_reports_the_value_of_an_energy_defined_outside_the_package(
    bar, outside_and_sumner_solves
):
    model, _, _ = bar
    ours, _ = outside_and_sumner_solves
    assert float(ours.energy_terms["deformation"]) == pytest.approx(
        _value(model, ours.transforms, NeighbourCentres()), rel=1e-9
    )


def test_a_name_and_its_object_share_one_set_up(bar):
    """`prepare` keys its cache on the energy object: the name and the object it stands
    for find the same `PreparedSolve`, hence the same compiled solve."""
    model, sources, _ = bar
    a = rd.prepare(model, sources, energy="generalized_neighbor", pair_weight="uniform")
    b = rd.prepare(model, sources, energy=rd.GeneralizedNeighbor(pair_weight="uniform"))
    assert a is b
    assert b.params.energy == rd.GeneralizedNeighbor(pair_weight="uniform")


def test_a_misspelt_keyword_of_the_solve_is_refused(bar):
    model, sources, _ = bar
    with pytest.raises(TypeError, match="unexpected keyword"):
        rd.solve(model, sources, sources, metod="quadrature")


@functools.cache
def _point_set_bar():
    """The lifted bar with embedded weights and a `PointSet` rule over its vertices:
    ``(model, rule, energy, handle points, targets, prepared solve)``."""
    pts = np.asarray(trimesh.creation.box(extents=(4, 1, 1)).subdivide_to_size(0.5).vertices)
    ends = np.flatnonzero(np.abs(pts[:, 0]) > 1.99)
    targets = pts[ends].copy()
    targets[pts[ends, 0] > 0, 2] += 1.0
    model = rd.ReducedModel.from_points(pts, 12, weight="embedded")
    rule = rd.PointSet(pts, jnp.full(len(pts), 0.01))
    e = rd.Generalized(method="quadrature", quadrature=rule)
    return model, rule, e, pts, ends, targets, rd.prepare(model, pts[ends], energy=e)


@pytest.mark.slow
def test_a_point_set_energy_and_its_name_share_one_set_up():
    """A `PointSet` rule's points are array leaves of the energy: the name with keywords and
    the object share one set-up."""
    model, rule, _, pts, ends, _, a = _point_set_bar()
    assert a is rd.prepare(model, pts[ends], energy="generalized", method="quadrature",
                           quadrature=rule)  # fmt: skip


@pytest.mark.slow
def test_the_gradient_through_a_point_set_energys_solve_is_the_central_difference():
    model, _, _, pts, _, targets, a = _point_set_bar()
    probe = np.asarray(pts[::7])
    loss = lambda t: jnp.sum(rd.deform(model, a.solve(t).transforms, probe) ** 2)
    t0 = jnp.asarray(targets)
    d = jnp.asarray(np.random.default_rng(1).normal(size=targets.shape))
    eps = 1e-5
    fd = (loss(t0 + eps * d) - loss(t0 - eps * d)) / (2 * eps)
    assert float(jnp.sum(jax.grad(loss)(t0) * d)) == pytest.approx(float(fd), rel=1e-4)
