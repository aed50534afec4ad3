"""Energies: closed forms = exact quadrature, the paper's identities, invariances, residual
form and derivatives, and slow direct implementations of the paper's formulas."""

import functools
import itertools

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

import reddeform_jax as rd
from reddeform_jax._energy.energy import valid_pair_weights

PTS = np.random.default_rng(0).uniform(-1, 1, size=(300, 3)) * [2.0, 1.0, 0.8]


@functools.cache
def _model(weight="gaussian", n=10, **kw):
    """The Gaussian here is the untapered one, whose energies the closed forms are, bound to
    its K nearest nodes (the tapered default against quadrature: test_families). Wendland's
    K is derived (a budget would cut its ball supports)."""
    kw = {"k_neighbors": 3, **kw}
    if weight == "gaussian":
        weight = rd.Gaussian(cutoff=None)
    elif weight == "wendland":
        kw.pop("k_support", None)
    return rd.ReducedModel.from_points(PTS, num_nodes=n, weight=weight, **kw)


@functools.cache
def _random_transforms(n, seed=0, scale=0.4):
    rng = np.random.default_rng(seed)
    q = jax.vmap(lambda p: jaxlie.SO3.exp(p).wxyz)(jnp.asarray(scale * rng.normal(size=(n, 3))))
    return rd.RigidTransforms(q, jnp.asarray(scale * rng.normal(size=(n, 3))))


def _eager_energy(model, T, *args, **kw):
    """Energy without jit (one compile per combination would dominate the suite's time)."""
    m = rd.energy_moments(model, *args, **kw)
    return float(jnp.sum(rd.pair_residuals(m, model.nodes, T) ** 2))


# (weight, kind, pair_weight, botsch_form): every energy that has both a closed form and a
# quadrature rule exact for quadratics.
EXACT_CASES = (
    [("gaussian", "sumner", pw, "cell") for pw in ("uniform", "overlap", "inverse_overlap")]
    + [("gaussian", "generalized", pw, "cell") for pw in ("uniform", "overlap", "inverse_overlap")]
    + [
        ("gaussian", "generalized_neighbor", pw, "cell")
        for pw in ("uniform", "overlap", "inverse_overlap")
    ]
    + [("cells", "generalized_neighbor", "uniform", "cell")]
    + [
        ("cells", "botsch", pw, f)
        for pw in ("botsch", "uniform")
        for f in ("cell", "union", "neighborhood")
    ]
    + [(w, "sumner", "uniform", "cell") for w in ("wendland", "embedded", "cells")]
)


@pytest.mark.parametrize("weight,kind,pw,form", EXACT_CASES)
def test_analytic_equals_exact_quadrature(weight, kind, pw, form):
    model = _model(weight, n=10 if weight != "cells" else 12)
    T = _random_transforms(model.num_nodes, 1)
    kw = {"pair_weight": pw, "botsch_form": form}
    a = _eager_energy(model, T, kind, "analytic", **kw)
    quad = rd.PointSet(model.nodes, jnp.ones(model.num_nodes)) if weight == "embedded" else None
    q = _eager_energy(model, T, kind, "quadrature", quadrature=quad, **kw)
    assert a > 0 and np.isfinite(q)
    assert abs(a - q) <= 1e-10 * a


def test_sumner_uniform_is_the_api_formula():
    model = _model()
    T = _random_transforms(model.num_nodes, 2)
    g = np.asarray(model.nodes)
    R, t = np.asarray(T.rotation_matrix), np.asarray(T.translation)
    apply = lambda j, x: R[j] @ (x - g[j]) + g[j] + t[j]
    want = sum(
        np.sum((apply(a, g[b]) - apply(b, g[b])) ** 2)
        for j, k in model.pairs
        for a, b in ((j, k), (k, j))
    )
    got = float(rd.energy(model, T, kind="sumner", pair_weight="uniform"))
    assert abs(got - want) <= 1e-12 * want


def test_generalized_paper_tau_is_the_api_formula():
    model = _model()
    T = _random_transforms(model.num_nodes, 3)
    g, s = np.asarray(model.nodes), np.asarray(model.sigma)
    R, t = np.asarray(T.rotation_matrix), np.asarray(T.translation)
    want = 0.0
    for j, k in model.pairs:
        v = s[j] ** 2 + s[k] ** 2
        mu = (s[k] ** 2 * g[j] + s[j] ** 2 * g[k]) / v
        s2 = s[j] ** 2 * s[k] ** 2 / v
        d = (R[j] @ (mu - g[j]) + g[j] + t[j]) - (R[k] @ (mu - g[k]) + g[k] + t[k])
        want += d @ d + s2 * np.sum((R[j] - R[k]) ** 2)
    got = float(rd.energy(model, T))  # defaults: generalized, analytic, inverse_overlap
    assert abs(got - want) <= 1e-12 * want


# --- direct, slow implementations of the paper's formulas (numpy loops over pairs) ---------


def _grid(centre, half, h):
    ax = [np.arange(c - half, c + half + h / 2, h) for c in centre]
    x = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    return x, h**3


def _delta2(R, t, g, j, k, x):
    tj = (x - g[j]) @ R[j].T + g[j] + t[j]
    tk = (x - g[k]) @ R[k].T + g[k] + t[k]
    return np.sum((tj - tk) ** 2, axis=1)


@pytest.mark.parametrize("kind", ["generalized", "generalized_neighbor", "sumner"])
def test_against_direct_grid_integration_of_the_paper(kind):
    """eq. 6, eq. 7 (tau_jk = 1 / int w_j w_k, the paper) and eq. 1 with alpha = tau, by
    trapezoidal integration on a grid (spectrally accurate for Gaussians)."""
    model = _model(n=6, sigma=0.6)
    T = _random_transforms(model.num_nodes, 4)
    g, s = np.asarray(model.nodes), np.asarray(model.sigma)
    R, t = np.asarray(T.rotation_matrix), np.asarray(T.translation)
    w = lambda j, x: np.exp(-np.sum((x - g[j]) ** 2, axis=1) / (2 * s[j] ** 2))
    want = 0.0
    for j, k in model.pairs:
        x, dv = _grid(0.5 * (g[j] + g[k]), 0.5 * np.linalg.norm(g[j] - g[k]) + 7 * 0.6, 0.25)
        tau = 1.0 / (np.sum(w(j, x) * w(k, x)) * dv)
        if kind == "generalized":
            want += tau * np.sum(w(j, x) * w(k, x) * _delta2(R, t, g, j, k, x)) * dv
            continue
        for a, b in ((j, k), (k, j)):
            if kind == "sumner":
                want += tau * _delta2(R, t, g, a, b, g[b][None])[0]
            else:
                y, dy = _grid(g[b], 7 * 0.6, 0.25)
                want += tau * np.sum(w(b, y) * _delta2(R, t, g, a, b, y)) / np.sum(w(b, y))
    got = float(rd.energy(model, T, kind=kind, pair_weight="inverse_overlap"))
    assert abs(got - want) <= 1e-8 * want


# --- the paper's identities ------------------------------------------------------------------


def _eq7_scales(pw):
    return (0.2, 0.1, 0.05) if pw == "uniform" else (0.3, 0.2, 0.15)


@functools.cache
def _eq7_and_eq1(pw, sig):
    """eq. 7 and eq. 1 (same pair weights) and ``sum_t c_jk sigma_k^2 |R_j - R_k|_F^2``."""
    model = _model(n=8, sigma=sig)
    T = _random_transforms(model.num_nodes, 5)
    e7 = _eager_energy(model, T, "generalized_neighbor", pair_weight=pw)
    e1 = _eager_energy(model, T, "sumner", pair_weight=pw)
    m = rd.energy_moments(model, "sumner", pair_weight=pw)
    R = np.asarray(T.rotation_matrix)
    extra = sum(
        float(c) * sig**2 * np.sum((R[a] - R[b]) ** 2)
        for c, a, b in zip(np.asarray(m.mass), np.asarray(m.j), np.asarray(m.k))
    )
    return e7, e1, extra


@pytest.mark.parametrize("pw", ["uniform", "overlap", "inverse_overlap"])
def test_eq7_is_eq1_plus_the_rotation_term(pw):
    """eq. 7 = eq. 1 + sum_t c_jk sigma_k^2 |R_j - R_k|_F^2 exactly (same pair weights)."""
    for sig in _eq7_scales(pw):
        e7, e1, extra = _eq7_and_eq1(pw, sig)
        assert abs((e7 - e1) - extra) <= 1e-10 * e7


@pytest.mark.parametrize("pw", ["uniform", "overlap", "inverse_overlap"])
def test_eq7_tends_to_eq1_as_sigma_vanishes(pw):
    """The relative gap vanishes like sigma^2 (exactly so for uniform weights)."""
    gaps = []
    for sig in _eq7_scales(pw):
        e7, e1, _ = _eq7_and_eq1(pw, sig)
        gaps.append((e7 - e1) / e1)
    assert np.all(np.diff(gaps) < 0) and gaps[-1] < 0.05
    if pw == "uniform":
        ratios = np.array(gaps[:-1]) / np.array(gaps[1:])
        np.testing.assert_allclose(ratios, 4.0, rtol=1e-9)


def test_eq5_is_eq1():
    """eq. 5 writes alpha_jk I_{g_k} as a density: the one-point quadrature path gives eq. 1."""
    model = _model()
    T = _random_transforms(model.num_nodes, 6)
    pset = rd.PointSet(model.nodes, jnp.ones(model.num_nodes))
    e1 = _eager_energy(model, T, "sumner", "analytic", "uniform")
    e5 = _eager_energy(model, T, "sumner", "quadrature", "uniform", pset)
    assert abs(e1 - e5) <= 1e-13 * e1


@functools.cache
def _cells_model():
    pts = np.random.default_rng(7).uniform(0, 1, size=(400, 3)) * [3.0, 2.0, 1.0]
    return rd.ReducedModel.from_points(pts, num_nodes=6, weight="cells")


def _voxel_botsch(model, T, form, m=24):
    """Brute force: midpoint sums on a voxel grid of the indicator definitions (eq. 2-4)."""
    g, h = np.asarray(model.nodes), float(model.sigma[0])
    R, t = np.asarray(T.rotation_matrix), np.asarray(T.translation)
    step = 2 * h / m
    lo, hi = g.min(0) - h, g.max(0) + h
    ax = [np.arange(a + step / 2, b, step) for a, b in zip(lo, hi)]
    x = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    dv = step**3
    inside = lambda c: np.all(np.abs(x - g[c]) <= h, axis=1)
    nbrs = {i: {i} for i in range(len(g))}
    for j, k in model.pairs:
        nbrs[j].add(k)
        nbrs[k].add(j)
    total = 0.0
    for j, k in model.pairs:
        w_jk = (2 * h) ** 2 / (2 * h)  # shared face area / sum of centre-to-face distances
        union = inside(j) | inside(k)
        vol = np.sum(union) * dv
        if form == "union":  # eq. 2
            total += w_jk / vol * np.sum(union * _delta2(R, t, g, j, k, x)) * dv
        elif form == "cell":  # eq. 3, both orientations
            for a, b in ((j, k), (k, j)):
                total += w_jk / (2 * vol) * np.sum(inside(b) * _delta2(R, t, g, a, b, x)) * dv
        else:  # eq. 4
            vj = np.any([inside(c) for c in nbrs[j]], axis=0)
            vk = np.any([inside(c) for c in nbrs[k]], axis=0)
            both = vj & vk
            total += w_jk / (np.sum(both) * dv) * np.sum(both * _delta2(R, t, g, j, k, x)) * dv
    return total


@pytest.mark.parametrize("form", ["cell", "union", "neighborhood"])
def test_botsch_against_voxel_integration(form):
    model = _cells_model()
    T = _random_transforms(model.num_nodes, 8, scale=0.3)
    want = _voxel_botsch(model, T, form)
    got = _eager_energy(model, T, "botsch", botsch_form=form)
    # the midpoint rule's error on a quadratic is O((step / edge)^2) ~ 1/(12 m^2) relative
    assert abs(got - want) <= 1e-3 * want


@functools.cache
def _botsch_energy(form):
    model = _cells_model()
    return _eager_energy(model, _random_transforms(model.num_nodes, 9), "botsch", botsch_form=form)


def test_botsch_eq3_as_written_is_half_of_eq2():
    e2, e3 = _botsch_energy("union"), _botsch_energy("cell")
    assert abs(e3 - e2 / 2) <= 1e-12 * e2


def test_botsch_eq4_is_eq2_on_a_cubic_grid():
    """On a cubic grid V_j ∩ V_k = C_j ∪ C_k."""
    e2, e4 = _botsch_energy("union"), _botsch_energy("neighborhood")
    assert abs(e4 - e2) <= 1e-12 * e2


# --- axioms over every kind / weight / method ------------------------------------------------


def _all_cases():
    cases = []
    for weight, kind, method in itertools.product(
        rd.WEIGHT_FAMILIES, rd._energy.energy.KINDS, rd._energy.energy.METHODS
    ):
        if weight not in rd._energy.energy.valid_weights(kind, method):
            continue
        cases.append((weight, kind, method))
    return cases


@functools.cache
def _setup(weight, kind, method):
    """The model and the energy's keywords for one case of `_all_cases`, the same objects for
    the same case (the tests of one case share them)."""
    model = _cells_model() if weight == "cells" else _model(weight, n=8, k_support=4)
    quad = None
    if method == "quadrature" and weight == "embedded":
        quad = rd.PointSet(PTS[::3], jnp.full(100, 0.05))
    elif method == "quadrature" and weight == "wendland":
        quad = rd.MonteCarlo(64, 0)
    return model, {"kind": kind, "method": method, "quadrature": quad}


@functools.cache
def _axiom_energy(weight, kind, method):
    """The energy of one case at the random transforms the axioms start from."""
    model, kw = _setup(weight, kind, method)
    return _eager_energy(model, _random_transforms(model.num_nodes, 10), **kw)


# One rigid motion of the whole shape, left-composed with every node's transform.
G_R = np.asarray(jaxlie.SO3.exp(jnp.array([0.3, -0.5, 0.2])).as_matrix())
G_T = np.array([0.4, -0.1, 0.7])


@pytest.mark.parametrize("weight,kind,method", _all_cases())
def test_the_energy_is_positive_away_from_a_rigid_motion(weight, kind, method):
    e = _axiom_energy(weight, kind, method)
    assert np.isfinite(e) and e > 0


@pytest.mark.parametrize("weight,kind,method", _all_cases())
def test_the_energy_vanishes_for_one_rigid_motion(weight, kind, method):
    """Zero for one rigid motion at every node (left-composed with the identity)."""
    model, kw = _setup(weight, kind, method)
    rigid = rd.RigidTransforms.identity(model.num_nodes).left_compose_global(model.nodes, G_R, G_T)
    scale = _axiom_energy(weight, kind, method)
    assert abs(_eager_energy(model, rigid, **kw)) <= 1e-20 + 1e-12 * scale


@pytest.mark.parametrize("weight,kind,method", _all_cases())
def test_the_energy_is_invariant_under_a_rigid_motion(weight, kind, method):
    """One rigid motion left-composed with every T_j changes nothing."""
    model, kw = _setup(weight, kind, method)
    e = _axiom_energy(weight, kind, method)
    moved = _random_transforms(model.num_nodes, 10).left_compose_global(model.nodes, G_R, G_T)
    assert abs(_eager_energy(model, moved, **kw) - e) <= 1e-10 * e


@pytest.mark.parametrize("weight,kind,method", _all_cases())
def test_the_energy_is_symmetric_in_the_pair_order(weight, kind, method):
    """Listing the pairs the other way round, (k, j) for (j, k), changes nothing."""
    model, kw = _setup(weight, kind, method)
    e = _axiom_energy(weight, kind, method)
    flipped = model.pairs[:, ::-1].copy()
    T = _random_transforms(model.num_nodes, 10)
    assert abs(_eager_energy(model, T, neighbors=flipped, **kw) - e) <= 1e-10 * e


@pytest.mark.parametrize("weight,kind,method", _all_cases())
def test_the_energy_is_the_sum_of_squares_of_its_twelve_residuals_per_pair(weight, kind, method):
    model, kw = _setup(weight, kind, method)
    e = _axiom_energy(weight, kind, method)
    r = rd.energy_residuals(model, _random_transforms(model.num_nodes, 10), **kw)
    assert r.shape[1] == 12
    assert abs(float(jnp.sum(r**2)) - e) <= 1e-12 * e


def test_energy_matches_residuals_under_jit():
    model = _model()
    T = _random_transforms(model.num_nodes, 11)
    r = rd.energy_residuals(model, T, kind="generalized_neighbor")
    assert abs(
        float(rd.energy(model, T, kind="generalized_neighbor")) - float(jnp.sum(r**2))
    ) <= 1e-12 * float(jnp.sum(r**2))


# --- derivatives -----------------------------------------------------------------------------


DERIV_CASES = [
    ("gaussian", "generalized", "analytic"),
    ("gaussian", "generalized_neighbor", "quadrature"),
    ("cells", "botsch", "analytic"),
]


def _pose_residuals(weight, kind, method):
    """The case's residuals as a function of a twist increment of every node from ``T``."""
    model, kw = _setup(weight, kind, method)
    n = model.num_nodes

    def res(inc, T):
        return rd.energy_residuals(model, T.retract_exp(inc.reshape(n, 6)), **kw).ravel()

    return res, n


def _deriv_poses(n):
    """The identity and random transforms: where the pose derivatives are checked."""
    return (rd.RigidTransforms.identity(n), _random_transforms(n, 12))


@pytest.mark.parametrize("weight,kind,method", DERIV_CASES)
def test_forward_and_reverse_jacobians_of_the_residuals_agree(weight, kind, method):
    """jacfwd = jacrev on the residuals, at the identity and at random transforms."""
    res, n = _pose_residuals(weight, kind, method)
    jf, jr = jax.jit(jax.jacfwd(res)), jax.jit(jax.jacrev(res))
    inc0 = jnp.zeros(6 * n)
    for T in _deriv_poses(n):
        a, b = jf(inc0, T), jr(inc0, T)
        assert np.all(np.isfinite(a)) and np.abs(a - b).max() <= 1e-12 * (1 + np.abs(a).max())


@pytest.mark.parametrize("weight,kind,method", DERIV_CASES)
def test_the_gradient_in_the_poses_is_the_central_difference(weight, kind, method):
    """At the identity and at random transforms."""
    res, n = _pose_residuals(weight, kind, method)
    f = jax.jit(lambda inc, T: jnp.sum(res(inc, T) ** 2))
    grad = jax.jit(jax.grad(f))
    inc0 = jnp.zeros(6 * n)
    d = jnp.asarray(np.random.default_rng(13).normal(size=6 * n))
    eps = 1e-5
    for T in _deriv_poses(n):
        fd = (f(inc0 + eps * d, T) - f(inc0 - eps * d, T)) / (2 * eps)
        assert abs(float(grad(inc0, T) @ d - fd)) <= 1e-6 * (1 + abs(float(fd)))


@pytest.mark.parametrize("weight,kind,method", DERIV_CASES)
def test_the_gradient_in_the_nodes_and_widths_is_the_central_difference(weight, kind, method):
    model, kw = _setup(weight, kind, method)
    n = model.num_nodes
    eps = 1e-5
    Tr = _random_transforms(n, 14)

    @jax.jit
    def e_of(nodes, sigma):
        m = rd.ReducedModel(
            nodes,
            sigma,
            model._pairs,
            model.weight,
            model.k_support,
            model.k_neighbors,
            model.num_components,
        )
        return jnp.sum(rd.energy_residuals(m, Tr, **kw) ** 2)

    gn, gs = jax.jit(jax.grad(e_of, argnums=(0, 1)))(model.nodes, model.sigma)
    assert np.all(np.isfinite(gn)) and np.all(np.isfinite(gs))
    if weight == "cells":
        # a grid of equal cubes: move them together (w_jk has kinks where cube sizes tie)
        dn, ds = jnp.zeros(model.nodes.shape), jnp.full(model.sigma.shape, 0.1)
    else:
        dn = jnp.asarray(np.random.default_rng(15).normal(size=model.nodes.shape))
        ds = jnp.asarray(np.random.default_rng(16).normal(size=model.sigma.shape)) * 0.1
    fd = (
        e_of(model.nodes + eps * dn, model.sigma + eps * ds)
        - e_of(model.nodes - eps * dn, model.sigma - eps * ds)
    ) / (2 * eps)
    an = jnp.sum(gn * dn) + jnp.sum(gs * ds)
    assert abs(float(an - fd)) <= 1e-6 * (1 + abs(float(fd)))


@pytest.mark.slow
def test_shape_aware_gradients_finite_with_empty_terms():
    """A point set covering half the shape leaves some pairs without material: their terms
    vanish, and gradients stay finite (no sqrt(0) NaN)."""
    model = _model(n=10, k_support=3)
    x = PTS[PTS[:, 0] < 0][::2]
    rule = rd.PointSet(x, jnp.full(len(x), 0.01))
    T = _random_transforms(model.num_nodes, 20)
    m = rd.energy_moments(model, "generalized", "quadrature", quadrature=rule)
    assert np.any(np.asarray(m.mass) == 0) and np.any(np.asarray(m.mass) > 0)

    def e(nodes, t):
        mod = rd.ReducedModel(
            nodes,
            model.sigma,
            model._pairs,
            model.weight,
            model.k_support,
            model.k_neighbors,
            model.num_components,
        )
        tr = rd.RigidTransforms(T.quat_wxyz, t)
        return rd.energy(mod, tr, kind="generalized", method="quadrature", quadrature=rule)

    gn, gt = jax.grad(e, argnums=(0, 1))(model.nodes, T.translation)
    assert np.all(np.isfinite(gn)) and np.all(np.isfinite(gt))


def test_moments_traceable_with_model_as_jit_argument():
    model = _model()
    T = _random_transforms(model.num_nodes, 17)

    @jax.jit
    def f(model, T):
        m = rd.energy_moments(model, "generalized", "quadrature")
        return jnp.sum(rd.pair_residuals(m, model.nodes, T) ** 2)

    assert abs(float(f(model, T)) - float(rd.energy(model, T))) <= 1e-10 * float(f(model, T))


# --- validation --------------------------------------------------------------------------


def test_meaningless_combinations_raise_naming_choices():
    wend = _model("wendland")
    T = rd.RigidTransforms.identity(wend.num_nodes)
    with pytest.raises(ValueError, match="valid weights are 'gaussian'.*quadrature"):
        rd.energy(wend, T, kind="generalized", method="analytic")
    with pytest.raises(ValueError, match="'sumner', 'botsch'"):
        rd.energy(wend, T, kind="nope")
    with pytest.raises(ValueError, match="'analytic', 'quadrature'"):
        rd.energy(wend, T, method="exact")
    with pytest.raises(ValueError, match="valid pair weights are 'uniform'"):
        rd.energy(wend, T, kind="sumner", pair_weight="overlap")
    with pytest.raises(ValueError, match="'cells'"):
        rd.energy(_model(), rd.RigidTransforms.identity(10), kind="botsch")
    with pytest.raises(ValueError, match="'cell', 'union', 'neighborhood'"):
        rd.energy(_cells_model(), rd.RigidTransforms.identity(6), kind="botsch", botsch_form="x")
    with pytest.raises(ValueError, match="nodes"):
        rd.energy(wend, rd.RigidTransforms.identity(3), kind="sumner")


def test_the_generalized_gaussian_closed_form_takes_every_pair_weight():
    assert valid_pair_weights("generalized", "gaussian", "analytic") == (
        "inverse_overlap",
        "overlap",
        "uniform",
    )


def test_a_subset_of_the_pairs_has_less_energy():
    """The neighbour set is a parameter: half the pairs give part of the energy."""
    model = _model()
    T = _random_transforms(model.num_nodes, 18)
    sub = model.pairs[::2]
    e_sub = _eager_energy(model, T, "generalized", neighbors=sub)
    e_all = _eager_energy(model, T, "generalized")
    assert 0 < e_sub < e_all


def test_overlap_neighbors_are_pairs_the_energy_takes():
    model = _model()
    T = _random_transforms(model.num_nodes, 18)
    ov = rd.overlap_neighbors(model, 0.05)
    assert ov.shape[1] == 2 and len(ov) > 0
    assert np.isfinite(_eager_energy(model, T, "generalized", neighbors=ov))


def test_a_pair_naming_a_node_the_model_lacks_is_refused():
    model = _model()
    with pytest.raises(ValueError):
        rd.energy(model, _random_transforms(model.num_nodes, 18), neighbors=np.array([[0, 99]]))


def test_support_table_lists_every_kind():
    table = rd.support_table()
    for kind in rd._energy.energy.KINDS:
        assert f"`{kind}`" in table


def test_cost_is_linear_in_pairs():
    """The largest array in the traced energy + gradient grows linearly with the model
    (doubling n and the pairs doubles it): nothing is n x n."""
    from reddeform_jax._geometry import graph as _graph
    from reddeform_jax.internal import StaticArray

    def largest(n, kind, method):
        nodes = np.random.default_rng(19).uniform(0, 1, size=(n, 3))
        pairs = _graph.knn_pairs(nodes, 4)
        model = rd.ReducedModel(
            jnp.asarray(nodes), jnp.full(n, 0.05), StaticArray(pairs), "gaussian", 8, 4, 1
        )
        T = rd.RigidTransforms.identity(n)
        f = jax.value_and_grad(lambda T, m: rd.energy(m, T, kind=kind, method=method), (0, 1))
        return _largest_array(jax.make_jaxpr(f)(T, model).jaxpr), len(pairs)

    for kind, method in [("generalized", "analytic"), ("generalized_neighbor", "quadrature")]:
        (a, pa), (b, pb) = largest(1500, kind, method), largest(3000, kind, method)
        assert b / a <= 1.2 * max(2.0, pb / pa)


def _largest_array(jaxpr) -> int:
    """The largest intermediate array in a jaxpr, sub-jaxprs (jit, custom rules) included."""
    biggest = 0
    for eqn in jaxpr.eqns:
        for v in eqn.outvars:
            biggest = max(biggest, int(np.prod(getattr(v.aval, "shape", ()))))
        for p in eqn.params.values():
            for sub in p if isinstance(p, (tuple, list)) else [p]:
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    biggest = max(biggest, _largest_array(inner))
    return biggest
