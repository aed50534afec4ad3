"""reddeform_jax: reduced deformable models in JAX (Chang 2007; Sumner et al. 2007;
Botsch et al. 2007)."""

from ._deform import deform as deform
from ._model import DisconnectedGraphWarning as DisconnectedGraphWarning
from ._model import ReducedModel as ReducedModel
from ._moments import PairMoments as PairMoments
from ._moments import pair_residuals as pair_residuals
from ._rigid import RigidTransforms as RigidTransforms
from ._rigid import project_twist as project_twist
from ._weights import WEIGHT_FAMILIES as WEIGHT_FAMILIES
from ._weights import Binding as Binding

__version__ = "0.1.0"
