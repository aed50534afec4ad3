"""Linear solvers for a step's normal equations, as objects: `CG`, `Cholesky`, `Auto`.

Each is static configuration only (hashable, no arrays): two equal objects give the same
compiled program. The strings ``"cg"``, ``"cholesky"``, ``"auto"`` are aliases
(`as_linear_solver`). The solve itself is `reddeform_jax._linear.cg.solve_normal`, which
asks the object which path to take and with what settings.
"""

from __future__ import annotations

import abc
import dataclasses
import numbers

import equinox as eqx

from .coarse import Clusters
from .spd import PRECISIONS


class AbstractLinearSolver(eqx.Module):
    """How the normal equations ``(J^T J + mu I) x = b`` of a step are solved.

    Subclasses say whether a model of ``num_nodes`` nodes is solved densely (`use_dense`)
    and give PCG's settings for when it is not (`iterative`).
    """

    @abc.abstractmethod
    def use_dense(self, num_nodes: int) -> bool:
        """Whether ``num_nodes`` nodes are solved by a dense Cholesky factorisation."""

    @property
    @abc.abstractmethod
    def iterative(self) -> CG:
        """PCG's settings where PCG solves (the defaults where it never does)."""

    @property
    def cg_rtol(self) -> float:
        return self.iterative.rtol

    @property
    def cg_max_steps(self) -> int:
        return self.iterative.max_steps

    @property
    def inverse_precision(self) -> str:
        return self.iterative.inverse_precision

    def num_clusters(self, num_nodes: int) -> int:
        """Clusters of PCG's coarse level for ``num_nodes`` nodes (0: none)."""
        max_clusters = self.iterative.max_clusters
        if self.use_dense(num_nodes) or max_clusters <= 0:
            return 0
        return Clusters.size_for(num_nodes, max_clusters)


class CG(AbstractLinearSolver):
    """Matrix-free conjugate gradients, preconditioned by block Jacobi over the nodes,
    exact blocks for the nodes under handles and a coarse level of rigid clusters.

    - `rtol`: the loosest relative tolerance, ``|r| <= rtol |b|`` in the preconditioner's
      energy norm; the solvers tighten it as the gradient shrinks (inexact Newton), and
      no step is solved further than about ``xtol / 10`` in the max norm.
    - `max_steps`: CG iterations per linear solve. Running out is no failure: an inexact
      step is still a descent step.
    - `max_clusters`: at most this many clusters in the coarse level
      (`reddeform_jax._linear.coarse`); 0 turns it off.
    - `inverse_precision`: ``"single"`` keeps the inverses of the preconditioner's large
      blocks (handle blocks, coarse level) in float32, which costs some CG iterations and
      no accuracy and is faster to apply; ``"working"`` keeps them in the model's dtype.
    """

    rtol: float = eqx.field(static=True, default=1e-3)
    max_steps: int = eqx.field(static=True, default=300)
    max_clusters: int = eqx.field(static=True, default=256)
    inverse_precision: str = eqx.field(static=True, default="single")

    def __check_init__(self):
        if not 0 < self.rtol < 1:
            raise ValueError(f"CG rtol must lie in (0, 1), got {self.rtol!r}")
        if not (isinstance(self.max_steps, numbers.Integral) and self.max_steps >= 1):
            raise ValueError(f"CG max_steps must be a positive int, got {self.max_steps!r}")
        if not (isinstance(self.max_clusters, numbers.Integral) and self.max_clusters >= 0):
            raise ValueError(f"CG max_clusters must be an int >= 0, got {self.max_clusters!r}")
        if self.inverse_precision not in PRECISIONS:
            raise ValueError(
                f"CG inverse_precision must be one of {PRECISIONS}, got "
                f"{self.inverse_precision!r}"
            )

    def use_dense(self, num_nodes: int) -> bool:
        return False

    @property
    def iterative(self) -> CG:
        return self


class Cholesky(AbstractLinearSolver):
    """Dense Cholesky of the assembled ``(6n, 6n)`` normal matrix: one factorisation per
    step, for small models (its cost grows as ``n^3``)."""

    def use_dense(self, num_nodes: int) -> bool:
        return True

    @property
    def iterative(self) -> CG:
        return CG()


class Auto(AbstractLinearSolver):
    """`Cholesky` up to `dense_max_nodes` nodes, `cg` above (the default)."""

    dense_max_nodes: int = eqx.field(static=True, default=64)
    cg: CG = CG()

    def __check_init__(self):
        if not (isinstance(self.dense_max_nodes, numbers.Integral) and self.dense_max_nodes >= 0):
            raise ValueError(
                f"Auto dense_max_nodes must be an int >= 0, got {self.dense_max_nodes!r}"
            )
        if not isinstance(self.cg, CG):
            raise TypeError(f"Auto cg must be a CG, got {type(self.cg).__name__}")

    def use_dense(self, num_nodes: int) -> bool:
        return num_nodes <= self.dense_max_nodes

    @property
    def iterative(self) -> CG:
        return self.cg


LINEAR_SOLVERS = {"auto": Auto, "cg": CG, "cholesky": Cholesky}


def as_linear_solver(
    linear_solver: str | AbstractLinearSolver = "auto",
    cg_rtol: float | None = None,
    cg_max_steps: int | None = None,
) -> AbstractLinearSolver:
    """The object for `linear_solver`, an object or one of the strings of
    `LINEAR_SOLVERS`, with PCG's `cg_rtol` and `cg_max_steps` where given (the keyword
    form of `reddeform_jax.solve`). A string that never uses PCG (``"cholesky"``) ignores
    them; an object without PCG refuses them."""
    if isinstance(linear_solver, str):
        if linear_solver not in LINEAR_SOLVERS:
            raise ValueError(
                f"linear_solver must be one of {tuple(LINEAR_SOLVERS)} or an "
                f"AbstractLinearSolver, got {linear_solver!r}"
            )
        solver = LINEAR_SOLVERS[linear_solver]()
        if isinstance(solver, Cholesky):
            return solver
    elif isinstance(linear_solver, AbstractLinearSolver):
        solver = linear_solver
    else:
        raise TypeError(
            "linear_solver must be a string or an AbstractLinearSolver, got "
            f"{type(linear_solver).__name__}"
        )
    given = {k: v for k, v in (("rtol", cg_rtol), ("max_steps", cg_max_steps)) if v is not None}
    if not given:
        return solver
    if isinstance(solver, CG):
        return dataclasses.replace(solver, **given)
    if isinstance(solver, Auto):
        return dataclasses.replace(solver, cg=dataclasses.replace(solver.cg, **given))
    names = ", ".join(f"cg_{k}" for k in given)
    raise ValueError(f"{names} given, but {type(solver).__name__} does not use CG")


def LinearSolverConfig(  # noqa: N802 - the older name of these objects, kept as an alias
    method: str = "auto",
    cg_rtol: float = 1e-3,
    cg_max_steps: int = 300,
    dense_max_nodes: int = 64,
    max_clusters: int = 256,
) -> AbstractLinearSolver:
    """The linear solver written as its former configuration: `method` ``"cg"``,
    ``"cholesky"`` or ``"auto"``, with PCG's tolerance, iteration cap and coarse size."""
    cg = CG(cg_rtol, cg_max_steps, max_clusters)
    if method == "auto":
        return Auto(dense_max_nodes, cg)
    if method == "cg":
        return cg
    if method == "cholesky":
        return Cholesky()
    raise ValueError(f"method must be one of {tuple(LINEAR_SOLVERS)}, got {method!r}")
