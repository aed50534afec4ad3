"""Closest-point correspondences from deformed source points to a target cloud, gated
(design.md §8).

For each source point ``s_i`` the nearest target point ``t_{c(i)}`` (Euclidean), found by
the neighbour search of `reddeform_jax._geometry.neighbours` with ``k = 1``: scipy's
KD-tree at once on concrete input, the same KD-tree through a host callback when traced
on CPU, a blocked brute force when traced elsewhere. A pair is kept (``valid``) when

- its distance is at most ``max_distance`` (distance gating: a source point far from
  every target point, as on the unscanned side of a partial scan, has no partner), and
- the angle between the source normal and the target normal is at most ``max_angle``
  degrees (normal compatibility: the nearest point on the wrong side of a thin part, or
  on a facing surface, is rejected). With ``oriented=False`` the normals' signs are
  ignored (unoriented scans).

The indices are piecewise constant in the points: no gradient flows through them (a
fitting loop holds them fixed per Gauss-Newton round and re-associates between rounds).
The distances are differentiable in both point sets at fixed indices.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .neighbours import METHODS, nearest_nodes
from .validate import check_points, is_traced

__all__ = ["Correspondences", "closest_points"]


class Correspondences(eqx.Module):
    """Source point ``i`` pairs with target point ``indices[i]`` where ``valid[i]``.

    - ``indices``: `(N,)` int32, the nearest target point of each source point (also
      where the pair is not valid).
    - ``valid``: `(N,)` bool, the pair passed every gate.
    - ``distances``: `(N,)`, ``|s_i - t_indices[i]|``.
    """

    indices: Int[Array, " N"]
    valid: Bool[Array, " N"]
    distances: Float[Array, " N"]

    def gather(self, values: Float[ArrayLike, "M ..."]) -> Float[Array, "N ..."]:
        """Per-target values `(M, ...)` (points, normals, weights) at each source point's
        partner, `(N, ...)`."""
        return jnp.asarray(values)[self.indices]

    @property
    def num_valid(self) -> Int[Array, ""]:
        return jnp.sum(self.valid.astype(jnp.int32))


def closest_points(
    source_points: ArrayLike,
    target_points: ArrayLike,
    *,
    source_normals: ArrayLike | None = None,
    target_normals: ArrayLike | None = None,
    max_distance: Float[ArrayLike, ""] | None = None,
    max_angle: float | None = None,
    oriented: bool = True,
    method: str = "auto",
) -> Correspondences:
    """The nearest target point of every source point, and whether the pair is kept.

    ``max_distance`` (in the points' units; may be traced, e.g. annealed) and
    ``max_angle`` (degrees, in `(0, 180]`; needs both normal sets) are the gates, ``None``
    for none. Normals need not be unit: a zero normal fails the angle gate. ``method``
    is `nearest_nodes`'s (`"auto"` picks the KD-tree, or its host callback inside a
    trace on CPU). Works under `jax.jit` and `jax.vmap`.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    source = check_points(source_points, "source_points")
    target = check_points(target_points, "target_points")
    dtype = jnp.result_type(source.dtype, target.dtype)
    if max_angle is not None:
        if source_normals is None or target_normals is None:
            raise ValueError("max_angle needs both source_normals and target_normals")
        if is_traced(max_angle):
            raise ValueError("max_angle must be a Python number (it is static configuration)")
        if not (0.0 < float(max_angle) <= 180.0):
            raise ValueError(f"max_angle must be in (0, 180] degrees, got {max_angle}")
    if max_distance is not None and not is_traced(max_distance):
        md = np.asarray(max_distance)
        if md.ndim != 0 or not np.isfinite(md) or md <= 0:
            raise ValueError(f"max_distance must be a positive number, got {max_distance!r}")
    source_n = _normals(source_normals, source, "source_normals")
    target_n = _normals(target_normals, target, "target_normals")

    # The arguments go to the search as checked (concrete stays concrete), nodes = targets.
    idx = nearest_nodes(target, source, 1, method=method)[:, 0]
    partner = target[idx]
    d2 = jnp.sum((source - partner) ** 2, axis=-1)
    # sqrt with a finite gradient at coincident points (d2 = 0): differentiate sqrt(1).
    positive = d2 > 0
    distances = jnp.where(positive, jnp.sqrt(jnp.where(positive, d2, 1.0)), 0.0).astype(dtype)
    valid = jnp.ones(idx.shape, bool)
    if max_distance is not None:
        valid &= jax.lax.stop_gradient(distances) <= max_distance
    if max_angle is not None:
        a, b = jax.lax.stop_gradient(source_n), jax.lax.stop_gradient(target_n[idx])
        dot = jnp.sum(a * b, axis=-1)
        dot = dot if oriented else jnp.abs(dot)
        norms = jnp.sqrt(jnp.sum(a**2, axis=-1) * jnp.sum(b**2, axis=-1))
        # cos(angle) >= cos(max_angle), multiplied out: no division, a zero normal fails
        # (at 180 degrees every nonzero pair passes).
        cos_max = np.cos(np.deg2rad(float(max_angle)))
        valid &= (dot >= cos_max * norms) & (norms > 0)
    return Correspondences(idx.astype(jnp.int32), valid, distances)


def _normals(normals, points, name: str):
    if normals is None:
        return None
    n = check_points(normals, name)
    if n.shape != points.shape:
        raise ValueError(f"{name} must have the shape of its points {tuple(points.shape)}, "
                         f"got {tuple(n.shape)}")
    return n
