"""The reduced deformable model: nodes, their weights, and the energy graph."""

from __future__ import annotations

import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import scipy.spatial
from jaxtyping import Array, Float

from . import _graph, _sampling
from ._validate import check_choice, check_points, check_positive_int, is_traced
from ._weights import WEIGHT_FAMILIES, Binding, bind

SAMPLINGS = ("farthest_point", "voxel")


class DisconnectedGraphWarning(UserWarning):
    """The energy graph has several components: the energy cannot couple them, so each
    component can move rigidly on its own (extra null space) unless handles pin it."""


class PrecisionWarning(UserWarning):
    """The points' coordinates are so large against the shape's extent that their dtype
    resolves the shape coarsely (float32 far from the origin): every result is as coarse,
    however well the solve converges."""


# `PrecisionWarning` when one ulp of the coordinates exceeds this share of the extent.
RESOLUTION = 1e-4


def _check_resolution(points: np.ndarray, dtype) -> None:
    extent = float(np.linalg.norm(points.max(0) - points.min(0)))
    ulp = float(np.spacing(np.asarray(np.abs(points).max(), dtype=dtype)))
    if extent > 0 and ulp > RESOLUTION * extent:
        warnings.warn(
            f"{np.dtype(dtype).name} coordinates of size {np.abs(points).max():.3g} resolve "
            f"only {ulp:.3g}, {ulp / extent:.1e} of the shape's extent {extent:.3g}: "
            "results are no more accurate; centre the points or use float64 "
            "(jax.config.update('jax_enable_x64', True))",
            PrecisionWarning,
            stacklevel=3,
        )


class _StaticArray:
    """A read-only numpy array usable as static pytree data (hashed once, by content)."""

    __slots__ = ("array", "_hash")

    def __init__(self, array: np.ndarray):
        self.array = np.array(array, copy=True)
        self.array.setflags(write=False)
        self._hash = hash((self.array.shape, self.array.tobytes()))

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        return isinstance(other, _StaticArray) and (
            other is self or (self._hash == other._hash and np.array_equal(self.array, other.array))
        )

    def __repr__(self):
        return f"pairs{self.array.shape}"


class ReducedModel(eqx.Module):
    """Nodes ``g_j`` with weight functions ``w_j`` and the graph of the energy.

    **Fields:**
    - `nodes`: `(n, 3)` node centres ``g_j`` (differentiable).
    - `sigma`: `(n,)` widths (differentiable): Gaussian standard deviation, Wendland support
      radius, the node spacing for `embedded` (whose weights use Sumner's ``d_max``), or the
      half edge of a cubic cell for `cells`.
    - `weight`: the weight family, one of `WEIGHT_FAMILIES` (static).
    - `k_support`: K, the number of nodes a point binds to (static).
    - `k_neighbors`: neighbours per node used to build the energy graph (static).
    - `num_components`: connected components of the energy graph (static; 1 is healthy).

    `pairs` `(P, 2)` (``j < k``, unique) is structure, kept static, so that `jax.grad` of a
    function of the model gives gradients for `nodes` and `sigma` alone.
    """

    nodes: Float[Array, "n 3"]
    sigma: Float[Array, " n"]
    _pairs: _StaticArray = eqx.field(static=True)
    weight: str = eqx.field(static=True)
    k_support: int = eqx.field(static=True)
    k_neighbors: int = eqx.field(static=True)
    num_components: int = eqx.field(static=True)

    @property
    def pairs(self) -> np.ndarray:
        """`(P, 2)` int: the unique pairs ``j < k`` of the energy graph."""
        return self._pairs.array

    @property
    def num_nodes(self) -> int:
        """n, the number of nodes (rows of `nodes`)."""
        return self.nodes.shape[0]

    @property
    def num_pairs(self) -> int:
        """P, the number of unique pairs ``j < k`` of the energy graph (rows of `pairs`)."""
        return self._pairs.array.shape[0]

    @classmethod
    def from_points(
        cls,
        points,
        num_nodes: int = 200,
        weight: str = "gaussian",
        k_support: int = 8,
        k_neighbors: int = 8,
        seed: int = 0,
        *,
        sampling: str = "farthest_point",
        width_scale: float = 1.0,
        sigma=None,
    ) -> ReducedModel:
        """Place ``num_nodes`` nodes on ``points`` `(N, 3)` and build weights and graph.

        **Arguments:**
        - `points`: `(N, 3)` float, typically mesh vertices. Nodes are chosen among them.
        - `num_nodes`: n, at most the number of distinct points.
        - `weight`: `"gaussian" | "wendland" | "embedded" | "cells"`.
        - `k_support`: nodes each point binds to (sparse weights).
        - `k_neighbors`: each node is joined to this many nearest nodes; the graph is the
          symmetric union (``cells`` use face adjacency of the grid instead, the pairs that
          Botsch et al.'s ``w_jk`` does not make zero).
        - `seed`: picks the first farthest-point sample; the result is deterministic.
        - `sampling`: `"farthest_point"` (default) or `"voxel"` (one node per occupied voxel,
          at the input point nearest the voxel's centroid). ``cells`` always use the voxel
          grid and put each node at its cell's centre.
        - `width_scale`: multiplies the default widths.
        - `sigma`: explicit widths, a positive scalar or `(n,)`, overriding the rule.

        **Width rule.** With ``s_j`` the mean distance from ``g_j`` to its three nearest
        other nodes: Gaussian ``sigma_j = s_j``; Wendland radius ``2.5 s_j``; embedded
        ``s_j`` (reported only); cells: half the cell edge. All times `width_scale`.

        Raises `ValueError` for bad shapes, NaN/inf, ``num_nodes`` outside
        ``1 .. #distinct points``, non-positive widths, or points left outside every node's
        support; warns with `DisconnectedGraphWarning` when the graph is disconnected.
        """
        check_choice(weight, "weight", WEIGHT_FAMILIES)
        check_choice(sampling, "sampling", SAMPLINGS)
        checked = check_points(points, "points")
        pts = np.asarray(checked, dtype=np.float64)
        distinct = len(np.unique(pts, axis=0))
        check_positive_int(
            num_nodes, "num_nodes", upper=distinct, what="the number of distinct points"
        )
        check_positive_int(k_support, "k_support")
        check_positive_int(k_neighbors, "k_neighbors")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        if not (np.isfinite(width_scale) and width_scale > 0):
            raise ValueError(f"width_scale must be a positive number, got {width_scale!r}")

        if weight == "cells":
            cells, nodes, edge = _sampling.voxel_cells(pts, num_nodes)
            pairs = _graph.face_adjacent_pairs(cells)
            widths = np.full(len(nodes), 0.5 * edge * width_scale)
        else:
            if sampling == "voxel":
                nodes = _voxel_nodes(pts, num_nodes)
            else:
                unique = np.unique(pts, axis=0)
                nodes = unique[_sampling.farthest_point_sampling(unique, num_nodes, seed)]
            pairs = _graph.knn_pairs(nodes, k_neighbors)
            spacing = _node_spacing(nodes, pts)
            widths = spacing * (2.5 if weight == "wendland" else 1.0) * width_scale

        if sigma is not None:
            try:
                given = np.asarray(sigma, dtype=np.float64)
            except (TypeError, ValueError):
                raise TypeError(
                    f"sigma must be a number or an array of numbers, got {sigma!r}"
                ) from None
            if given.shape not in ((), (len(nodes),)):
                raise ValueError(
                    f"sigma must be a scalar or have shape ({len(nodes)},), got {given.shape}"
                )
            widths = np.broadcast_to(given, (len(nodes),)).copy()
        if not np.all(np.isfinite(widths)) or np.any(widths <= 0):
            raise ValueError(
                f"widths (sigma) must be positive and finite; min is {widths.min():.3g}"
            )

        dtype = checked.dtype
        _check_resolution(pts, dtype)
        components = _graph.connected_components(len(nodes), pairs)
        model = cls(
            jnp.asarray(nodes, dtype=dtype),
            jnp.asarray(widths, dtype=dtype),
            _StaticArray(pairs),
            weight,
            int(k_support),
            int(k_neighbors),
            components,
        )
        model.bind(pts)  # refuses points outside every support
        if components > 1:
            warnings.warn(
                f"the energy graph has {components} connected components; raise k_neighbors "
                "or expect each component to move rigidly on its own",
                DisconnectedGraphWarning,
                stacklevel=2,
            )
        return model

    def bind(self, points) -> Binding:
        """Sparse weights of ``points`` `(N, 3)`: see `Binding`.

        Outside a trace, points that no node supports raise `ValueError`; inside one
        they raise at run time (`equinox.error_if`), never a silent NaN.
        """
        points = check_points(points, "points")
        b = bind(self.weight, self.nodes, self.sigma, points, self.k_support)
        if not (is_traced(b.raw_sum)):
            outside = np.flatnonzero(~(np.asarray(b.raw_sum) > 0))
            if len(outside):
                raise ValueError(
                    f"{len(outside)} of {points.shape[0]} points lie outside every node's "
                    f"support (first: index {outside[0]}); add nodes or widen sigma"
                )
            return b
        ok = jnp.all(b.raw_sum > 0)
        return eqx.error_if(b, ~ok, "some points lie outside every node's support")


def _node_spacing(nodes: np.ndarray, points: np.ndarray) -> np.ndarray:
    n = len(nodes)
    if n == 1:
        diag = float(np.linalg.norm(points.max(0) - points.min(0)))
        return np.array([diag if diag > 0 else 1.0])
    k = min(3, n - 1)
    d, _ = scipy.spatial.cKDTree(nodes).query(nodes, k=k + 1)
    return np.asarray(d)[:, 1:].reshape(n, k).mean(axis=1)


def _voxel_nodes(points: np.ndarray, num: int) -> np.ndarray:
    """One node per occupied voxel: the input point nearest the voxel's centroid."""
    _, _, edge = _sampling.voxel_cells(points, num)
    lo = points.min(axis=0)
    keys = np.floor((points - lo) / edge + 0.5).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((inverse.max() + 1, 3))
    np.add.at(sums, inverse, points)
    centroids = sums / np.bincount(inverse)[:, None]
    _, idx = scipy.spatial.cKDTree(points).query(centroids)
    return np.unique(points[idx], axis=0)
