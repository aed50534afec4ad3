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


@pytest.mark.parametrize("kernel", ALL, ids=lambda k: k.__name__)
@pytest.mark.parametrize("scale", [0.3, 3.0])
def test_second_derivative_against_autodiff(kernel, scale):
    """``rho''`` in closed form against autodiff's, and the sign the fit's Hessian check
    relies on: negative somewhere for the bounded kernels, never for Huber."""
    k = kernel(scale)
    r = _residuals()
    r = r[np.abs(np.abs(r) - scale) > 1e-6]  # Huber's and Tukey's kinks
    d2 = jax.vmap(jax.grad(jax.grad(k.rho)))(jnp.asarray(r))
    np.testing.assert_allclose(np.asarray(k.second(r)), np.asarray(d2), rtol=1e-10, atol=1e-12)
    assert float(k.second(0.0)) == 1.0
    negative = bool(np.any(np.asarray(k.second(r)) < 0))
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
def test_even_and_bounded_weights(kernel):
    k = kernel(1.3)
    r = _residuals()
    np.testing.assert_array_equal(np.asarray(k.rho(r)), np.asarray(k.rho(-r)))
    w = np.asarray(k.weight(r))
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
    # Huber and Tukey are continuous (Huber with its slope) where their pieces meet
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


def test_robust_kernel_by_name_and_errors():
    assert isinstance(robust_kernel(None), Quadratic)
    for name, cls in KERNELS.items():
        k = robust_kernel(name, 0.2)
        assert type(k) is cls and float(k.scale) == 0.2
    h = Huber(1.0)
    assert robust_kernel(h) is h
    with pytest.raises(ValueError, match="one of"):
        robust_kernel("cauchy")
    for bad in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="positive and finite"):
            Huber(bad)
    with pytest.raises(ValueError, match="scalar"):
        Welsch(np.ones(3))


def test_geometric_schedule():
    s = GeometricSchedule(0.1, 0.001, 5)
    scales = np.asarray(s.scales())
    np.testing.assert_allclose(scales, [0.1, 0.1 / 10**0.5, 0.01, 0.01 / 10**0.5, 0.001],
                               rtol=1e-13)
    np.testing.assert_allclose(scales[1:] / scales[:-1], 10**-0.5, rtol=1e-13)
    assert float(s.scale(-3)) == pytest.approx(0.1) and float(s.scale(99)) == pytest.approx(0.001)
    traced = jax.jit(lambda sched, i: sched.scale(i))(s, 2)
    np.testing.assert_allclose(float(traced), 0.01, rtol=1e-13)
    assert float(GeometricSchedule(0.1, 0.02, 1).scale(0)) == pytest.approx(0.02)
    np.testing.assert_allclose(np.asarray(GeometricSchedule(1.0, 4.0, 3).scales()), [1, 2, 4])
    with pytest.raises(ValueError, match="steps"):
        GeometricSchedule(1.0, 0.1, 0)
    with pytest.raises(ValueError, match="positive"):
        GeometricSchedule(1.0, 0.0, 3)


def test_mad_scale():
    rng = np.random.default_rng(1)
    r = rng.normal(0.0, 0.02, 20000)
    np.testing.assert_allclose(float(mad_scale(r)), 0.02, rtol=0.03)
    noisy = np.concatenate([r, np.full(2000, 50.0)])
    valid = np.arange(len(noisy)) < len(r)
    np.testing.assert_allclose(float(mad_scale(noisy, valid)), float(mad_scale(r)), rtol=1e-12)
    jitted = jax.jit(mad_scale)(jnp.asarray(noisy), jnp.asarray(valid))
    np.testing.assert_allclose(float(jitted), float(mad_scale(r)), rtol=1e-12)
    assert float(mad_scale(r, np.zeros(len(r), bool), floor=1e-3)) == 1e-3
