"""Robust kernels for IRLS: the closed-form weights against autodiff, their limits, the
scale schedule, and IRLS reaching the kernel's minimiser."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from reddeform_jax._terms.robust import (
    KERNELS,
    GemanMcClure,
    GeometricSchedule,
    Huber,
    Quadratic,
    Tukey,
    Welsch,
    mad_scale,
    robust_kernel,
)

ROBUST = [Huber, Welsch, GemanMcClure, Tukey]
ALL = [Quadratic, *ROBUST]


def _residuals():
    r = np.concatenate([np.linspace(-5.0, 5.0, 41), [1e-3, -2e-3, 0.7, 1.3, 2.99, 3.01]])
    return r[r != 0]


@pytest.mark.parametrize("kernel", ALL, ids=lambda k: k.__name__)
@pytest.mark.parametrize("scale", [0.3, 1.0, 3.0])
def test_weight_is_derivative_over_residual(kernel, scale):
    k = kernel(scale)
    r = _residuals()
    drho = jax.vmap(jax.grad(k.rho))(jnp.asarray(r))
    np.testing.assert_allclose(np.asarray(k.weight(r)), np.asarray(drho) / r, rtol=1e-12,
                               atol=1e-14)


def _away_from_the_kinks(scale):
    r = _residuals()
    return r[np.abs(np.abs(r) - scale) > 1e-6]  # Huber's and Tukey's kinks


@pytest.mark.parametrize("kernel", ALL, ids=lambda k: k.__name__)
@pytest.mark.parametrize("scale", [0.3, 3.0])
def test_second_derivative_against_autodiff(kernel, scale):
    """``rho''`` in closed form against autodiff's (and 1 at 0)."""
    k = kernel(scale)
    r = _away_from_the_kinks(scale)
    d2 = jax.vmap(jax.grad(jax.grad(k.rho)))(jnp.asarray(r))
    np.testing.assert_allclose(np.asarray(k.second(r)), np.asarray(d2), rtol=1e-10, atol=1e-12)
    assert float(k.second(0.0)) == 1.0


@pytest.mark.parametrize("kernel", ALL, ids=lambda k: k.__name__)
@pytest.mark.parametrize("scale", [0.3, 3.0])
def test_second_derivative_is_negative_somewhere_for_the_bounded_kernels_alone(kernel, scale):
    """The sign the fit's Hessian check relies on: negative somewhere for the bounded
    kernels, never for Huber (or least squares)."""
    negative = bool(np.any(np.asarray(kernel(scale).second(_away_from_the_kinks(scale))) < 0))
    assert negative == (kernel in (Welsch, GemanMcClure, Tukey))


@pytest.mark.parametrize("kernel", ALL, ids=lambda k: k.__name__)
def test_limits_at_zero(kernel):
    k = kernel(0.5)
    assert float(k.weight(0.0)) == 1.0
    np.testing.assert_allclose(float(k.weight(1e-9)), 1.0, rtol=1e-12)
    # rho(r) = r^2 / 2 + O(r^4): value, slope and curvature at 0
    assert float(k.rho(0.0)) == 0.0
    assert float(jax.grad(k.rho)(0.0)) == 0.0
    np.testing.assert_allclose(float(jax.grad(jax.grad(k.rho))(0.0)), 1.0, rtol=1e-12)
    np.testing.assert_allclose(float(k.rho(1e-4)), 0.5e-8, rtol=1e-6)


@pytest.mark.parametrize("kernel", ALL, ids=lambda k: k.__name__)
def test_rho_is_even(kernel):
    r = _residuals()
    np.testing.assert_array_equal(np.asarray(kernel(1.3).rho(r)), np.asarray(kernel(1.3).rho(-r)))


@pytest.mark.parametrize("kernel", ALL, ids=lambda k: k.__name__)
def test_weights_lie_between_zero_and_one(kernel):
    w = np.asarray(kernel(1.3).weight(_residuals()))
    assert np.all((w >= 0) & (w <= 1))


@pytest.mark.parametrize("kernel", ROBUST, ids=lambda k: k.__name__)
def test_large_scale_is_least_squares(kernel):
    r = _residuals()
    k = kernel(1e4)
    np.testing.assert_allclose(np.asarray(k.weight(r)), 1.0, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(k.rho(r)), 0.5 * r**2, rtol=1e-6)


def test_closed_forms_at_chosen_points():
    c = 2.0
    np.testing.assert_allclose(float(Huber(c).rho(5.0)), c * 5 - c**2 / 2)
    np.testing.assert_allclose(float(Huber(c).weight(-5.0)), c / 5)
    np.testing.assert_allclose(float(Welsch(c).weight(c)), np.exp(-1.0))
    np.testing.assert_allclose(float(GemanMcClure(c).weight(c)), 0.25)
    np.testing.assert_allclose(float(Tukey(c).rho(3.0)), c**2 / 6)
    assert float(Tukey(c).weight(2.5)) == 0.0
    np.testing.assert_allclose(float(Tukey(c).weight(1.0)), (1 - 0.25) ** 2)


def test_huber_and_tukey_are_continuous_where_their_pieces_meet():
    """Huber with its slope too."""
    c = 2.0
    for kernel in (Huber(c), Tukey(c)):
        lo, hi = kernel.rho(c - 1e-9), kernel.rho(c + 1e-9)
        np.testing.assert_allclose(float(lo), float(hi), rtol=1e-8)
    np.testing.assert_allclose(float(jax.grad(Huber(c).rho)(c + 1e-9)), c, rtol=1e-8)


@pytest.mark.parametrize("kernel", ROBUST, ids=lambda k: k.__name__)
def test_traced_scale_under_jit(kernel):
    r = jnp.asarray(_residuals())

    @jax.jit
    def weights(scale, r):
        return kernel(scale).weight(r), kernel(1.0).with_scale(scale).rho(r)

    w, rho = weights(0.7, r)
    np.testing.assert_allclose(np.asarray(w), np.asarray(kernel(0.7).weight(r)), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(rho), np.asarray(kernel(0.7).rho(r)), rtol=1e-13)


@pytest.mark.parametrize("kernel", ROBUST, ids=lambda k: k.__name__)
def test_gradient_in_the_scale(kernel):
    """The scale is a leaf: d rho / d c matches central differences."""
    r, c, h = 1.7, 1.1, 1e-6
    g = jax.grad(lambda c: kernel(c).rho(r))(c)
    fd = (kernel(c + h).rho(r) - kernel(c - h).rho(r)) / (2 * h)
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("kernel", [Huber, Welsch, Tukey], ids=lambda k: k.__name__)
def test_irls_reaches_the_kernels_minimiser(kernel):
    """IRLS on a location estimate (weighted means, weights per round) converges to the
    minimiser of sum rho(y_i - x), found independently by a bounded scalar search."""
    rng = np.random.default_rng(0)
    y = np.concatenate([rng.normal(0.0, 0.1, 80), rng.uniform(3.0, 6.0, 20)])  # 20% outliers
    k = kernel(0.3)
    x = float(np.median(y))  # a start in the right basin for the non-convex kernels
    for _ in range(200):
        w = np.asarray(k.weight(y - x))
        x = float(np.sum(w * y) / np.sum(w))
    best = scipy.optimize.minimize_scalar(lambda x: float(jnp.sum(k.rho(y - x))),
                                          bounds=(-1.0, 1.0), method="bounded",
                                          options={"xatol": 1e-12})
    np.testing.assert_allclose(x, best.x, atol=1e-7)
    assert abs(x) < 0.1 < 0.8 < abs(np.mean(y))  # the outliers pull the mean, not x


def test_robust_kernel_finds_a_kernel_by_name_or_takes_one_as_it_is():
    assert isinstance(robust_kernel(None), Quadratic)
    for name, cls in KERNELS.items():
        k = robust_kernel(name, 0.2)
        assert type(k) is cls and float(k.scale) == 0.2
    h = Huber(1.0)
    assert robust_kernel(h) is h


def test_an_unknown_kernel_name_is_refused():
    with pytest.raises(ValueError, match="one of"):
        robust_kernel("cauchy")


def test_a_scale_that_is_not_a_positive_finite_scalar_is_refused():
    for bad in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="positive and finite"):
            Huber(bad)
    with pytest.raises(ValueError, match="scalar"):
        Welsch(np.ones(3))


def test_the_geometric_schedule_steps_by_one_ratio_from_start_to_end():
    """Down (0.1 to 0.001) and up (1 to 4)."""
    scales = np.asarray(GeometricSchedule(0.1, 0.001, 5).scales())
    np.testing.assert_allclose(scales, [0.1, 0.1 / 10**0.5, 0.01, 0.01 / 10**0.5, 0.001],
                               rtol=1e-13)
    np.testing.assert_allclose(scales[1:] / scales[:-1], 10**-0.5, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(GeometricSchedule(1.0, 4.0, 3).scales()), [1, 2, 4])


def test_the_schedule_holds_its_ends_outside_its_steps():
    """Before the first step the start, after the last the end; one step is the end."""
    s = GeometricSchedule(0.1, 0.001, 5)
    assert float(s.scale(-3)) == pytest.approx(0.1) and float(s.scale(99)) == pytest.approx(0.001)
    assert float(GeometricSchedule(0.1, 0.02, 1).scale(0)) == pytest.approx(0.02)


def test_the_schedule_takes_a_traced_step():
    traced = jax.jit(lambda sched, i: sched.scale(i))(GeometricSchedule(0.1, 0.001, 5), 2)
    np.testing.assert_allclose(float(traced), 0.01, rtol=1e-13)


def test_bad_schedules_are_refused():
    with pytest.raises(ValueError, match="steps"):
        GeometricSchedule(1.0, 0.1, 0)
    with pytest.raises(ValueError, match="positive"):
        GeometricSchedule(1.0, 0.0, 3)


def _normal_residuals():
    """20000 draws of N(0, 0.02^2), then 2000 outliers at 50 and the mask of the draws."""
    r = np.random.default_rng(1).normal(0.0, 0.02, 20000)
    noisy = np.concatenate([r, np.full(2000, 50.0)])
    return r, noisy, np.arange(len(noisy)) < len(r)


def test_mad_scale_estimates_the_spread_of_normal_residuals():
    r, _, _ = _normal_residuals()
    np.testing.assert_allclose(float(mad_scale(r)), 0.02, rtol=0.03)


def test_mad_scale_ignores_the_entries_outside_its_mask():
    r, noisy, valid = _normal_residuals()
    np.testing.assert_allclose(float(mad_scale(noisy, valid)), float(mad_scale(r)), rtol=1e-12)


def test_mad_scale_under_jit_is_the_eager_value():
    r, noisy, valid = _normal_residuals()
    jitted = jax.jit(mad_scale)(jnp.asarray(noisy), jnp.asarray(valid))
    np.testing.assert_allclose(float(jitted), float(mad_scale(r)), rtol=1e-12)


def test_mad_scale_of_no_valid_entry_is_the_floor():
    r, _, _ = _normal_residuals()
    assert float(mad_scale(r, np.zeros(len(r), bool), floor=1e-3)) == 1e-3
