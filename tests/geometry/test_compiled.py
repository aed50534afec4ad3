"""`jit`: the library's programs with its compile options at the top level, and the plain
program wherever JAX refuses options (inside traces and transformations)."""

import jax
import jax.numpy as jnp
import numpy as np

import reddeform_jax as rd
from reddeform_jax._geometry.compiled import YNN_FUSIONS, jit


def test_compile_options_are_a_fresh_dict_that_a_top_level_jit_accepts():
    options = rd.compile_options()
    assert isinstance(options, dict)
    assert set(options) <= {YNN_FUSIONS}
    options["changed"] = 1  # the caller's copy
    assert "changed" not in rd.compile_options()
    f = jax.jit(lambda x: 2.0 * x, compiler_options=rd.compile_options() or None)
    assert float(f(jnp.asarray(1.5))) == 3.0


def test_a_library_program_runs_eagerly_and_under_every_transformation():
    """Eagerly with the options; under `jax.jit`, `jax.grad`, `jax.vmap` and `jax.jvp`
    (where a nested program with options is an error) without them, the same values."""
    double_sum = jit(lambda x, w: jnp.sum(w * jnp.sin(x)))
    x = jnp.linspace(0.0, 1.0, 5)
    w = jnp.arange(5.0)
    value = float(double_sum(x, w))
    np.testing.assert_allclose(value, np.sum(np.arange(5.0) * np.sin(np.linspace(0.0, 1.0, 5))),
                               rtol=1e-12)  # fmt: skip
    np.testing.assert_allclose(jax.jit(double_sum)(x, w), value, rtol=1e-12)
    np.testing.assert_allclose(jax.jit(lambda x: double_sum(x, w))(x), value, rtol=1e-12)
    np.testing.assert_allclose(jax.grad(double_sum)(x, w), w * jnp.cos(x), rtol=1e-12)
    batched = jax.vmap(double_sum, in_axes=(0, None))(jnp.stack([x, x]), w)
    np.testing.assert_allclose(batched, [value, value], rtol=1e-12)
    _, tangent = jax.jvp(lambda x: double_sum(x, w), (x,), (jnp.ones(5),))
    np.testing.assert_allclose(tangent, jnp.sum(w * jnp.cos(x)), rtol=1e-12)


def test_a_model_solves_deforms_and_differentiates_eagerly_and_under_jit():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(200, 3))
    model = rd.ReducedModel.from_points(points, num_nodes=12, seed=0)
    sources = np.asarray(model.nodes[:2])
    targets = sources + 0.1
    eager = rd.solve(model, sources, targets).transforms
    jitted = jax.jit(lambda t: rd.solve(model, sources, t).transforms)(jnp.asarray(targets))
    np.testing.assert_allclose(jitted.translation, eager.translation, atol=1e-8)
    moved = rd.deform(model, eager, points)
    np.testing.assert_allclose(jax.jit(lambda t: rd.deform(model, t, points))(eager), moved,
                               atol=1e-12)  # fmt: skip
    grad = jax.grad(lambda t: jnp.sum(rd.solve(model, sources, t).transforms.translation))
    assert np.all(np.isfinite(np.asarray(grad(jnp.asarray(targets)))))
