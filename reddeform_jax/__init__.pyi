"""The public names of `reddeform_jax` and the modules that define them: what static
tools read, and what `__init__.py` loads on first use (`lazy_loader.attach_stub`)."""

from ._energy.abstract import AbstractEnergy as AbstractEnergy
from ._energy.botsch import Botsch as Botsch
from ._energy.energy import (
    energy as energy,
    energy_moments as energy_moments,
    energy_residuals as energy_residuals,
    overlap_neighbors as overlap_neighbors,
    support_table as support_table,
)
from ._energy.generalized import Generalized as Generalized
from ._energy.generalized_neighbor import GeneralizedNeighbor as GeneralizedNeighbor
from ._energy.registry import ENERGIES as ENERGIES
from ._energy.sumner import Sumner as Sumner
from ._geometry.compiled import compile_options as compile_options
from ._geometry.rigid import RigidTransforms as RigidTransforms, project_twist as project_twist
from ._linear.linear_solvers import (
    CG as CG,
    AbstractLinearSolver as AbstractLinearSolver,
    Auto as Auto,
    Cholesky as Cholesky,
)
from ._model.deform import deform as deform
from ._model.model import (
    DisconnectedGraphWarning as DisconnectedGraphWarning,
    PrecisionWarning as PrecisionWarning,
    ReducedModel as ReducedModel,
    SupportBudgetWarning as SupportBudgetWarning,
)
from ._solvers.common import AbstractSolver as AbstractSolver
from ._solvers.fit import FitResult as FitResult, fit as fit
from ._solvers.jaxopt_lm import JaxoptLM as JaxoptLM
from ._solvers.linearize_project import LinearizeProject as LinearizeProject
from ._solvers.optimistix_gn import (
    GaussNewton as GaussNewton,
    LevenbergMarquardt as LevenbergMarquardt,
)
from ._solvers.results import RESULTS as RESULTS
from ._solvers.solve import (
    SOLVERS as SOLVERS,
    PreparedSolve as PreparedSolve,
    Solution as Solution,
    default_constraint_weight as default_constraint_weight,
    prepare as prepare,
    solve as solve,
)
from ._weights.binding import Binding as Binding
from ._weights.cells import Cells as Cells
from ._weights.density import PairMoments as PairMoments, pair_residuals as pair_residuals
from ._weights.embedded import Embedded as Embedded
from ._weights.family import AbstractWeightFamily as AbstractWeightFamily
from ._weights.gaussian import Gaussian as Gaussian
from ._weights.quadrature import (
    AbstractQuadrature as AbstractQuadrature,
    BoxRule as BoxRule,
    GaussHermite as GaussHermite,
    MonteCarlo as MonteCarlo,
    PointSet as PointSet,
)
from ._weights.registry import WEIGHT_FAMILIES as WEIGHT_FAMILIES
from ._weights.wendland import Wendland as Wendland

__version__: str
