"""Node-centred rigid transforms, stored as unit quaternions and translations.

Conventions (design.md §1): node ``j`` with centre ``g_j`` carries

    T_j(x) = R_j (x - g_j) + g_j + t_j,

so the identity (``R = I``, ``t = 0``) is the rest pose and ``p_j = g_j + t_j`` is where
node ``j`` has moved to. Quaternions are ``(w, x, y, z)``; rotation algebra is jaxlie's
``SO3``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float


def skew(v: Float[Array, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """The cross-product matrix ``[v]x`` with ``[v]x y = v x y``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)],
        -2,
    )


def quat_wxyz_to_matrix(q: Float[Array, "*batch 4"]) -> Float[Array, "*batch 3 3"]:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)`` (polynomial: smooth everywhere)."""
    return jaxlie.SO3(q).as_matrix()


def matrix_to_quat_wxyz(r: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 4"]:
    """Unit quaternion ``(w, x, y, z)``, ``w >= 0``, of a rotation matrix (Shepperd's
    branches, via jaxlie, so values and gradients stay finite at 180 degrees)."""
    q = jaxlie.SO3.from_matrix(r).wxyz
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_wxyz_multiply(a: Float[Array, "*batch 4"], b: Float[Array, "*batch 4"]):
    """Hamilton product ``a b`` (rotation ``b`` first, then ``a``).

    Written out rather than jaxlie's, whose sign table is an integer array and so is
    refused under strict dtype promotion."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def project_twist(omega: Float[Array, "*batch 3"]) -> Float[Array, "*batch 4"]:
    """The paper's projection (§5): the rigid rotation closest to ``x -> x + omega x x``.

    Horn's closed form ``q = normalise([1 + sqrt(1 + |omega|^2), omega])`` is the polar
    factor of ``I + [omega]x``. It needs no trigonometry and has no singularity (``w >= 2``
    before normalising), but its angle ``2 atan(|omega| / (1 + sqrt(1 + |omega|^2)))``
    saturates below 180 degrees, so large rotations take several steps.
    """
    w = 1.0 + jnp.sqrt(1.0 + jnp.sum(omega**2, axis=-1, keepdims=True))
    q = jnp.concatenate([w, omega], axis=-1)
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def twist_rotation_vector(omega: Float[Array, "*batch 3"]) -> Float[Array, "*batch 3"]:
    """Rotation vector of `project_twist(omega)`: axis ``omega / |omega|``, angle
    ``atan(|omega|)`` (the half-angle identity turns Horn's quaternion into this), so the
    projected step never turns by more than 90 degrees."""
    x2 = jnp.sum(omega**2, axis=-1, keepdims=True)
    small = x2 < 1e-8
    # NaN-safe atan(x)/x: series near 0, where sqrt would have an infinite gradient.
    x = jnp.sqrt(jnp.where(small, 1.0, x2))
    factor = jnp.where(small, 1.0 - x2 / 3.0, jnp.arctan(x) / x)
    return factor * omega


def so3_left_jacobian_inverse(phi: Float[Array, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """Inverse left Jacobian of SO(3)'s exponential at the rotation vector ``phi``.

    ``exp(phi + d) = exp(J_l(phi) d) exp(phi)`` to first order, so a left increment
    ``omega`` is the chart increment ``J_l(phi)^-1 omega``. Valid for ``|phi| < 2 pi``.
    """
    theta2 = jnp.sum(phi**2, axis=-1)
    small = theta2 < 1e-6
    # NaN-safe: evaluate the closed form only where theta is not tiny, so that neither
    # branch of the `where` produces NaN values or NaN gradients.
    t2 = jnp.where(small, 1.0, theta2)
    t = jnp.sqrt(t2)
    closed = 1.0 / t2 - (1.0 + jnp.cos(t)) / (2.0 * t * jnp.sin(t))
    coef = jnp.where(small, 1.0 / 12.0 + theta2 / 720.0, closed)
    k = skew(phi)
    eye = jnp.eye(3, dtype=phi.dtype)
    return eye - 0.5 * k + coef[..., None, None] * (k @ k)


class RigidTransforms(eqx.Module):
    """One node-centred rigid transform per node: ``T_j(x) = R_j (x - g_j) + g_j + t_j``.

    **Fields:**
    - `quat_wxyz`: `(*batch, n, 4)` unit quaternions ``(w, x, y, z)`` of ``R_j``.
    - `translation`: `(*batch, n, 3)` translations ``t_j`` (displacement of node centre).

    A pytree: batch it with `jax.vmap`, differentiate through it with `jax.grad`.
    """

    quat_wxyz: Float[Array, "*batch n 4"]
    translation: Float[Array, "*batch n 3"]

    @classmethod
    def identity(cls, num_nodes: int, dtype=None) -> RigidTransforms:
        """The rest pose for ``num_nodes`` nodes."""
        if not isinstance(num_nodes, (int, np.integer)) or num_nodes <= 0:
            raise ValueError(f"num_nodes must be a positive integer, got {num_nodes!r}")
        dtype = dtype or jnp.result_type(float)
        one = jnp.asarray(np.array([1.0, 0.0, 0.0, 0.0], dtype))
        return cls(jnp.broadcast_to(one, (num_nodes, 4)), jnp.zeros((num_nodes, 3), dtype))

    @classmethod
    def from_matrices(
        cls,
        rotations: ArrayLike,
        translations: ArrayLike,
    ) -> RigidTransforms:
        """From rotation matrices ``R_j`` and node-centred translations ``t_j``.

        Outside jit the rotations are checked to be orthonormal with ``det = +1``.
        """
        rotations = jnp.asarray(rotations)
        translations = jnp.asarray(translations)
        if rotations.shape[-2:] != (3, 3) or translations.shape[-1:] != (3,):
            raise ValueError(
                "rotations must be (..., n, 3, 3) and translations (..., n, 3); got "
                f"{rotations.shape} and {translations.shape}"
            )
        if rotations.shape[:-2] != translations.shape[:-1]:
            raise ValueError(
                f"rotations {rotations.shape} and translations {translations.shape} "
                "disagree on the number of nodes"
            )
        if not isinstance(rotations, jax.core.Tracer):
            r = np.asarray(rotations, dtype=np.float64)
            if not np.all(np.isfinite(r)) or not np.all(np.isfinite(np.asarray(translations))):
                raise ValueError("rotations and translations must be finite")
            eye_err = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max(initial=0.0)
            if eye_err > 1e-5 or np.any(np.linalg.det(r) <= 0):
                raise ValueError(
                    "rotations must be proper rotation matrices (R^T R = I, det R = +1); "
                    f"max |R^T R - I| = {eye_err:.3g}"
                )
        return cls(matrix_to_quat_wxyz(rotations), translations)

    @property
    def num_nodes(self) -> int:
        """n, the number of transforms (the axis before the last of `quat_wxyz`)."""
        return self.quat_wxyz.shape[-2]

    def is_identity(self) -> Bool[Array, "*batch"]:
        """Whether every transform is exactly the identity (the rest pose)."""
        rest = (self.translation == 0).all(-1) & (jnp.abs(self.quat_wxyz[..., 0]) == 1)
        return rest.all(-1)

    @property
    def rotation_matrix(self) -> Float[Array, "*batch n 3 3"]:
        """`(*batch, n, 3, 3)` rotation matrices ``R_j`` (acting on column vectors: a row
        of points ``p`` `(N, 3)` rotates as ``p @ R_j.T``)."""
        return quat_wxyz_to_matrix(self.quat_wxyz)

    def affine(self, nodes: Float[Array, "n 3"]):
        """Affine form ``T_j(x) = M_j x + b_j``: ``M_j = R_j``, ``b_j = g_j + t_j - R_j g_j``."""
        m = self.rotation_matrix
        b = nodes + self.translation - jnp.einsum("...ij,...j->...i", m, nodes)
        return m, b

    def apply(self, nodes: Float[Array, "n 3"], points: Float[Array, "*p n 3"]):
        """``T_j(x_j)`` for one point per node (points broadcast over leading axes)."""
        rotated = jnp.einsum("nij,...nj->...ni", self.rotation_matrix, points - nodes)
        return rotated + nodes + self.translation

    def compose(self, other: RigidTransforms) -> RigidTransforms:
        """``self ∘ other`` node by node (same node centres): ``x -> T_self(T_other(x))``."""
        r = self.rotation_matrix
        t = self.translation + jnp.einsum("...ij,...j->...i", r, other.translation)
        return RigidTransforms(quat_wxyz_multiply(self.quat_wxyz, other.quat_wxyz), t)

    def left_compose_global(self, nodes, rotation, translation) -> RigidTransforms:
        """``G ∘ T_j`` for the world-frame rigid motion ``G(x) = rotation x + translation``."""
        rotation = jnp.asarray(rotation)
        q = matrix_to_quat_wxyz(rotation)
        p = nodes + self.translation
        new_p = p @ rotation.T + translation
        quat = quat_wxyz_multiply(jnp.broadcast_to(q, self.quat_wxyz.shape), self.quat_wxyz)
        return RigidTransforms(quat, new_p - nodes)

    def retract_twist(self, increment: Float[Array, "n 6"]) -> RigidTransforms:
        """The paper's update (§5): apply ``A_j(y) = y + v_j + omega_j x (y - p_j)`` after
        ``T_j`` and project it back to rigid with `project_twist`.

        ``increment[:, :3]`` is ``v`` (moves the node centre ``p_j``), ``[:, 3:]`` is
        ``omega`` (rotation about the current centre ``p_j = T_j(g_j)``).
        """
        q = quat_wxyz_multiply(project_twist(increment[:, 3:]), self.quat_wxyz)
        return RigidTransforms(q, self.translation + increment[:, :3])

    def retract_exp(self, increment: Float[Array, "n 6"]) -> RigidTransforms:
        """Exact exponential update: ``R_j <- exp([omega_j]x) R_j``, ``t_j <- t_j + v_j``."""
        q = quat_wxyz_multiply(jaxlie.SO3.exp(increment[:, 3:]).wxyz, self.quat_wxyz)
        return RigidTransforms(q, self.translation + increment[:, :3])
