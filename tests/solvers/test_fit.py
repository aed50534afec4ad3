"""`rd.fit`: a bar bent by a solve, sampled as a scan, fitted back; bad input; gradients
of the fit against central finite differences of the whole fit; the fit under jit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_pose

import reddeform_jax as rd
from benchmarks._common import bent_bar_scan, with_noise_and_outliers
from reddeform_jax._solvers.fit import CONVERGED, RESULT_NAMES


@pytest.fixture(scope="module")
def bar():
    """A 4 x 1 x 1 bar on 24 nodes, its vertices bent by a solve (the truth: the model can
    reach it exactly), and a scan of the bent surface with its face normals."""
    return bent_bar_scan(3, 24, 2000)


def _error(result, truth):
    return float(np.mean(np.linalg.norm(np.asarray(result.points) - truth, axis=1)))


@pytest.mark.slow
def test_fit_recovers_a_bend(bar):
    model, pts, truth, scan, normals = bar
    result = rd.fit(model, pts, scan, target_normals=normals)
    assert RESULT_NAMES[int(result.result)] == "converged"
    assert bool(result.converged)
    assert result.points.shape == pts.shape
    assert _error(result, truth) < 0.1 * float(np.mean(np.linalg.norm(pts - truth, axis=1)))
    k = int(result.num_iterations)
    report = {name: np.asarray(v) for name, v in result.report.items()}
    assert np.all(np.isfinite(report["distance"][:k])) and np.all(np.isnan(report["distance"][k:]))
    assert report["distance"][k - 1] < report["distance"][0]


@pytest.mark.slow
def test_a_round_of_one_step_moves_the_nodes(bar):
    """`steps_per_round` counts the steps taken: one step a round still fits (optimistix's
    first step only evaluates the start, so a loop of one step would not move)."""
    model, pts, truth, scan, normals = bar
    result = rd.fit(model, pts, scan, target_normals=normals, steps_per_round=1,
                    max_iterations=3)  # fmt: skip
    report = {name: np.asarray(v) for name, v in result.report.items()}
    np.testing.assert_array_equal(report["steps"][:3], 1.0)
    assert np.all(report["moved"][:3] > 0)
    assert _error(result, truth) < 0.5 * float(np.mean(np.linalg.norm(pts - truth, axis=1)))


@pytest.mark.slow
@pytest.mark.parametrize("data", ["point_to_point", "symmetric"])
def test_other_data_terms_recover_the_bend(bar, data):
    model, pts, truth, scan, normals = bar
    result = rd.fit(model, pts, scan, target_normals=normals, data=data)
    # Point-to-point pulls the vertices onto the samples' jitter (no sliding): looser. On
    # the tapered default model it leaves 0.32x of the unfitted error (0.2x was met on the
    # untapered one); point-to-plane and symmetric stay far below.
    bound = 0.4 if data == "point_to_point" else 0.2
    assert _error(result, truth) < bound * float(np.mean(np.linalg.norm(pts - truth, axis=1)))


@pytest.mark.slow
def test_a_robust_kernel_is_not_pulled_by_outliers(bar):
    """Outliers in a slab just above the bar (10% of the scan): least squares is pulled
    up, Welsch is not."""
    model, pts, truth, scan, normals = bar
    rng = np.random.default_rng(0)
    top = truth[:, 1].max()
    out = np.column_stack([rng.uniform(-2.0, 2.0, 200), top + rng.uniform(0.05, 0.15, 200),
                           rng.uniform(-0.5, 0.5, 200)])  # fmt: skip
    nrm = rng.normal(size=out.shape)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    tp, tn = np.concatenate([scan, out]), np.concatenate([normals, nrm])
    plain = rd.fit(model, pts, tp, target_normals=tn, max_angle=None)
    robust = rd.fit(model, pts, tp, target_normals=tn, max_angle=None, robust="welsch",
                    robust_scale=0.05)  # the scan is noise-free: no MAD to adapt to
    assert _error(robust, truth) < _error(plain, truth)


@pytest.mark.slow
def test_the_distance_gate_drops_outliers_that_point_to_plane_residuals_keep(bar):
    """A scan of the top and front faces only, with 10% outliers in the padded box: the
    source points it does not show pair with outliers whose planes pass near them. The
    adaptive gate drops most of those pairs."""
    model, pts, truth, scan, normals = bar
    keep = normals @ np.array([0.0, 1.0, 1.0]) > 0.1
    scan, normals = scan[keep], normals[keep]
    rng = np.random.default_rng(0)
    lo, hi = truth.min(0) - 0.1 * np.ptp(truth, 0), truth.max(0) + 0.1 * np.ptp(truth, 0)
    out = rng.uniform(lo, hi, (len(scan) // 10, 3))
    nrm = rng.normal(size=out.shape)
    tp = np.concatenate([scan, out])
    tn = np.concatenate([normals, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)])
    fits = {gate: rd.fit(model, pts, tp, target_normals=tn, robust="welsch", distance_gate=gate)
            for gate in (None, 3.0)}  # fmt: skip
    to_outliers = {g: int(np.sum(np.asarray(f.valid) & (np.asarray(f.partners) >= len(scan))))
                   for g, f in fits.items()}  # fmt: skip
    assert to_outliers[3.0] <= 0.5 * to_outliers[None]
    assert _error(fits[3.0], truth) < float(np.mean(np.linalg.norm(pts - truth, axis=1)))


@pytest.mark.slow
def test_landmarks_take_a_fit_whose_scan_is_far_off(bar):
    """The bar moved by more than half its width."""
    model, pts, truth, scan, normals = bar
    rows = np.arange(0, len(pts), 25)
    shift = np.array([0.0, 0.0, 0.6])
    far = rd.fit(model, pts, scan + shift, target_normals=normals,
                 landmarks=(rows, truth[rows] + shift))  # fmt: skip
    assert _error(far, truth + shift) < 0.05


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"target_points": np.zeros((0, 3))}, "empty"),
        ({"target_points": np.full((4, 3), np.nan)}, "NaN"),
        ({"source_points": np.zeros((5, 2))}, "shape"),
        ({"target_normals": np.ones((3, 3))}, "target_normals"),
        ({"landmarks": (np.array([0, 10**6]), np.zeros((2, 3)))}, "out of range"),
        ({"landmarks": (np.array([0, 1]), np.zeros((3, 3)))}, "landmark"),
        ({"data": "plane"}, "data"),
        ({"robust": "cauchy"}, "robust"),
        ({"energy_weight": -1.0}, "energy_weight"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"distance_gate": 0.5}, "distance_gate"),
    ],
)
def test_bad_input_raises_value_error(bar, kwargs, message):
    model, pts, _, scan, normals = bar
    args = {"source_points": pts, "target_points": scan, "target_normals": normals}
    if "target_points" in kwargs and "target_normals" not in kwargs:
        args["target_normals"] = None
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        rd.fit(model, args.pop("source_points"), args.pop("target_points"), **args)


@pytest.mark.slow
def test_gradients_match_central_differences(bar):
    """d/d(targets, normals, landmark targets, node widths) of a linear functional of the
    fitted points: the implicit gradient against central differences of the whole fit
    (the correspondences do not change under these small perturbations)."""
    model, pts, _, scan, normals = bar
    rows = np.array([0, 7, 40, 200])
    rng = np.random.default_rng(1)
    weights = jnp.asarray(rng.normal(size=pts.shape))
    lm_goal = jnp.asarray(pts[rows] + [0.0, 0.1, 0.0])
    kw = {"max_angle": None, "max_distance": 10.0}

    def loss(tp, tn, lm, sigma):
        m = eqx_replace(model, sigma)
        r = rd.fit(m, pts, tp, target_normals=tn, landmarks=(rows, lm), **kw)
        return jnp.sum(weights * r.points)

    args = (jnp.asarray(scan), jnp.asarray(normals), lm_goal, model.sigma)
    grads = jax.grad(loss, argnums=(0, 1, 2, 3))(*args)
    eps = 1e-5
    for i, g in enumerate(grads):
        d = jnp.asarray(rng.normal(size=args[i].shape))
        up = [a + eps * d if j == i else a for j, a in enumerate(args)]
        dn = [a - eps * d if j == i else a for j, a in enumerate(args)]
        fd = (float(loss(*up)) - float(loss(*dn))) / (2 * eps)
        np.testing.assert_allclose(float(jnp.sum(g * d)), fd, rtol=1e-3, atol=1e-6)


@pytest.fixture(scope="module")
def noisy_bar():
    """A smaller bent bar (16 nodes, 600 scan points) whose scan has noise along its
    normals (0.01) and every 20th point 0.1 off the surface: residuals on every side of
    a kernel's scale of 0.03."""
    model, pts, _, scan, normals = bent_bar_scan(2, 16, 600)
    return model, pts, with_noise_and_outliers(scan, normals), normals


@pytest.mark.slow
@pytest.mark.parametrize("kernel", ["huber", "welsch"])
def test_robust_gradients_match_central_differences(noisy_bar, kernel):
    """With a robust kernel at a given scale the fit's answer is a stationary point of the
    robust objective, and its gradient (rho'' in the Hessian and the cross term) matches
    central differences of the whole fit; differentiating the last reweighted problem
    with its weights held as data was off by 3-340% here."""
    model, pts, scan, normals = noisy_bar
    rng = np.random.default_rng(1)
    weights = jnp.asarray(rng.normal(size=pts.shape))
    kw = {"max_angle": None, "max_distance": 10.0, "robust": kernel, "robust_scale": 0.03}

    def fitted(tp, tn, sigma):
        return rd.fit(eqx_replace(model, sigma), pts, tp, target_normals=tn, **kw)

    args = (jnp.asarray(scan), jnp.asarray(normals), model.sigma)
    result = fitted(*args)
    # Huber's rounds keep trading a few pairs here (out of rounds): the last stage, at the
    # last pairs, is what is differentiated either way.
    assert RESULT_NAMES[int(result.result)] in ("converged", "max_iterations")
    assert 0.02 < float(jnp.mean(result.weights < 0.5)) < 0.2  # the kernel matters here
    grads = jax.grad(lambda *a: jnp.sum(weights * fitted(*a).points), argnums=(0, 1, 2))(*args)
    eps = 1e-5
    for i, g in enumerate(grads):
        d = jnp.asarray(rng.normal(size=args[i].shape))
        up, dn = (fitted(*[a + s * eps * d if j == i else a for j, a in enumerate(args)])
                  for s in (1, -1))  # fmt: skip
        np.testing.assert_array_equal(np.asarray(up.partners), np.asarray(dn.partners))
        fd = float(jnp.sum(weights * (up.points - dn.points))) / (2 * eps)
        np.testing.assert_allclose(float(jnp.sum(g * d)), fd, rtol=1e-4)


def eqx_replace(model, sigma):
    import equinox as eqx

    return eqx.tree_at(lambda m: m.sigma, model, sigma)


def test_concrete_sources_bind_to_only_the_slots_they_fill(bar):
    """A concrete fit binds its sources to as many slots as some source has nodes of
    positive weight, the budget column after them: the same blend as the full binding."""
    from reddeform_jax._model.deform import blend
    from reddeform_jax._solvers.fit import _support_indices
    from reddeform_jax._weights.families import bind

    model, pts, _, _, _ = bar
    indices, slots, _ = _support_indices(model, pts)
    full = bind(model.family, model.nodes, model.sigma, pts, model.k_support)
    assert slots < full.indices.shape[1] and indices.shape[1] == slots + 1
    assert slots == int((np.asarray(full.weights) > 0).sum(axis=1).max())
    cut = bind(model.family, model.nodes, model.sigma, pts, slots, indices)
    t = random_pose(model.num_nodes, 0.3, np.random.default_rng(0))
    np.testing.assert_allclose(np.asarray(blend(model.nodes, t, pts, cut)),
                               np.asarray(blend(model.nodes, t, pts, full)), atol=1e-13)
    np.testing.assert_array_equal(np.asarray(cut.dropped), np.asarray(full.dropped))


@pytest.mark.slow
def test_fit_under_jit_matches_eager(bar):
    model, pts, _, scan, normals = bar
    eager = rd.fit(model, pts, scan, target_normals=normals)
    jitted = jax.jit(lambda tp, tn: rd.fit(model, pts, tp, target_normals=tn))(scan, normals)
    np.testing.assert_allclose(np.asarray(jitted.points), np.asarray(eager.points), atol=1e-8)
    assert int(jitted.result) == CONVERGED


def _bar_files(tmp_path, bar):
    model, pts, truth, scan, normals = bar
    import trimesh as tm

    mesh = tm.creation.box(extents=[4.0, 1.0, 1.0]).subdivide().subdivide().subdivide()
    source = tmp_path / "bar.obj"
    mesh.export(source)
    target = tmp_path / "scan.xyz"
    np.savetxt(target, np.hstack([scan, normals]))
    return source, target


def test_cli_fit_bad_input_exits_2_and_writes_nothing(tmp_path, bar, capsys):
    from reddeform_jax import cli

    source, target = _bar_files(tmp_path, bar)
    out = tmp_path / "fitted.obj"
    assert cli.main(["fit", str(source), str(tmp_path / "none.xyz"), "--out", str(out)]) == 2
    marks = tmp_path / "marks.json"
    marks.write_text('{"handles": [{"vertices": [100000], "targets": [[0, 0, 0]]}]}')
    assert cli.main(["fit", str(source), str(target), "--out", str(out),
                     "--landmarks", str(marks)]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("reddeform: error:") for line in err)
    assert not out.exists()


@pytest.mark.slow
def test_cli_fit_writes_the_fitted_mesh_and_picture(tmp_path, bar, capsys):
    from reddeform_jax import cli

    source, target = _bar_files(tmp_path, bar)
    out, png = tmp_path / "fitted.obj", tmp_path / "fit.png"
    code = cli.main(["fit", str(source), str(target), "--out", str(out), "--png", str(png),
                     "--nodes", "24", "--no-cache"])  # fmt: skip
    assert code == 0
    assert out.stat().st_size > 0 and png.read_bytes()[:4] == b"\x89PNG"
    assert "round 1:" in capsys.readouterr().out


@pytest.mark.slow
def test_a_warm_fit_and_a_new_progress_callable_compile_nothing(bar):
    """A second fit of the same shapes compiles nothing; called directly, a fit reports
    through a channel compiled in, not the callable: a fresh ``lambda`` per call compiles
    nothing new, and each call's reports reach its own callable only."""
    from benchmarks._common import CompileCounter

    model, pts, _, scan, normals = bar
    kw = {"target_normals": normals, "max_iterations": 3}
    rd.fit(model, pts, scan, **kw)
    with CompileCounter() as compiled:
        rd.fit(model, pts, scan, **kw)
    assert compiled.count == 0
    first, second = [], []
    rd.fit(model, pts, scan, progress=lambda *a: first.append(a), **kw)
    with CompileCounter() as compiled:
        result = rd.fit(model, pts, scan, progress=lambda *a: second.append(a), **kw)
    assert compiled.count == 0
    assert len(second) == len(first) == int(result.num_iterations)
    assert [k for k, _ in second] == list(range(len(second)))
    assert set(second[0][1]) == set(result.report)
    with pytest.raises(TypeError, match="progress"):
        rd.fit(model, pts, scan, progress=3, **kw)


@pytest.mark.parametrize("projected", [True, False], ids=["plane", "point"])
@pytest.mark.slow
def test_robust_hessian_is_the_autodiff_hessian(projected):
    """The robust objective's Hessian as the fit forms it (the reweighted problem's exact
    Hessian and the ``rho'' - w`` correction along each pair's direction) against
    autodiff's Hessian of the objective under the exponential update, at a pose whose
    residuals straddle Welsch's inflection; there it is indefinite, and PCG says so."""
    from helpers import scattered_handles

    from reddeform_jax._linear.cg import pcg
    from reddeform_jax._solvers.fit import _robust_hessian, _robust_objective
    from reddeform_jax._solvers.problem import Problem, chart
    from reddeform_jax._terms.pairs import PairTerm
    from reddeform_jax._terms.points import PointTerm

    model, sources, targets, binding, pose = scattered_handles(6, 40, spread=0.3)
    rng = np.random.default_rng(2)
    kept = jnp.asarray(rng.uniform(size=40) > 0.1, jnp.float64)
    projector = None
    if projected:
        n = rng.normal(size=(40, 3))
        projector = jnp.asarray(n / np.linalg.norm(n, axis=1, keepdims=True))[:, None, :]
    data = PointTerm(sources, targets, binding, jnp.asarray(50.0), None, kept, projector)
    unit = Problem.of_terms(model.nodes, (PairTerm(rd.energy_moments(model)), data), 0,
                            model.sigma)  # fmt: skip
    t = unit.to_local(pose)
    e = unit.terms[1].residuals(unit.nodes, t)
    sizes = np.linalg.norm(np.asarray(e), axis=1)[np.asarray(kept) > 0] / np.sqrt(50.0)
    scale = float(np.median(sizes))  # half the pairs beyond the scale: rho'' < 0 there
    num = 6 * model.num_nodes
    f = lambda y: _robust_objective(unit, "welsch", scale, chart(t, y.reshape(-1, 6)))
    hess = np.asarray(jax.jit(jax.hessian(f))(jnp.zeros(num)))

    @jax.jit
    def columns(eye):
        hvp, _, _, _ = _robust_hessian(unit, "welsch", scale, t)
        return jax.vmap(hvp)(eye.reshape(num, -1, 6)).reshape(num, num)

    columns = columns(jnp.eye(num))
    np.testing.assert_allclose(np.asarray(columns), hess, atol=1e-9 * np.abs(hess).max())
    assert np.linalg.eigvalsh(hess).min() < 0
    b = jnp.asarray(rng.normal(size=(model.num_nodes, 6)))

    @jax.jit
    def indefinite(b):
        hvp, precondition, _, _ = _robust_hessian(unit, "welsch", scale, t)
        return pcg(hvp, b, precondition, rtol=1e-12, max_steps=20 * num).indefinite

    assert bool(indefinite(b))
