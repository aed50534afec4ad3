"""What tests, benchmarks and advanced users reach for below the public surface: the
solver's problem and its linear algebra, the aliases of energies and solvers, the terms
(the energy's pair terms, point terms such as the handles), the binding and the set-up
cache. Names here are kept stable between releases more loosely than those of
`reddeform_jax`; modules not re-exported here may move without notice."""

from ._energy.registry import as_energy as as_energy
from ._geometry.correspondence import (
    Correspondences as Correspondences,
    closest_points as closest_points,
)
from ._geometry.neighbours import nearest_nodes as nearest_nodes
from ._geometry.rigid import (
    matrix_to_quat_wxyz as matrix_to_quat_wxyz,
    quat_wxyz_to_matrix as quat_wxyz_to_matrix,
    skew as skew,
)
from ._geometry.static import StaticArray as StaticArray
from ._io.scan import Scan as Scan, as_scan as as_scan, load_scan as load_scan
from ._linear.cg import (
    LinearSolverConfig as LinearSolverConfig,
    block_jacobi as block_jacobi,
    normal_preconditioner as normal_preconditioner,
    pcg as pcg,
    rotated_preconditioner as rotated_preconditioner,
    solve_normal as solve_normal,
)
from ._linear.coarse import Clusters as Clusters, CoarseLevel as CoarseLevel
from ._linear.jacobian import (
    BlockJacobian as BlockJacobian,
    curvature as curvature,
    pair_jacobian_blocks as pair_jacobian_blocks,
)
from ._linear.linear_solvers import as_linear_solver as as_linear_solver
from ._solvers.common import SolverOptions as SolverOptions
from ._solvers.problem import (
    Problem as Problem,
    chart as chart,
    sum_squares as sum_squares,
    without_free_motions as without_free_motions,
)
from ._solvers.solve import SETUP_CACHE as SETUP_CACHE, as_solver as as_solver
from ._terms.handles import (
    CliquePairs as CliquePairs,
    HandleGram as HandleGram,
    Handles as Handles,
    constraint_residuals as constraint_residuals,
    fitted_start as fitted_start,
)
from ._terms.pairs import PairJacobian as PairJacobian, PairTerm as PairTerm
from ._terms.points import PointJacobian as PointJacobian, PointTerm as PointTerm
from ._terms.term import (
    AbstractTerm as AbstractTerm,
    AbstractTermJacobian as AbstractTermJacobian,
    RotatedGram as RotatedGram,
)
from ._weights.binding import needed_support as needed_support
from ._weights.families import bind as bind, support_size as support_size
from ._weights.family import safe_norm as safe_norm, smooth_cutoff as smooth_cutoff
