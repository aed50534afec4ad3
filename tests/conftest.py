import jax
import pytest

# float64 is the reference precision of the suite (DESIGN §1).
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "standard")


@pytest.fixture
def exact_blocks(monkeypatch):
    """Preconditioners keep their dense inverses in float64 (`reddeform_jax._spd.STORED`),
    for tests of their algebra to round-off."""
    import jax.numpy as jnp

    from reddeform_jax import _spd

    monkeypatch.setattr(_spd, "STORED", jnp.float64)
