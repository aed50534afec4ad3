"""Quadrature rules: exactness where the rule is exact, Monte Carlo's N^-1/2 rate, point sets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate

import reddeform_jax as rd
from reddeform_jax._energy.abstract import ClosedForm
from reddeform_jax._weights.box import cube_density
from reddeform_jax._weights.density import moments_from_samples, safe_cholesky
from reddeform_jax._weights.families import bind
from reddeform_jax._weights.wendland import wendland_node_density


def _model(weight, n=10, seed=0, k_support=8):
    """The Gaussian is the untapered one, for which the closed forms and GaussHermite are
    exact (the tapered default against quadrature: test_families); Wendland's K is derived
    (a budget would cut its ball supports)."""
    pts = np.random.default_rng(seed).uniform(-1, 1, size=(200, 3)) * [2.0, 1.0, 1.0]
    if weight == "gaussian":
        weight = rd.Gaussian(cutoff=None)
    if weight == "wendland":
        k_support = None
    return rd.ReducedModel.from_points(
        pts, num_nodes=n, weight=weight, k_neighbors=4, k_support=k_support
    )


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300)


@pytest.mark.parametrize("order", [2, 5])
def test_gauss_hermite_exact_for_gaussian(order):
    model = _model("gaussian")
    rule = rd.GaussHermite(order)
    j, k = model.pairs[:, 0], model.pairs[:, 1]
    for got, want in [
        (rule.node_density(model), ClosedForm.node_density(model)),
        (rule.product_density(model, j, k), ClosedForm.product_density(model, j, k)),
    ]:
        for f in ("mass", "mean", "cov"):
            assert _rel(getattr(got, f), getattr(want, f)) < 1e-10, f


def test_box_rule_exact_for_cells():
    model = _model("cells", n=12)
    got = rd.BoxRule(2).node_density(model)
    want = cube_density(model.nodes, model.sigma)
    for f in ("mass", "mean", "cov"):
        assert _rel(getattr(got, f), getattr(want, f)) < 1e-12


def test_wendland_closed_form_against_radial_integral():
    h = 0.7
    w = lambda r: (1 - r) ** 4 * (4 * r + 1)
    mass = 4 * np.pi * h**3 * scipy.integrate.quad(lambda r: w(r) * r**2, 0, 1)[0]
    var = 4 * np.pi * h**5 * scipy.integrate.quad(lambda r: w(r) * r**4, 0, 1)[0] / 3 / mass
    d = wendland_node_density(jnp.zeros((1, 3)), jnp.array([h]))
    assert abs(float(d.mass[0]) - mass) < 1e-12 * mass
    np.testing.assert_allclose(np.asarray(d.cov[0]), var * np.eye(3), rtol=1e-12, atol=1e-15)


@pytest.mark.slow
def test_monte_carlo_error_shrinks_like_inverse_sqrt_n():
    """RMS error over 8 seeds at N = 100 .. 6400: the fitted log-log slope is -1/2 +- 0.2."""
    model = _model("gaussian", n=8)
    rng = np.random.default_rng(1)
    phi = jnp.asarray(0.3 * rng.normal(size=(model.num_nodes, 3)))
    T = rd.RigidTransforms(
        jax.vmap(lambda p: rd._geometry.rigid.jaxlie.SO3.exp(p).wxyz)(phi),
        jnp.asarray(0.2 * rng.normal(size=(model.num_nodes, 3))),
    )
    exact = float(rd.energy(model, T, kind="generalized", pair_weight="uniform"))
    sizes = np.array([100, 400, 1600, 6400])
    rms = []
    for n in sizes:
        errs = []
        for seed in range(8):  # eager (no jit): one compile per static seed would be slower
            m = rd.energy_moments(
                model, "generalized", "quadrature", "uniform", rd.MonteCarlo(int(n), seed)
            )
            errs.append(float(jnp.sum(rd.pair_residuals(m, model.nodes, T) ** 2)) - exact)
        rms.append(np.sqrt(np.mean(np.square(errs))) / exact)
    slope = np.polyfit(np.log(sizes), np.log(rms), 1)[0]
    assert -0.7 < slope < -0.3, (slope, rms)
    assert rms[-1] < 0.05


@pytest.mark.parametrize("weight", ["gaussian", "wendland"])
def test_monte_carlo_converges_for_every_integrable_family(weight):
    """Monte Carlo node masses against the closed forms (tolerance 5% at N = 20000)."""
    model = _model(weight, n=12, k_support=4)
    mc = rd.MonteCarlo(20000, 0).node_density(model)
    assert _rel(mc.mass, ClosedForm.node_density(model).mass) < 0.05


def test_embedded_needs_a_point_set():
    model = _model("embedded", n=12, k_support=4)
    T = rd.RigidTransforms.identity(model.num_nodes)
    with pytest.raises(ValueError, match="PointSet"):
        rd.energy(model, T, kind="generalized", method="quadrature")
    with pytest.raises(ValueError, match="PointSet"):
        rd.energy(model, T, kind="generalized", method="quadrature", quadrature=rd.MonteCarlo())


def test_point_set_matches_direct_sum():
    """PointSet moments reproduce the direct weighted sums over the model's K-sparse weights."""
    model = _model("gaussian", n=10)
    rng = np.random.default_rng(2)
    x = rng.uniform(-1, 1, size=(300, 3)) * [2.0, 1.0, 1.0]
    vol = rng.uniform(0.5, 1.5, size=300)
    rule = rd.PointSet(x, vol)
    b = bind(model.family, model.nodes, model.sigma, jnp.asarray(x), model.k_support)
    idx, w = np.asarray(b.indices), np.asarray(b.weights * b.raw_sum[:, None])
    j, k = model.pairs[:, 0], model.pairs[:, 1]
    got = rule.product_density(model, j, k)
    for t in range(len(j)):
        m, s1 = 0.0, np.zeros(3)
        for i in range(len(x)):
            row = list(idx[i])
            if j[t] in row and k[t] in row:
                c = vol[i] * w[i, row.index(j[t])] * w[i, row.index(k[t])]
                m += c
                s1 += c * x[i]
        assert abs(float(got.mass[t]) - m) <= 1e-12 * max(m, 1.0)
        if m > 0:
            np.testing.assert_allclose(np.asarray(got.mean[t]), s1 / m, rtol=1e-10, atol=1e-12)
    node = rule.node_density(model)
    for q in range(model.num_nodes):
        m = sum(vol[i] * w[i, list(idx[i]).index(q)] for i in range(len(x)) if q in idx[i])
        assert abs(float(node.mass[q]) - m) <= 1e-12 * max(m, 1.0)


@pytest.mark.slow
def test_safe_cholesky_point_mass_and_singular():
    # One point: zero covariance, zero factor, finite gradient.
    pts = jnp.array([[[0.3, 0.1, -0.2]]])
    d = moments_from_samples(pts, jnp.ones((1, 1)))
    assert np.all(np.asarray(d.chol) == 0)
    g = jax.grad(lambda p: jnp.sum(moments_from_samples(p, jnp.ones((1, 1))).chol))(pts)
    assert np.all(np.isfinite(np.asarray(g)))
    # Planar samples: singular covariance, finite factor and gradient.
    planar = jnp.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]])
    f = lambda p: jnp.sum(safe_cholesky(moments_from_samples(p, jnp.ones((1, 4))).cov) ** 2)
    assert np.isfinite(float(f(planar)))
    assert np.all(np.isfinite(np.asarray(jax.grad(f)(planar))))


def test_rules_refuse_families_they_cannot_integrate():
    with pytest.raises(ValueError, match="BoxRule"):
        rd.energy(
            _model("gaussian"),
            rd.RigidTransforms.identity(10),
            method="quadrature",
            quadrature=rd.BoxRule(2),
        )
    cells = _model("cells", n=12)
    with pytest.raises(ValueError, match="BoxRule, MonteCarlo or PointSet"):
        rd.energy(
            cells,
            rd.RigidTransforms.identity(cells.num_nodes),
            kind="botsch",
            method="quadrature",
            quadrature=rd.GaussHermite(3),
        )
    with pytest.raises(ValueError):
        rd.GaussHermite(0)
    with pytest.raises(ValueError):
        rd.PointSet(np.zeros((4, 3)), -np.ones(4))


def _sphere():
    import trimesh

    return trimesh.creation.icosphere(subdivisions=2)


def test_a_mesh_surface_rule_weights_each_vertex_by_its_share_of_the_area():
    """Against trimesh's vertex-face incidence: a third of each triangle's area per vertex,
    over the whole area."""
    mesh = _sphere()
    rule = rd.PointSet.from_mesh(mesh.vertices, mesh.faces)
    share = (mesh.faces_sparse @ mesh.area_faces) / 3.0 / mesh.area
    np.testing.assert_allclose(np.asarray(rule.weights), share, rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(rule.points), mesh.vertices)


def test_a_mesh_surface_rule_integrates_linear_functions_exactly():
    """A triangle's integral of a linear function is its area times the mean of the three
    vertex values, so the rule's mean of ``x`` is the surface's area centroid (computed
    from the triangles' centroids) to rounding."""
    mesh = _sphere()
    mesh.vertices[:, 0] *= 2.0  # an ellipsoid, so that the centroid is not trivially 0
    mesh.vertices += [0.3, -0.2, 1.0]
    rule = rd.PointSet.from_mesh(mesh.vertices, mesh.faces)
    centroid = (mesh.area_faces @ mesh.triangles_center) / mesh.area
    np.testing.assert_allclose(np.asarray(rule.weights) @ np.asarray(rule.points), centroid,
                               rtol=1e-12)  # fmt: skip


def test_a_mesh_surface_rule_without_area_is_uniform_and_skips_unused_vertices():
    pts = np.random.default_rng(0).normal(size=(7, 3))
    np.testing.assert_allclose(np.asarray(rd.PointSet.from_mesh(pts).weights), 1 / 7)
    np.testing.assert_allclose(
        np.asarray(rd.PointSet.from_mesh(pts, np.array([[0, 1, 1]])).weights), 1 / 7
    )  # every triangle degenerate
    w = np.asarray(rd.PointSet.from_mesh(pts, np.array([[0, 1, 2]])).weights)
    np.testing.assert_allclose(w, [1 / 3] * 3 + [0] * 4)
    with pytest.raises(ValueError, match="out of range"):
        rd.PointSet.from_mesh(pts, np.array([[0, 1, 7]]))
    with pytest.raises(ValueError, match="shape"):
        rd.PointSet.from_mesh(pts[:, :2])
