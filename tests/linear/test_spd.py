"""Batched SPD blocks: the explicit inverses agree with a dense solve; those stored in
single precision still let PCG reach full accuracy."""

import jax.numpy as jnp
import numpy as np
import pytest

import reddeform_jax as rd
from reddeform_jax._linear import spd as _spd
from reddeform_jax._linear.cg import pcg


def _spd_batch(rng, d, num=3, condition=None):
    a = rng.normal(size=(num, d, d))
    if condition is None:
        return a @ np.swapaxes(a, 1, 2) + d * np.eye(d)
    q, _ = np.linalg.qr(a)
    spectrum = np.geomspace(1.0, condition, d)
    return q @ (spectrum[:, None] * np.swapaxes(q, 1, 2))


@pytest.mark.parametrize("d", [6, 40])  # written out, and stored as the working precision
def test_spd_solver_solves(d):
    rng = np.random.default_rng(d)
    mats = _spd_batch(rng, d)
    r = rng.normal(size=(3, d))
    out = _spd.spd_solver(jnp.asarray(mats), "working")(jnp.asarray(r))
    np.testing.assert_allclose(out, np.linalg.solve(mats, r[..., None])[..., 0], rtol=1e-10)


def test_large_inverses_are_stored_in_single_precision():
    """Blocks above `_WRITTEN_MAX` rows keep their inverse in float32 by default; applied
    to working-precision vectors they give working-precision results, close to the exact
    solve of a well-conditioned block."""
    rng = np.random.default_rng(1)
    mats = _spd_batch(rng, 40)
    r = rng.normal(size=(3, 40))
    solver = _spd.spd_solver(jnp.asarray(mats))
    assert solver.args[0].dtype == jnp.float32
    out = solver(jnp.asarray(r))
    assert out.dtype == jnp.float64
    exact = np.linalg.solve(mats, r[..., None])[..., 0]
    np.testing.assert_allclose(out, exact, rtol=1e-5, atol=1e-6 * np.max(np.abs(exact)))


def test_pcg_with_a_single_precision_inverse_reaches_full_accuracy():
    """As a preconditioner, an ill-conditioned block's single-precision inverse (a
    condition number of 1e8, as stiff handles give) costs CG iterations but not accuracy:
    CG's own arithmetic is float64, and its answer is as close to the exact solve as with
    the inverse kept in float64."""
    rng = np.random.default_rng(2)
    a = _spd_batch(rng, 60, num=1, condition=1e8)[0]
    noise = rng.normal(size=(60, 60)) * 1e-3
    nearby = a + noise @ noise.T  # the preconditioner sees a nearby matrix, as in a solve
    b = jnp.asarray(rng.normal(size=(10, 6)))
    matvec = lambda x: (jnp.asarray(a) @ x.reshape(-1)).reshape(10, 6)
    exact = np.linalg.solve(a, np.asarray(b).reshape(-1))
    steps = {}
    for stored, precision in ((jnp.float32, "single"), (jnp.float64, "working")):
        solver = _spd.spd_solver(jnp.asarray(nearby)[None], precision)
        assert solver.args[0].dtype == stored
        precondition = lambda r, solver=solver: solver(r.reshape(1, -1)).reshape(10, 6)
        out = pcg(matvec, b, precondition, rtol=1e-10, max_steps=500)
        assert bool(out.converged)
        x = np.asarray(out.value).reshape(-1)
        assert np.max(np.abs(x - exact)) <= 1e-8 * np.max(np.abs(exact))
        steps[stored] = int(out.num_steps)
    assert steps[jnp.float64] < steps[jnp.float32] < 100, steps


def test_inverse_precision_is_configuration():
    """`CG(inverse_precision=...)` reaches the stored inverses; a wrong value is refused."""
    assert rd.CG().inverse_precision == "single"
    assert rd.Auto(cg=rd.CG(inverse_precision="working")).inverse_precision == "working"
    with pytest.raises(ValueError, match="inverse_precision"):
        rd.CG(inverse_precision="double")
    with pytest.raises(ValueError, match="precision"):
        _spd.spd_solver(jnp.eye(3)[None], "half")
