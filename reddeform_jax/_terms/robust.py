"""Robust kernels for iteratively reweighted least squares (IRLS), and scale annealing
(design.md §8).

A kernel ``rho`` replaces the squared residual's half, ``r^2 / 2``, by a function that grows
more slowly for large ``|r|``. IRLS minimises ``sum rho(r_i)`` by a sequence of weighted
least-squares problems ``sum w_i r_i^2 / 2`` with the weights held fixed per round,

    w(r) = rho'(r) / r,

which is the weight whose least-squares gradient ``w r`` equals ``rho'(r)`` at the current
residual. The Hessian of ``sum rho(r_i)`` has ``rho''(r)`` where the reweighted problem has
``w(r)`` (`AbstractRobustKernel.second`): an exact gradient through a robust fit needs both
(design.md §9). Every kernel here has ``rho(r) = r^2 / 2 + O(r^4)``, so ``w(0) = 1`` and a
kernel with a large scale is plain least squares. The weights are written in closed form
(no division by ``r``), so they are finite at ``r = 0`` and under autodiff.

The scale ``c`` is in the residual's units (a distance for point terms). Residuals are any
array of scalars: pass a vector residual's norm (a point-to-point distance), or a signed
scalar (a point-to-plane distance); every kernel is even in ``r``.

| kernel | ``rho(r)`` | ``w(r)`` | large ``|r|`` |
| --- | --- | --- | --- |
| `Quadratic` | ``r^2 / 2`` | ``1`` | not robust |
| `Huber` | ``r^2/2`` for ``|r| <= c``, else ``c |r| - c^2/2`` | ``min(1, c/|r|)`` | linear |
| `Welsch` | ``c^2/2 (1 - exp(-(r/c)^2))`` | ``exp(-(r/c)^2)`` | bounded |
| `GemanMcClure` | ``c^2/2 r^2 / (c^2 + r^2)`` | ``c^4 / (c^2 + r^2)^2`` | bounded |
| `Tukey` | ``c^2/6 (1 - (1 - u)^3)``, ``u = min(1, (r/c)^2)`` | ``(1 - u)^2`` | constant |

Their second derivatives, with ``u = (r/c)^2``:

| kernel | ``rho''(r)`` | negative for |
| --- | --- | --- |
| `Quadratic` | ``1`` | never |
| `Huber` | ``1`` for ``|r| <= c``, else ``0`` | never |
| `Welsch` | ``(1 - 2u) exp(-u)`` | ``|r| > c / sqrt 2`` |
| `GemanMcClure` | ``(1 - 3u) / (1 + u)^3`` | ``|r| > c / sqrt 3`` |
| `Tukey` | ``(1 - u)(1 - 5u)`` for ``u < 1``, else ``0`` | ``c / sqrt 5 < |r| < c`` |

Where ``rho'' < 0`` the robust objective curves down, so its Hessian need not be positive
definite.

The bounded kernels are not convex: started far from the answer they can lock onto a wrong
basin. The usual remedy is to anneal the scale, large first (nearly least squares), then
down to the noise level: `GeometricSchedule`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

__all__ = [
    "AbstractRobustKernel",
    "Quadratic",
    "Huber",
    "Welsch",
    "GemanMcClure",
    "Tukey",
    "KERNELS",
    "robust_kernel",
    "GeometricSchedule",
    "mad_scale",
]


def _positive_scale(scale) -> Float[Array, ""]:
    """``scale`` as a scalar float array, checked positive and finite when concrete."""
    if isinstance(scale, jax.core.Tracer):
        if scale.ndim != 0:
            raise ValueError(f"a robust kernel's scale must be a scalar, got shape {scale.shape}")
        return scale if jnp.issubdtype(scale.dtype, jnp.floating) else scale.astype(float)
    s = np.asarray(scale)
    real = np.issubdtype(s.dtype, np.floating) or np.issubdtype(s.dtype, np.integer)
    if s.ndim != 0 or not real:
        raise ValueError(f"a robust kernel's scale must be a real scalar, got {scale!r}")
    if not np.isfinite(s) or s <= 0:
        raise ValueError(f"a robust kernel's scale must be positive and finite, got {float(s)}")
    dtype = s.dtype if np.issubdtype(s.dtype, np.floating) else np.dtype(float)
    with jax.ensure_compile_time_eval():  # concrete even when built inside a trace
        return jnp.asarray(s, dtype=jax.dtypes.canonicalize_dtype(dtype))


class AbstractRobustKernel(eqx.Module):
    """A robust kernel with a scale ``c`` (a scalar array leaf, so that it can be traced
    and annealed inside a compiled loop). Subclasses define `rho` and `weight`."""

    scale: Float[Array, ""]

    def __init__(self, scale: ArrayLike = 1.0):
        self.scale = _positive_scale(scale)

    def rho(self, r: Float[Array, "..."]) -> Float[Array, "..."]:
        """The kernel's value per residual, shape of ``r``."""
        raise NotImplementedError

    def weight(self, r: Float[Array, "..."]) -> Float[Array, "..."]:
        """The IRLS weight ``rho'(r) / r`` per residual, shape of ``r``; ``1`` at ``r = 0``."""
        raise NotImplementedError

    def second(self, r: Float[Array, "..."]) -> Float[Array, "..."]:
        """``rho''(r)`` per residual, shape of ``r``; ``1`` at ``r = 0``."""
        raise NotImplementedError

    def with_scale(self, scale: ArrayLike) -> AbstractRobustKernel:
        """The same kernel with another scale (traced scales are fine)."""
        return type(self)(scale)


class Quadratic(AbstractRobustKernel):
    """Plain least squares, ``rho = r^2 / 2``, ``w = 1``; the scale is ignored."""

    def rho(self, r):
        r = jnp.asarray(r)
        return 0.5 * r**2

    def weight(self, r):
        r = jnp.asarray(r)
        return jnp.ones_like(r, dtype=jnp.result_type(r.dtype, self.scale.dtype))

    def second(self, r):
        return self.weight(r)


class Huber(AbstractRobustKernel):
    """Quadratic up to ``|r| = c``, linear beyond: convex, the gentlest robust kernel."""

    def rho(self, r):
        r, c = jnp.asarray(r), self.scale
        a = jnp.abs(r)
        return jnp.where(a <= c, 0.5 * r**2, c * a - 0.5 * c**2)

    def weight(self, r):
        r, c = jnp.asarray(r), self.scale
        a = jnp.abs(r)
        # c / max(a, c): equal to min(1, c / a) and never a division by zero.
        return c / jnp.maximum(a, c)

    def second(self, r):
        r, c = jnp.asarray(r), self.scale
        return jnp.where(jnp.abs(r) <= c, 1.0, 0.0).astype(jnp.result_type(r.dtype, c.dtype))


class Welsch(AbstractRobustKernel):
    """Welsch (Leclerc): a Gaussian weight; bounded ``rho``, residuals beyond about ``3 c``
    hardly count."""

    def rho(self, r):
        r, c = jnp.asarray(r), self.scale
        # expm1: no cancellation where r << c
        return -0.5 * c**2 * jnp.expm1(-((r / c) ** 2))

    def weight(self, r):
        r, c = jnp.asarray(r), self.scale
        return jnp.exp(-((r / c) ** 2))

    def second(self, r):
        r, c = jnp.asarray(r), self.scale
        u = (r / c) ** 2
        return (1.0 - 2.0 * u) * jnp.exp(-u)


class GemanMcClure(AbstractRobustKernel):
    """Geman-McClure: bounded ``rho`` with a weight that decays as ``(c / r)^4``."""

    def rho(self, r):
        r, c = jnp.asarray(r), self.scale
        return 0.5 * c**2 * r**2 / (c**2 + r**2)

    def weight(self, r):
        r, c = jnp.asarray(r), self.scale
        return c**4 / (c**2 + r**2) ** 2

    def second(self, r):
        r, c = jnp.asarray(r), self.scale
        return c**4 * (c**2 - 3.0 * r**2) / (c**2 + r**2) ** 3


class Tukey(AbstractRobustKernel):
    """Tukey's biweight: residuals beyond ``c`` get weight exactly zero (hard rejection,
    smooth inside)."""

    def rho(self, r):
        r, c = jnp.asarray(r), self.scale
        u = jnp.minimum((r / c) ** 2, 1.0)
        # 1 - (1 - u)^3 expanded: no cancellation where r << c
        return c**2 / 6.0 * u * (3.0 - 3.0 * u + u**2)

    def weight(self, r):
        r, c = jnp.asarray(r), self.scale
        u = jnp.minimum((r / c) ** 2, 1.0)
        return (1.0 - u) ** 2

    def second(self, r):
        r, c = jnp.asarray(r), self.scale
        u = jnp.minimum((r / c) ** 2, 1.0)
        return (1.0 - u) * (1.0 - 5.0 * u)


#: Kernels by name, the names a caller may pass as strings.
KERNELS: dict[str, type[AbstractRobustKernel]] = {
    "quadratic": Quadratic,
    "huber": Huber,
    "welsch": Welsch,
    "geman_mcclure": GemanMcClure,
    "tukey": Tukey,
}


def robust_kernel(kind, scale: ArrayLike = 1.0) -> AbstractRobustKernel:
    """A kernel from a name of `KERNELS` (or ``None``: `Quadratic`) and a scale; a kernel
    object is returned as it is."""
    if isinstance(kind, AbstractRobustKernel):
        return kind
    if kind is None:
        return Quadratic(scale)
    if kind not in KERNELS:
        raise ValueError(
            f"robust kernel must be None or one of {', '.join(map(repr, KERNELS))}; got {kind!r}"
        )
    return KERNELS[kind](scale)


class GeometricSchedule(eqx.Module):
    """Scales falling geometrically from ``start`` to ``final`` over ``steps`` rounds:
    ``scale(i) = start (final / start)^(i / (steps - 1))``, held at ``final`` after the
    last round (and at ``start`` before the first). ``i`` may be traced.

    With ``steps = 1`` the schedule is ``final`` throughout.
    """

    start: Float[Array, ""]
    final: Float[Array, ""]
    steps: int = eqx.field(static=True)

    def __init__(self, start: ArrayLike, final: ArrayLike, steps: int):
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps!r}")
        self.start = _positive_scale(start)
        self.final = _positive_scale(final)
        self.steps = steps

    def scale(self, i: Int[ArrayLike, "*rounds"]) -> Float[Array, "*rounds"]:
        """The scale of round ``i`` (0-based), elementwise over an array of rounds."""
        if self.steps == 1:
            return jnp.asarray(self.final)
        t = jnp.clip(jnp.asarray(i) / (self.steps - 1), 0.0, 1.0)
        # In logs: exact at both ends, and no power of a negative ratio.
        return jnp.exp((1.0 - t) * jnp.log(self.start) + t * jnp.log(self.final))

    def scales(self) -> Float[Array, " steps"]:
        """Every round's scale, `(steps,)`."""
        return self.scale(jnp.arange(self.steps))


def mad_scale(
    r: Float[ArrayLike, " N"], valid=None, *, floor: ArrayLike = 0.0
) -> Float[Array, ""]:
    """A robust estimate of the residuals' spread, ``1.4826 median(|r|)`` over the valid
    entries (the median absolute deviation about zero, scaled to equal the standard
    deviation of normal noise), at least ``floor``. Works under jit; with no valid entry
    it returns ``floor``. A starting scale for a kernel is a few times this."""
    a = jnp.abs(jnp.asarray(r))
    if valid is not None:
        a = jnp.where(jnp.asarray(valid, bool), a, jnp.nan)
    med = jnp.nanmedian(a)
    return jnp.maximum(jnp.where(jnp.isnan(med), 0.0, 1.4826 * med), floor)
