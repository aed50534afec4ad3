"""Checks at the Python boundary: clear errors for bad input, never inside a trace."""

from __future__ import annotations

import concurrent.futures
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np


def is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def is_concrete(*trees) -> bool:
    """No leaf of any argument is a tracer: checked on the arguments as given, before any
    jnp op (inside a trace a jnp op turns even a constant into a tracer)."""
    return not any(is_traced(x) for x in jax.tree_util.tree_leaves(trees))


def in_a_staging_trace() -> bool:
    """Whether the caller runs inside a trace that stages operations out (`jax.jit`,
    `jax.vmap` of traced values, `jax.eval_shape`...): a new constant array is a tracer
    there and concrete everywhere else (eagerly, and under eager `jax.grad`)."""
    return is_traced(jnp.asarray(0))  # 27 us a call, jnp.zeros 70 us


def outside_traces(fn: Callable, *args):
    """``fn(*args)`` evaluated as if called at the top level, also from inside a caller's
    trace, for set-up whose inputs are concrete and whose result must be: it then returns
    concrete arrays, and the `jax.jit` programs it calls compile whole.

    Inside a staging trace it runs on a worker thread, where JAX's trace state and its
    configuration contexts (both per thread) start clean; the caller's precision
    (`jax.enable_x64`) is carried over. `jax.ensure_compile_time_eval` would also give
    concrete results, but it evaluates every operation with constant operands one by one,
    also inside the traces of the programs ``fn`` calls: a model's solve set-up then
    compiled about 150 one-operation programs besides its own."""
    if not in_a_staging_trace():
        return fn(*args)
    x64 = bool(jax.config.jax_enable_x64)

    def clean():
        with jax.enable_x64(x64):
            return fn(*args)

    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        return pool.submit(clean).result()


def check_points(x, name: str, *, allow_empty: bool = False, dtype=None) -> jax.Array:
    """``x`` as a float array of shape `(N, 3)`; finite when concrete. With `dtype` (the
    model's), cast to it, so that a float32 model takes float64 targets and the like."""
    if is_traced(x):
        if x.ndim != 2 or x.shape[-1] != 3:
            raise ValueError(f"{name} must have shape (N, 3), got {tuple(x.shape)}")
        return x if dtype is None else x.astype(dtype)
    try:
        arr = np.asarray(x)
    except Exception as e:  # ragged lists and the like
        raise ValueError(f"{name} must be an (N, 3) array of numbers: {e}") from None
    if arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise TypeError(f"{name} must be a numeric array, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not allow_empty and arr.shape[0] == 0:
        raise ValueError(f"{name} is empty: at least one point is needed")
    if not np.all(np.isfinite(arr)):
        bad = int(np.sum(~np.all(np.isfinite(arr), axis=1)))
        raise ValueError(f"{name} contains NaN or inf ({bad} of {arr.shape[0]} rows)")
    # The widest float JAX allows here (float64 arrays become float32 without x64).
    if dtype is None:
        kind = arr.dtype if np.issubdtype(arr.dtype, np.floating) else np.dtype(float)
        dtype = jax.dtypes.canonicalize_dtype(kind)
    # Concrete in, concrete out, also inside a trace (a jnp op there would stage out and
    # turn the constant into a tracer, hiding its values from everything downstream).
    with jax.ensure_compile_time_eval():
        return jnp.asarray(x, dtype=dtype)


def check_positive_int(value, name: str, *, upper: int | None = None, what: str = "") -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value <= 0:
        raise ValueError(f"{name} must be positive, got {value}")
    if upper is not None and value > upper:
        raise ValueError(f"{name}={value} exceeds {what} ({upper})")
    return int(value)


def check_choice(value, name: str, choices) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}; got {value!r}")
    return value
