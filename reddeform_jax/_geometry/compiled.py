"""`jit`: the library's own programs, compiled with the XLA options that suit them.

By default XLA's CPU backend hands fused element-wise and reduction kernels to YNNPACK
(``xla_cpu_experimental_ynn_fusion_type``), and dots too. This library's inner loops are
gathers of node increments at each point's nodes, a few products and sums per point and a
scatter back; as YNNPACK kernels those ran slower than XLA's own loop fusions. With
YNNPACK kept to dots, in one process (``python -m benchmarks.ynn_fusions``, two runs), a CG
product of a fit's data term (the bunny's 3,485 points on 9 of 150 nodes) took 0.55-0.66x
the time, a warm fit 0.72-0.76x, the armadillo's tuned re-solve 0.89-0.90x. So the
library's programs leave YNNPACK the dots alone. Where the installed XLA has no such
option, they compile with its defaults.

Under a caller's own `jax.jit` the caller's options apply (a jitted function called inside
a trace is inlined into the enclosing program): `compile_options` gives ours for it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import equinox as eqx
import jax

from .validate import in_a_staging_trace, is_concrete

YNN_FUSIONS = "xla_cpu_experimental_ynn_fusion_type"
_OURS = {YNN_FUSIONS: "LIBRARY_FUSION_TYPE_DOT"}


@functools.cache
def _accepted() -> tuple:
    """The options of `_OURS` that this XLA compiles with (a trivial program tried once
    per process: an option it does not know is an error at compile time)."""
    try:
        jax.jit(lambda x: x, compiler_options=_OURS).lower(0.0).compile()
    except Exception:  # XLA's error type differs by version
        return ()
    return tuple(_OURS.items())


def compile_options() -> dict:
    """The XLA compile options (`jax.jit`'s ``compiler_options``) the library's own
    programs use: ``jax.jit(f, compiler_options=compile_options())`` compiles a caller's
    program around this library's calls the same way. Empty where XLA has none of them."""
    return dict(_accepted())


class _Program:
    """`equinox.filter_jit` of a function, with `compile_options` where it is called at
    the top level with concrete arguments. JAX takes compile options on a top-level call
    alone: called inside a trace, or with tracers of an eager `jax.grad` or `jax.vmap`,
    it is the plain `equinox.filter_jit` (inlined into the caller's program, which
    compiles with the caller's options). Both are made at their first call: choosing the
    options compiles a program, which importing the library must not."""

    def __init__(self, fn: Callable):
        self._fn = fn
        self._top = None
        self._nested = None
        functools.update_wrapper(self, fn)

    def __call__(self, *args, **kwargs):
        if is_concrete(args, kwargs) and not in_a_staging_trace():
            if self._top is None:
                self._top = eqx.filter_jit(self._fn, compiler_options=compile_options() or None)
            return self._top(*args, **kwargs)
        if self._nested is None:
            self._nested = eqx.filter_jit(self._fn)
        return self._nested(*args, **kwargs)


def jit(fn: Callable) -> Callable:
    """``equinox.filter_jit(fn)`` compiled with `compile_options`: a decorator for the
    library's functions that run many array operations when called eagerly."""
    return _Program(fn)
