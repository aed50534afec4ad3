import jax

# float64 is the reference precision of the suite (DESIGN §1).
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "standard")
