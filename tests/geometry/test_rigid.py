"""Rigid transforms: quaternion/matrix conversions, the paper's projection (§5)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import reddeform_jax as rd
from reddeform_jax._geometry.rigid import matrix_to_quat_wxyz, quat_wxyz_to_matrix, skew

finite = st.floats(-1.0, 1.0, allow_nan=False)
quats = st.tuples(finite, finite, finite, finite).filter(lambda q: np.linalg.norm(q) > 1e-3)


def _unit(q):
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q)


def _polar(a):
    u, _, vt = np.linalg.svd(a)
    return u @ vt


@settings(max_examples=30, deadline=None)
@given(quats)
def test_quaternion_matrix_round_trip(q):
    q = _unit(q)
    q = q if q[0] >= 0 else -q  # the canonical sign matrix_to_quat_wxyz returns
    r = np.asarray(quat_wxyz_to_matrix(jnp.asarray(q)))
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    back = np.asarray(matrix_to_quat_wxyz(jnp.asarray(r)))
    if abs(q[0]) < 1e-9:  # 180 degrees: q and -q are both canonical
        back = back * np.sign(back @ q)
    np.testing.assert_allclose(back, q, atol=1e-10)
    np.testing.assert_allclose(np.asarray(quat_wxyz_to_matrix(jnp.asarray(back))), r, atol=1e-12)


def test_from_matrices_round_trip():
    rng = np.random.default_rng(0)
    r = np.stack([_polar(rng.normal(size=(3, 3))) for _ in range(6)])
    r[np.linalg.det(r) < 0] *= -1
    t = rng.normal(size=(6, 3))
    T = rd.RigidTransforms.from_matrices(r, t)
    np.testing.assert_allclose(np.asarray(T.rotation_matrix), r, atol=1e-12)
    np.testing.assert_allclose(np.asarray(T.translation), t)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(T.quat_wxyz), axis=-1), 1.0, atol=1e-14)


omegas = st.tuples(finite, finite, finite).map(np.asarray) | st.just(np.zeros(3))
scales = st.sampled_from([0.0, 1e-8, 1e-3, 0.5, 1.0, 10.0, 1e3])


@settings(max_examples=40, deadline=None)
@given(omegas, scales)
def test_project_twist_is_the_polar_factor(omega, scale):
    omega = np.asarray(omega, dtype=np.float64) * scale
    q = rd.project_twist(jnp.asarray(omega))
    assert float(jnp.linalg.norm(q)) == pytest.approx(1.0, abs=1e-14)
    expected = _polar(np.eye(3) + np.asarray(skew(jnp.asarray(omega))))
    np.testing.assert_allclose(np.asarray(quat_wxyz_to_matrix(q)), expected, atol=1e-12)


def test_project_twist_of_zero_is_the_identity():
    q0 = rd.project_twist(jnp.zeros(3))
    np.testing.assert_array_equal(np.asarray(q0), [1.0, 0.0, 0.0, 0.0])


def test_project_twist_of_a_large_twist_is_the_polar_factor():
    big = rd.project_twist(jnp.array([1e3, 0.0, 0.0]))
    expected = _polar(np.eye(3) + np.asarray(skew(jnp.array([1e3, 0.0, 0.0]))))
    np.testing.assert_allclose(np.asarray(quat_wxyz_to_matrix(big)), expected, atol=1e-12)


def test_project_twist_keeps_batch_axes():
    assert rd.project_twist(jnp.zeros((3, 1, 2, 3))).shape == (3, 1, 2, 4)


def test_project_twist_derivatives_are_finite_at_zero():
    w = jnp.array([0.3, -0.2, 0.5, 0.1])
    jac = jax.jacfwd(rd.project_twist)(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(jac)))
    g = jax.grad(lambda om: jnp.dot(rd.project_twist(om), w))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))


def test_project_twist_is_one_and_half_the_twist_to_first_order_at_zero():
    """q = (1, omega / 2) to first order."""
    jac = jax.jacfwd(rd.project_twist)(jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(jac)[1:], 0.5 * np.eye(3), atol=1e-12)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_matrix_quaternion_gradients_finite_at_180_degrees(axis):
    r = -np.eye(3)
    r[axis, axis] = 1.0  # rotation by pi about one axis
    jac = jax.jacfwd(matrix_to_quat_wxyz)(jnp.asarray(r))
    assert np.all(np.isfinite(np.asarray(jac)))
    q = np.zeros(4)
    q[axis + 1] = 1.0
    jac_q = jax.jacfwd(quat_wxyz_to_matrix)(jnp.asarray(q))
    assert np.all(np.isfinite(np.asarray(jac_q)))
    g = jax.grad(lambda rr: jnp.sum(matrix_to_quat_wxyz(rr) ** 2))(jnp.asarray(r))
    assert np.all(np.isfinite(np.asarray(g)))


def test_bad_transforms_are_refused():
    with pytest.raises(ValueError, match="proper rotation"):
        rd.RigidTransforms.from_matrices(2 * np.eye(3)[None], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="proper rotation"):
        rd.RigidTransforms.from_matrices(-np.eye(3)[None], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="shape|must be"):
        rd.RigidTransforms.from_matrices(np.eye(3)[None], np.zeros((1, 2)))
    with pytest.raises(ValueError, match="number of nodes"):
        rd.RigidTransforms.from_matrices(np.eye(3)[None], np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        rd.RigidTransforms.from_matrices(np.full((1, 3, 3), np.nan), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="positive integer"):
        rd.RigidTransforms.identity(0)
