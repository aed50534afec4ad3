"""Weight families as classes: aliases, a family defined outside the package end to end,
continuity and C1 of the blend, partition of unity, and the binding's budget."""

import functools
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reddeform_jax as rd
from reddeform_jax.internal import needed_support


def _cloud(n=400, seed=0):
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 3)) * [2.0, 1.0, 0.5]


def _transforms(n, seed=0, spread=0.3, shift=0.1):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4)) * np.array([1.0, spread, spread, spread])
    q[:, 0] = np.abs(q[:, 0]) + 1.0
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return rd.RigidTransforms(jnp.asarray(q), jnp.asarray(shift * rng.normal(size=(n, 3))))


def _dense_weights(model, x):
    """phi_j(x) for every node j, `(n,)`, through the model's binding."""
    b = model.bind(x[None])
    return jnp.zeros(model.num_nodes, x.dtype).at[b.indices[0]].add(b.weights[0])


def _all_node_weights(model, x):
    """phi(x) `(N, n)` from every node, without any binding: the independent route."""
    fam, g, s = model.family, np.asarray(model.nodes), np.asarray(model.sigma)
    w = np.asarray(fam.weight(jnp.asarray(x[:, None, :] - g[None]), jnp.asarray(s[None])))
    return w / w.sum(axis=1, keepdims=True)


# --- aliases and classes -----------------------------------------------------------------


@pytest.mark.parametrize("name, cls", [("gaussian", rd.Gaussian), ("wendland", rd.Wendland),
                                       ("embedded", rd.Embedded), ("cells", rd.Cells)])
def test_an_alias_gives_the_same_model_as_its_class(name, cls):
    pts = _cloud()
    by_name = rd.ReducedModel.from_points(pts, num_nodes=20, weight=name)
    by_class = rd.ReducedModel.from_points(pts, num_nodes=20, weight=cls())
    assert by_name.family == cls() and by_name.weight == name
    assert by_name.k_support == by_class.k_support
    np.testing.assert_array_equal(np.asarray(by_name.sigma), np.asarray(by_class.sigma))
    assert name in rd.WEIGHT_FAMILIES


def test_the_family_is_static_structure_of_the_model():
    model = rd.ReducedModel.from_points(_cloud(), num_nodes=20, weight=rd.Gaussian(cutoff=2.5))
    assert len(jax.tree_util.tree_leaves(model)) == 2  # nodes and sigma only


def test_families_hash_and_compare_by_their_options():
    model = rd.ReducedModel.from_points(_cloud(), num_nodes=20, weight=rd.Gaussian(cutoff=2.5))
    assert hash(rd.Gaussian(cutoff=2.5)) == hash(model.family)
    assert rd.Gaussian(cutoff=2.5) != rd.Gaussian(cutoff=2.0)


def test_jit_does_not_confuse_two_families():
    """A different family is a different static structure."""
    pts = _cloud()
    model = rd.ReducedModel.from_points(pts, num_nodes=20, weight=rd.Gaussian(cutoff=2.5))
    other = rd.ReducedModel(model.nodes, model.sigma, model._pairs, rd.Gaussian(cutoff=3.0),
                            model.k_support, model.k_neighbors, model.num_components)
    f = eqx.filter_jit(lambda m, x: m.bind(x).raw_sum)
    x = jnp.asarray(pts[:5])
    assert not np.allclose(np.asarray(f(model, x)), np.asarray(f(other, x)))


def test_bad_families_are_refused():
    with pytest.raises(ValueError, match="cutoff"):
        rd.Gaussian(cutoff=-1.0)
    with pytest.raises(TypeError, match="AbstractWeightFamily"):
        rd.ReducedModel.from_points(_cloud(), num_nodes=10, weight=3)


# --- a family defined outside the package ------------------------------------------------


class Triweight(rd.AbstractWeightFamily):
    """``(1 - r^2)^3`` for ``r = |x - g_j| / h_j < 1``: compact, C2, no closed forms."""

    name = "triweight"

    def weight(self, offset, width):
        q = jnp.sum(offset**2, axis=-1) / width**2
        return jnp.maximum(1.0 - q, 0.0) ** 3

    def default_width(self, spacing):
        return 2.0 * np.asarray(spacing)

    def support_radius(self, width):
        return width

    def proposal_scale(self, width, k_support):
        return width / 3.0  # the weight's standard deviation per axis is h / 3


@functools.cache
def _triweight_bar():
    """A 24-node `Triweight` model of a cloud, a pose, and its ends (|x| > 1.6) as handles,
    the right end raised by 0.3: ``(points, model, pose, handle rows, targets)``."""
    pts = _cloud(300)
    model = rd.ReducedModel.from_points(pts, num_nodes=24, weight=Triweight(), seed=1)
    T = _transforms(model.num_nodes, seed=3, spread=0.1, shift=0.05)
    ends = np.flatnonzero(np.abs(pts[:, 0]) > 1.6)
    targets = pts[ends] + (pts[ends, :1] > 0) * [0.0, 0.0, 0.3]
    return pts, model, T, ends, targets


def _assert_gradient_is_the_central_difference(loss, x0, rng):
    g = np.asarray(jax.grad(loss)(x0))
    d = rng.normal(size=x0.shape)
    h = 1e-5
    fd = (float(loss(x0 + h * d)) - float(loss(x0 - h * d))) / (2 * h)
    assert abs(np.sum(g * d) - fd) <= 1e-5 * max(1.0, abs(fd)), (np.sum(g * d), fd)


@pytest.mark.slow
def test_a_family_defined_outside_the_package_binds_every_node_reaching_a_point():
    """K holds every node reaching a point: the binding equals the all-node formula."""
    pts, model, *_ = _triweight_bar()
    assert model.weight == "triweight"
    phi = _all_node_weights(model, pts)
    b = model.bind(pts)
    dense = np.zeros_like(phi)
    np.put_along_axis(dense, np.asarray(b.indices), np.asarray(b.weights), axis=1)
    np.testing.assert_allclose(dense, phi, rtol=0, atol=1e-14)


@pytest.mark.slow
def test_a_family_defined_outside_the_package_has_a_quadrature_energy():
    """Positive at a pose, zero at the identity (the default rule)."""
    _, model, T, _, _ = _triweight_bar()
    e = rd.energy(model, T, kind="generalized", method="quadrature")
    assert np.isfinite(float(e)) and float(e) > 0
    identity = rd.RigidTransforms.identity(model.num_nodes)
    assert float(rd.energy(model, identity, method="quadrature")) < 1e-20


@pytest.mark.slow
def test_a_family_defined_outside_the_package_has_no_closed_form_energy():
    _, model, T, _, _ = _triweight_bar()
    with pytest.raises(ValueError, match="method='quadrature' supports it"):
        rd.energy(model, T, kind="generalized", method="analytic")


@pytest.mark.slow
def test_a_family_defined_outside_the_package_solves_from_handles():
    pts, model, _, ends, targets = _triweight_bar()
    sol = rd.solve(model, pts[ends], targets, method="quadrature")
    assert bool(sol.converged)
    out = np.asarray(rd.deform(model, sol.transforms, pts))
    assert np.all(np.isfinite(out)) and float(sol.max_handle_error) < 0.05


@pytest.mark.slow
def test_gradients_through_an_outside_familys_deform_and_solve_are_central_differences():
    """Through deform w.r.t. translations, through the solve w.r.t. targets."""
    pts, model, T, ends, targets = _triweight_bar()

    def loss_deform(t):
        return jnp.sum(rd.deform(model, rd.RigidTransforms(T.quat_wxyz, t), pts) ** 2)

    def loss_solve(tg):
        s = rd.solve(model, pts[ends], tg, method="quadrature", rtol=1e-12, xtol=1e-12)
        return jnp.sum(rd.deform(model, s.transforms, pts[:50])[:, 2])

    rng = np.random.default_rng(5)
    _assert_gradient_is_the_central_difference(loss_deform, T.translation, rng)
    _assert_gradient_is_the_central_difference(loss_solve, jnp.asarray(targets), rng)


# --- continuity, C1 and partition of unity ------------------------------------------------


def _segment_ratio(model, seed=0, num=20000, length=1e-4):
    """max |D(a) - D(b)| / |a - b| over random short segments inside the cloud."""
    rng = np.random.default_rng(seed)
    a = _cloud(num, seed + 10) * 0.95
    u = rng.normal(size=a.shape)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    b = a + length * u
    T = _transforms(model.num_nodes, seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rd.SupportBudgetWarning)
        da = np.asarray(rd.deform(model, T, a))
        db = np.asarray(rd.deform(model, T, b))
    return float(np.max(np.linalg.norm(da - db, axis=1) / length))


@pytest.mark.parametrize("weight", ["gaussian", "wendland", "embedded"])
def test_the_blend_is_continuous_on_short_segments(weight):
    """A bounded ratio for every continuous family (the segments are those on which
    `test_the_old_binding_jumps_on_short_segments` jumps)."""
    model = rd.ReducedModel.from_points(_cloud(), num_nodes=60, weight=weight, seed=2)
    assert _segment_ratio(model) < 30.0


def test_the_old_binding_jumps_on_short_segments():
    """The old binding (the untapered Gaussian cut to its 8 nearest nodes) jumps on the
    segments where the continuous families do not: a jump of the blend (about 0.1 here) over
    a segment of 1e-4 gives a ratio near 1e3, and about a dozen of the 20000 segments
    straddle a place where the 8th and 9th nearest nodes swap."""
    old = rd.ReducedModel.from_points(_cloud(), num_nodes=60, weight=rd.Gaussian(cutoff=None),
                                      k_support=8, seed=2)
    assert _segment_ratio(old) > 200.0


@functools.cache
def _c1_case(family):
    """The jitted Jacobian of the normalised weights of a 40-node model, the points where
    it is checked, and the directions: 20 for the differences, then 200 for the segments,
    drawn in that order from one generator."""
    model = rd.ReducedModel.from_points(_cloud(), num_nodes=40, weight=family, seed=3)
    jac = jax.jit(jax.jacfwd(lambda x: _dense_weights(model, x)))
    rng = np.random.default_rng(4)
    d = [rng.normal(size=3) for _ in range(20)]
    u = [rng.normal(size=3) for _ in range(200)]
    return model, jac, _cloud(200, 7) * 0.95, d, [v / np.linalg.norm(v) for v in u]


@pytest.mark.parametrize("family", [rd.Gaussian(), rd.Wendland()])
def test_the_weights_jacobian_is_the_central_difference(family):
    model, jac, x, directions, _ = _c1_case(family)
    h = 1e-6
    for i, d in enumerate(directions):
        fd = (_dense_weights(model, jnp.asarray(x[i] + h * d))
              - _dense_weights(model, jnp.asarray(x[i] - h * d))) / (2 * h)
        np.testing.assert_allclose(np.asarray(jac(jnp.asarray(x[i])) @ d), np.asarray(fd),
                                   rtol=0, atol=1e-6)


@pytest.mark.parametrize("family", [rd.Gaussian(), rd.Wendland()])
def test_weights_are_c1(family):
    """The normalised weights' gradients change by O(|a - b|) along short segments (no
    jump of the derivative, where the untapered Gaussian's K-nearest cut jumps)."""
    _, jac, x, _, segments = _c1_case(family)
    length = 1e-6
    worst = 0.0
    for i, u in enumerate(segments):
        ja, jb = jac(jnp.asarray(x[i])), jac(jnp.asarray(x[i] + length * u))
        worst = max(worst, float(jnp.max(jnp.abs(ja - jb))) / length)
    # The second derivatives of phi are of order 1 / sigma^2 (sigma ~ 0.5 here).
    assert worst < 1e3, worst


def _tapered_profile():
    """w(r) of the Gaussian tapered from 0.5 of its cutoff 2 (width 1), along x."""
    fam = rd.Gaussian(cutoff=2.0, taper_start=0.5)
    return lambda r: fam.weight(jnp.stack([r, 0.0 * r, 0.0 * r], -1), jnp.asarray(1.0))


def test_the_gaussian_taper_is_c2_at_the_support_radius():
    """w, w' and w'' of the tapered Gaussian vanish at ``cutoff sigma`` from inside."""
    w = _tapered_profile()
    for f in (w, jax.grad(w), jax.grad(jax.grad(w))):
        assert abs(float(f(jnp.asarray(2.0 - 1e-9)))) < 1e-6
        assert float(f(jnp.asarray(2.0 + 1e-9))) == 0.0


def test_the_tapered_gaussian_is_the_gaussian_before_its_taper_starts():
    """Exactly the Gaussian inside ``taper_start cutoff sigma``."""
    r = jnp.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(np.asarray(jax.vmap(_tapered_profile())(r)),
                               np.exp(-np.asarray(r) ** 2 / 2), rtol=1e-15)


@pytest.mark.parametrize("family", [rd.Gaussian(), rd.Wendland(), Triweight()])
def test_the_binding_is_the_partition_of_unity_over_every_node(family):
    """phi from the binding equals the all-node normalised weights exactly (every node
    reaching a point is bound), at the model's points and at new points."""
    pts = _cloud()
    model = rd.ReducedModel.from_points(pts, num_nodes=50, weight=family, seed=1)
    x = _cloud(500, 9) * 0.9
    for p in (pts, x):
        b = model.bind(p)
        dense = np.zeros((len(p), model.num_nodes))
        np.put_along_axis(dense, np.asarray(b.indices), np.asarray(b.weights), axis=1)
        np.testing.assert_allclose(dense, _all_node_weights(model, p), rtol=0, atol=1e-14)
        np.testing.assert_allclose(dense.sum(1), 1.0, rtol=0, atol=1e-14)
        assert np.all(np.asarray(b.dropped) == 0)


# --- the binding's budget ----------------------------------------------------------------


def test_k_support_is_derived_exactly():
    """The derived K is the largest rank (nearest first) of a node with a positive weight,
    found here by brute force over all nodes."""
    pts = _cloud()
    model = rd.ReducedModel.from_points(pts, num_nodes=50, seed=1)
    g, s = np.asarray(model.nodes), np.asarray(model.sigma)
    d = np.linalg.norm(pts[:, None] - g[None], axis=-1)
    order = np.argsort(d, axis=1)
    reach = np.take_along_axis(d < model.family.support_radius(s)[None], order, axis=1)
    rank = np.max(np.where(reach, np.arange(1, len(g) + 1)[None], 0), axis=1)
    assert model.k_support == rank.max()
    np.testing.assert_array_equal(needed_support(model.family, g, s, pts), rank)


def test_a_budget_too_small_warns_at_build_and_cuts_there():
    pts = _cloud()
    with pytest.warns(rd.SupportBudgetWarning, match=r"k_support=4 is too small.*at least"):
        model = rd.ReducedModel.from_points(pts, num_nodes=50, k_support=4, seed=1)
    assert model.k_support == 4
    with pytest.warns(rd.SupportBudgetWarning, match="reached by more than k_support=4"):
        b = model.bind(pts)
    assert np.any(np.asarray(b.dropped) > 0)
    np.testing.assert_allclose(np.asarray(b.weights).sum(1), 1.0, atol=1e-14)


def test_new_points_beyond_the_budget_warn_outside_jit_and_are_a_value_inside():
    """K is derived from the model's points; a point that more nodes reach (here: the
    middle of a gap between two clusters) is reported, never silently cut."""
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.normal(size=(200, 3)) * 0.1 + [c, 0, 0] for c in (-0.4, 0.4)])
    model = rd.ReducedModel.from_points(pts, num_nodes=30, seed=0,
                                        weight=rd.Gaussian(cutoff=3.0))
    middle = np.zeros((1, 3))
    need = int(needed_support(model.family, model.nodes, model.sigma, middle)[0])
    assert need > model.k_support
    with pytest.warns(rd.SupportBudgetWarning, match=f"up to {need}"):
        model.bind(middle)
    traced = jax.jit(lambda x: model.bind(x).dropped)(jnp.asarray(middle))
    assert float(traced[0]) > 0
    inside = jax.jit(lambda x: model.bind(x).dropped)(jnp.asarray(pts[:10]))
    assert np.all(np.asarray(inside) == 0)


# --- the energy of the tapered Gaussian ---------------------------------------------------


@pytest.mark.slow
def test_tapered_gaussian_closed_forms_are_of_the_untapered_weights():
    """``method="analytic"`` integrates the untapered Gaussians (exactly the energy of
    ``Gaussian(cutoff=None)``), ``method="quadrature"`` the tapered weights the blend uses,
    here by an independent rule: the midpoint rule on a regular grid (`PointSet`; the
    binding holds every node that reaches a point, so it is the full sum), which converges
    like h^2 for these C2 weights. Measured on an ellipsoid (80 nodes): the tapered energy
    is about half the closed form (analytic / tapered - 1 = 1.07), because pairs of the
    energy graph whose tapered supports barely overlap lose most of their weight (on the
    bunny, 300 nodes, the two differ by 0.25%). Tolerance: the grid's error, estimated
    by two spacings, twice, plus 0.01 for the rounding of the recorded figure."""
    import trimesh

    pts = np.asarray(trimesh.creation.icosphere(subdivisions=3).vertices) * [2.0, 1.0, 1.0]
    tapered = rd.ReducedModel.from_points(pts, num_nodes=80, seed=1)
    plain = rd.ReducedModel(tapered.nodes, tapered.sigma, tapered._pairs,
                            rd.Gaussian(cutoff=None), tapered.k_support,
                            tapered.k_neighbors, tapered.num_components)
    T = _transforms(tapered.num_nodes, seed=3)
    analytic = float(rd.energy(tapered, T, method="analytic"))
    assert analytic == pytest.approx(float(rd.energy(plain, T, method="analytic")), rel=1e-14)
    assert analytic == pytest.approx(
        float(rd.energy(plain, T, method="quadrature", quadrature=rd.GaussHermite(3))),
        rel=1e-10)
    r = float(np.max(np.asarray(tapered.family.support_radius(tapered.sigma))))
    lo, hi = pts.min(0) - r, pts.max(0) + r

    def on_grid(h):
        axes = [np.arange(a + h / 2, b, h) for a, b in zip(lo, hi)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        rule = rd.PointSet(grid, np.full(len(grid), h**3))
        return float(rd.energy(tapered, T, method="quadrature", quadrature=rule))

    coarse, fine = on_grid(0.12), on_grid(0.09)
    error = abs(coarse - fine) / fine
    assert error < 0.01
    assert abs((analytic / fine - 1) - 1.07) < 2 * error + 0.01, (analytic / fine - 1, error)
