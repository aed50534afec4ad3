"""Linear algebra for the normal equations: preconditioned CG and a dense Cholesky path.

The systems here act on per-node 6-vectors `(n, 6)`: Gauss–Newton's ``J^T J`` (positive
semi-definite) or Newton's exact Hessian (``J^T J`` plus per-node rotation blocks, which
may be indefinite; CG reports it). The iterative path never forms an ``n x n`` matrix: it
needs a matrix-vector product, the 6x6 diagonal blocks, the dense blocks of the groups of
nodes the terms offer (those under handles), and a small coarse level
(`reddeform_jax._linear.coarse`); the direct path assembles ``(6n, 6n)`` and is meant for
small ``n`` where one factorisation beats many CG iterations.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
from jax.tree_util import Partial
from jaxtyping import Array, Bool, Float, Int

from .._geometry.batched import matvec, rmatvec
from .._terms.term import over_filled
from .jacobian import GROUP_FLOOR
from .linear_solvers import (
    AbstractLinearSolver,
    LinearSolverConfig as LinearSolverConfig,  # the older name
)
from .spd import spd_solver


class CGResult(eqx.Module):
    value: Float[Array, "n 6"]
    num_steps: Int[Array, ""]
    converged: Bool[Array, ""]
    indefinite: Bool[Array, ""]  # the matrix showed non-positive curvature


def block_jacobi(diag_blocks: Float[Array, "n 6 6"], shift=0.0) -> Partial:
    """``x -> (D + shift I)^-1 x`` for 6x6 diagonal blocks ``D`` (inverted once).

    Preconditioners here are `jax.tree_util.Partial`s: functions whose factors are pytree
    leaves, so a solver can keep one in its loop state and reuse it across steps.

    A tiny relative jitter keeps blocks of unconstrained, isolated nodes invertible.
    """
    eye = jnp.eye(6, dtype=diag_blocks.dtype)
    scale = jnp.trace(diag_blocks, axis1=-2, axis2=-1)[:, None, None] / 6.0
    tiny = jnp.finfo(diag_blocks.dtype).eps * 1e3
    blocks = diag_blocks + (shift + tiny * scale + jnp.finfo(diag_blocks.dtype).tiny) * eye
    return spd_solver(blocks)


def pcg(
    matvec: Callable,
    b: Float[Array, "n 6"],
    precondition: Callable,
    x0: Float[Array, "n 6"] | None = None,
    *,
    rtol: float | Array = 1e-6,
    max_steps: int = 500,
    energy_norm: bool = False,
    atol: float = 0.0,
) -> CGResult:
    """Preconditioned conjugate gradients for ``A x = b``, stopping at
    ``|b - A x| <= rtol |b|``, after ``max_steps``, or at a direction of non-positive
    curvature ``p^T A p <= 0`` (``A`` not positive definite, or ``p`` in its null space:
    no further progress is possible), which is reported in `indefinite`.

    The norm is Euclidean, or with `energy_norm` the preconditioner's ``|r|^2 = r^T M^-1
    r``: with ``M ~ A`` that is the error's ``A``-norm, which weighs every mode by what it
    contributes to the quadratic model. The Euclidean norm is dominated by the stiffest
    rows (here the handles'), so a step that meets a loose Euclidean tolerance can leave
    the soft modes (the energy's) barely solved.

    A positive `atol` also stops it once ``(|r| / |b|) max|x| <= atol`` (after one step):
    the relative residual times the iterate's size estimates the iterate's error in the
    max norm, and a caller whose answer is judged at `atol` has no use for further digits
    (Newton's last steps are tiny, and a relative tolerance would solve them to ten
    digits nobody reads). An estimate, not a bound: early on the iterate is short of its
    length and the estimate low, so callers leave a margin.

    A `lax.while_loop`: jit-, vmap- and GPU-friendly; reverse-mode differentiation through
    it is not intended (the implicit gradient solves its own system). Running out of steps
    is reported in `converged`, never raised: the caller decides.
    """
    x = jnp.zeros_like(b) if x0 is None else x0
    r = b - matvec(x)
    z = precondition(r)
    if energy_norm:  # the size of `r` is sqrt(r^T z), z = M^-1 r: CG's own `rz`
        bnorm2 = jnp.sum(r * z) if x0 is None else jnp.sum(b * precondition(b))
        size2 = lambda r, rz: rz
    else:
        bnorm2 = jnp.sum(b * b)
        size2 = lambda r, rz: jnp.sum(r * r)
    tol2 = (rtol**2) * bnorm2

    # The stopping test reads scalars that the body computes with its other reductions
    # (the squared residual size, the iterate's max norm): the loop's condition then
    # launches no kernels of its own.
    def met(rel2, xmax, step):
        if atol <= 0:  # static: no extra reduction per step
            return rel2 <= tol2
        near = rel2 * xmax**2 <= atol**2 * bnorm2
        return (rel2 <= tol2) | (near & (step > 0))

    def cond(state):
        *_, rel2, xmax, step, indefinite = state
        return ~met(rel2, xmax, step) & (step < max_steps) & ~indefinite

    def body(state):
        x, r, p, rz, _, _, step, _ = state
        ap = matvec(p)
        pap = jnp.sum(p * ap)
        indefinite = ~(pap > 0)
        alpha = jnp.where(indefinite, 0.0, rz / jnp.where(indefinite, 1.0, pap))
        x = x + alpha * p
        r = r - alpha * ap
        z = precondition(r)
        rz_new = jnp.sum(r * z)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        xmax = jnp.max(jnp.abs(x)) if atol > 0 else jnp.zeros_like(rz)
        return x, r, z + beta * p, rz_new, size2(r, rz_new), xmax, step + 1, indefinite

    rz = jnp.sum(r * z)
    xmax = jnp.max(jnp.abs(x))
    init = (x, r, z, rz, size2(r, rz), xmax, jnp.array(0), jnp.array(False))
    x, _, _, _, rel2, xmax, steps, indefinite = jax.lax.while_loop(cond, body, init)
    return CGResult(x, steps, met(rel2, xmax, steps) & ~indefinite, indefinite)


def cholesky_solve(matrix: Float[Array, "m m"], b: Float[Array, "n 6"]) -> CGResult:
    """Dense direct solve through lineax's Cholesky (``matrix`` symmetric positive definite)."""
    op = lx.MatrixLinearOperator(matrix, lx.positive_semidefinite_tag)
    sol = lx.linear_solve(op, b.reshape(-1), lx.Cholesky(), throw=False)
    # Cholesky of a matrix that is not positive definite yields non-finite values.
    finite = jnp.all(jnp.isfinite(sol.value))
    ok = (sol.result == lx.RESULTS.successful) & finite
    return CGResult(sol.value.reshape(b.shape), jnp.array(1), ok, ~finite)


def solve_normal(jac, rhs, damping, config: AbstractLinearSolver, x0=None, rtol=None,
                 curvature=None, precondition=None, normal=None, atol=0.0):  # fmt: skip
    """Solve ``(J^T J + damping I) x = rhs`` for the block Jacobian ``jac``: `(n, 6)`; with
    `curvature` `(n, 3, 3)` (`reddeform_jax._linear.jacobian.curvature`), the Newton system
    ``(J^T J + blockdiag(0, S) + damping I) x = rhs`` instead, which need not be positive
    definite (reported in the result's `indefinite`).

    PCG's preconditioner is block Jacobi over the nodes, except that the groups of nodes
    the terms offer (`BlockJacobian.groups`: the nodes under handles) form blocks that are
    inverted exactly (`BlockJacobian.grouped_block`), plus a coarse level; it is built
    from ``J^T J`` alone, so it stays positive definite whatever ``S``. A `precondition`
    built earlier (`normal_preconditioner`, at a nearby pose) may be passed instead, and
    so may ``normal = jac.assembled()``. PCG stops on `rtol` in the preconditioner's
    energy norm, or on `atol` (`pcg`). `config` (`reddeform_jax._linear.linear_solvers`)
    picks the path and PCG's settings."""
    n = jac.num_nodes
    if config.use_dense(n):
        h = jac.dense_normal()
        if curvature is not None:
            rot = jnp.zeros((n, 6, 6), h.dtype).at[:, 3:, 3:].set(curvature)
            h = h + _block_diag(rot)
        h = h + damping * jnp.eye(6 * n, dtype=h.dtype)
        return cholesky_solve(h, rhs)
    if precondition is None:
        precondition = normal_preconditioner(jac, damping, config.inverse_precision)
    if normal is None:
        normal = jac.assembled()
    if curvature is None:
        matvec = lambda x: normal.mv(x) + damping * x
    else:
        matvec = lambda x: normal.mv(x) + damping * x + rotation_mv(curvature, x)
    return pcg(
        matvec,
        rhs,
        precondition,
        x0,
        rtol=config.cg_rtol if rtol is None else rtol,
        max_steps=config.cg_max_steps,
        energy_norm=True,
        atol=atol,
    )


def rotation_mv(curvature, x):
    """``blockdiag(0, S) x`` for per-node 3x3 blocks ``S`` acting on the rotations."""
    turn = matvec(curvature, x[:, 3:])
    return jnp.concatenate([jnp.zeros_like(turn), turn], axis=-1)


def _block_diag(blocks: Float[Array, "n 6 6"]) -> Float[Array, "dof dof"]:
    n = blocks.shape[0]
    eye = jnp.eye(n, dtype=blocks.dtype)
    return jnp.einsum("ij,iab->iajb", eye, blocks).reshape(6 * n, 6 * n)


def normal_preconditioner(jac, damping=0.0, precision="single") -> Partial:
    """An approximate inverse of ``J^T J + damping I``: block Jacobi over the nodes, with
    the groups the terms offer (`BlockJacobian.groups`: the nodes under handles, as
    groups of neighbours) as exactly inverted blocks, plus the coarse correction of
    ``jac.coarse`` when it has one (`reddeform_jax._linear.coarse`). `precision`: of
    the large blocks' stored inverses (`CG.inverse_precision`)."""
    precondition = block_jacobi(jac.block_diagonal(), shift=damping)
    if jac.groups is not None:
        block = jac.grouped_block(damping, precision)
        precondition = Partial(_with_block, precondition, jac.groups, block, jac.groups_filled)
    if jac.coarse is not None:
        coarse = jac.coarse.correction(jac, damping, precision)
        precondition = Partial(_additive, precondition, coarse)
    return precondition


def rotated_preconditioner(precondition: Partial, turn: Float[Array, "n 3 3"]) -> Partial:
    """A preconditioner built at one pose, carried to another where every node has turned
    by ``turn`` since: ``r -> Q M^-1 Q^T r`` with ``Q = blockdiag(turn_i, turn_i)``.

    A node-centred increment turns with its node (``(v, omega) = (R_i v_b, R_i omega_b)``
    for a body-frame ``(v_b, omega_b)``), and in the body frame the blocks of ``J^T J``
    depend on the pose only through the relative rotations ``R_i^T R_k`` of coupled nodes:
    the diagonal blocks not at all. So while neighbours turn together a preconditioner
    rotated along stays as good as a rebuilt one, however far the shape turns overall."""
    return Partial(_rotated, precondition, turn)


def _rotated(precondition, turn, r):
    back = lambda x: rmatvec(turn, x)
    forth = lambda x: matvec(turn, x)
    z = precondition(jnp.concatenate([back(r[:, :3]), back(r[:, 3:])], -1))
    return jnp.concatenate([forth(z[:, :3]), forth(z[:, 3:])], -1)


def _with_block(fine, groups, block, filled, r):
    """Block Jacobi, except that each group of nodes `(G, m)` (padded with ``n``) is one
    block, solved by ``block``; of a padded table (`filled`: its filled rows and columns,
    or None), only the rows and columns that hold the groups (`over_filled`)."""
    padded = jnp.concatenate([r, jnp.zeros_like(r[:1])])
    smooth = fine(r)

    def leading(rows, cols):
        table = groups[:rows, :cols]
        out = block(padded[table])
        return smooth.at[table.reshape(-1)].set(out.reshape(-1, 6), mode="drop")

    num, m = groups.shape
    if filled is None:
        return leading(num, m)
    return over_filled(
        lambda rows: over_filled(lambda cols: leading(rows, cols), filled[1], m,
                                 floor=GROUP_FLOOR),
        filled[0], num, floor=4,
    )  # fmt: skip


def _additive(fine, coarse, r):
    return fine(r) + coarse(r)

