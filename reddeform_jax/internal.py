"""What tests, benchmarks and advanced users reach for below the public surface: the
solver's problem and its linear algebra, the handle term, the binding and the
set-up cache. Names here are kept stable between releases more loosely than those of
`reddeform_jax`; modules not re-exported here may move without notice."""

from ._geometry.neighbours import nearest_nodes as nearest_nodes
from ._geometry.rigid import (
    matrix_to_quat_wxyz as matrix_to_quat_wxyz,
    quat_wxyz_to_matrix as quat_wxyz_to_matrix,
    skew as skew,
)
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
from ._solvers.problem import (
    Problem as Problem,
    chart as chart,
    sum_squares as sum_squares,
    without_free_motions as without_free_motions,
)
from ._solvers.solve import SETUP_CACHE as SETUP_CACHE
from ._terms.handles import (
    CliquePairs as CliquePairs,
    HandleGram as HandleGram,
    Handles as Handles,
    constraint_residuals as constraint_residuals,
    fitted_start as fitted_start,
)
from ._weights.binding import needed_support as needed_support
from ._weights.families import bind as bind, support_size as support_size
from ._weights.family import safe_norm as safe_norm, smooth_cutoff as smooth_cutoff
