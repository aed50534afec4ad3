"""Batched SPD blocks: the explicit inverses agree with a dense solve."""

import jax.numpy as jnp
import numpy as np
import pytest

from reddeform_jax import _spd


@pytest.mark.parametrize("d", [6, 40])  # batched, and one at a time
def test_spd_solver_solves(d):
    rng = np.random.default_rng(d)
    a = rng.normal(size=(3, d, d))
    mats = a @ np.swapaxes(a, 1, 2) + d * np.eye(d)
    r = rng.normal(size=(3, d))
    out = _spd.spd_solver(jnp.asarray(mats))(jnp.asarray(r))
    np.testing.assert_allclose(out, np.linalg.solve(mats, r[..., None])[..., 0], rtol=1e-10)
