"""The reduced deformable model: nodes, their weights, and the energy graph."""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.spatial
from jaxtyping import Array, Float

from .._geometry import geodesic as _geodesic, graph as _graph, sampling as _sampling
from .._geometry.neighbours import nearest_nodes
from .._geometry.static import StaticArray
from .._geometry.triangles import FaceSearch, LastQuery
from .._geometry.validate import check_choice, check_points, check_positive_int, is_traced
from .._weights.binding import (
    Binding,
    SurfaceSupport,
    bind,
    compacted,
    face_node_sets,
    has_ball_support,
    needed_support,
    support_size,
)
from .._weights.family import AbstractWeightFamily
from .._weights.registry import resolve_family

SAMPLINGS = ("farthest_point", "voxel")


class DisconnectedGraphWarning(UserWarning):
    """The energy graph has several components: the energy cannot couple them, so each
    component can move rigidly on its own (extra null space) unless handles pin it."""


class SupportBudgetWarning(UserWarning):
    """Some points are reached by more nodes than the model binds (`k_support`): their
    weights are cut to the K nearest nodes, so the blend may jump there."""


# K when the family's supports are not balls (the nearest-node families) and none is given.
DEFAULT_K_SUPPORT = 8


class PrecisionWarning(UserWarning):
    """The points' coordinates are so large against the shape's extent that their dtype
    resolves the shape coarsely (float32 far from the origin): every result is as coarse,
    however well the solve converges."""


# `PrecisionWarning` when one ulp of the coordinates exceeds this share of the extent.
RESOLUTION = 1e-4


def _check_resolution(points: np.ndarray, dtype, stacklevel: int = 3) -> None:
    extent = float(np.linalg.norm(points.max(0) - points.min(0)))
    ulp = float(np.spacing(np.asarray(np.abs(points).max(), dtype=dtype)))
    if extent > 0 and ulp > RESOLUTION * extent:
        warnings.warn(
            f"{np.dtype(dtype).name} coordinates of size {np.abs(points).max():.3g} resolve "
            f"only {ulp:.3g}, {ulp / extent:.1e} of the shape's extent {extent:.3g}: "
            "results are no more accurate; centre the points or use float64 "
            "(jax.config.update('jax_enable_x64', True))",
            PrecisionWarning,
            stacklevel=stacklevel,
        )


class _Surface:
    """What a geodesic model binds through (static, hashed once): the surface's distinct
    vertices `(V, 3)` and each one's nodes `(V, k)`, nearest along the surface first, and
    for a mesh its faces `(F, 3)` with their node sets (`face_node_sets`: `(F, U)` and
    which corners hold them, `(F, U)` bits) and the search for a point's closest face.

    ``k`` is `reddeform_jax._weights.binding.support_size`: one more than K for `embedded`,
    whose ``d_max`` is the distance to the last of them, and for families with ball
    supports, whose binding checks the last one.
    """

    __slots__ = ("vertices", "support", "faces", "face_nodes", "face_held", "far",
                 "every_node_bound", "search", "_hash")  # fmt: skip

    def __init__(self, vertices: np.ndarray, support: np.ndarray, faces: np.ndarray,
                 k_support: int, num_nodes: int):  # fmt: skip
        self.vertices = StaticArray(vertices)
        self.support = StaticArray(support.astype(np.int32))
        self.faces = self.face_nodes = self.face_held = self.far = self.search = None
        self.every_node_bound = k_support >= num_nodes  # no node lies beyond a set
        if len(faces):
            self.faces = StaticArray(faces.astype(np.int32))
            nodes, held = face_node_sets(faces, support[:, :k_support], num_nodes)
            self.face_nodes, self.face_held = StaticArray(nodes), StaticArray(held)
            self.far = StaticArray(support[:, -1].astype(np.int32))
            self.search = FaceSearch(vertices, faces)
        self._hash = hash((self.vertices, self.support, self.faces))

    @property
    def slots(self) -> int | None:
        """``U``, the slots of a point on a mesh (None for a point cloud)."""
        return None if self.faces is None else self.face_nodes.array.shape[1]

    def bound_through_faces(self, points, dtype):
        """``points`` `(N, 3)` on a mesh: their nodes `(N, U)` and `SurfaceSupport`,
        concrete for concrete points; for traced ones, one host callback (`LastQuery`)
        answers the whole support, so that the program holds none of the face tables."""
        if not is_traced(points):
            with jax.ensure_compile_time_eval():
                return self._support_of(*self._host_support(np.asarray(points)), dtype)
        points = jax.lax.stop_gradient(points)
        u, lead = self.slots, points.shape[:-1]
        shapes = (jax.ShapeDtypeStruct(lead + (u,), jnp.int32),
                  jax.ShapeDtypeStruct(lead + (u,), jnp.uint8),
                  jax.ShapeDtypeStruct(lead + (3, 3), self.vertices.array.dtype),
                  jax.ShapeDtypeStruct(lead + (3,), jnp.int32))  # fmt: skip
        found = jax.pure_callback(LastQuery(self._host_support), shapes, points,
                                  vmap_method="expand_dims")  # fmt: skip
        return self._support_of(*found, dtype)

    def _host_support(self, points: np.ndarray) -> tuple[np.ndarray, ...]:
        """Host code: for points `(..., N, 3)`, the nodes `(..., N, U)` of their closest
        faces, which corners hold them `(..., N, U)` (bits), the corners `(..., N, 3, 3)` and
        the corners' far nodes `(..., N, 3)` (zeros where the family needs none)."""
        face = self.search(points.reshape(-1, 3)).reshape(points.shape[:-1])
        corner = self.faces.array[face]
        far = np.zeros(corner.shape, np.int32) if self.far is None else self.far.array[corner]
        return (self.face_nodes.array[face], self.face_held.array[face],
                self.vertices.array[corner], far)  # fmt: skip

    def _support_of(self, nodes, held, corners, far, dtype):
        surface = SurfaceSupport(jnp.asarray(held), jnp.asarray(corners, dtype),
                                 None if self.far is None else jnp.asarray(far),
                                 self.every_node_bound)  # fmt: skip
        return jnp.asarray(nodes), surface

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        return isinstance(other, _Surface) and (
            other is self
            or (self.vertices == other.vertices and self.support == other.support
                and self.faces == other.faces)
        )

    def __repr__(self):
        return f"surface(vertices={self.vertices.array.shape[0]})"


class ReducedModel(eqx.Module):
    """Nodes ``g_j`` with weight functions ``w_j`` and the graph of the energy.

    **Fields:**
    - `nodes`: `(n, 3)` node centres ``g_j`` (differentiable).
    - `sigma`: `(n,)` widths (differentiable): Gaussian standard deviation, Wendland support
      radius, the node spacing for `embedded` (whose weights use Sumner's ``d_max``), or the
      half edge of a cubic cell for `cells`.
    - `family`: the weight family, an `AbstractWeightFamily` (static, hashable; an alias
      of `WEIGHT_FAMILIES` given here is resolved to its family). `weight` is its name.
    - `k_support`: K, the number of nodes a point binds to (static): for families with
      ball supports, derived when the model is built so that every node reaching one of
      its points is bound.
    - `k_neighbors`: neighbours per node used to build the energy graph (static).
    - `num_components`: connected components of the energy graph (static; 1 is healthy).
    - `distance`: `"euclidean"` or `"geodesic"` (a model from `from_mesh` that follows the
      surface; see there for what changes).

    `pairs` `(P, 2)` (``j < k``, unique) is structure, kept static, so that `jax.grad` of a
    function of the model gives gradients for `nodes` and `sigma` alone.
    """

    nodes: Float[Array, "n 3"]
    sigma: Float[Array, " n"]
    _pairs: StaticArray = eqx.field(static=True)
    family: AbstractWeightFamily = eqx.field(static=True, converter=resolve_family)
    k_support: int = eqx.field(static=True)
    k_neighbors: int = eqx.field(static=True)
    num_components: int = eqx.field(static=True)
    _surface: _Surface | None = eqx.field(static=True, default=None)

    @property
    def pairs(self) -> np.ndarray:
        """`(P, 2)` int: the unique pairs ``j < k`` of the energy graph."""
        return self._pairs.array

    @property
    def weight(self) -> str:
        """The weight family's name (``"gaussian"``, ...); the family itself is `family`."""
        return self.family.name

    @property
    def distance(self) -> str:
        """`"geodesic"` when the binding follows a surface (`from_mesh`), else `"euclidean"`."""
        return "euclidean" if self._surface is None else "geodesic"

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
        weight: str | AbstractWeightFamily = "gaussian",
        k_support: int | None = None,
        k_neighbors: int = 8,
        seed=0,
        *,
        sampling: str = "farthest_point",
        width_scale: float = 1.0,
        sigma=None,
    ) -> ReducedModel:
        """Place ``num_nodes`` nodes on ``points`` `(N, 3)` and build weights and graph.

        **Arguments:**
        - `points`: `(N, 3)` float, typically mesh vertices. Nodes are chosen among them.
        - `num_nodes`: n, at most the number of distinct points.
        - `weight`: a weight family (`rd.Gaussian()`, `rd.Wendland()`, `rd.Embedded()`,
          `rd.Cells()` or any `AbstractWeightFamily`) or the alias of a built-in one,
          `"gaussian" | "wendland" | "embedded" | "cells"`.
        - `k_support`: K, the nodes each point binds to (sparse weights). `None`
          (default): for families with ball supports (the tapered Gaussian, Wendland) the
          largest number any of ``points`` needs, found by a KD-tree ball query, so that
          the blend is exactly the normalised sum over all nodes; for the others 8. A
          number is a budget: for ball supports, where it cannot hold every node reaching
          some of ``points``, those points' weights are cut to their K nearest nodes (the
          blend jumps there) and `SupportBudgetWarning` says how many and the K needed.
        - `k_neighbors`: each node is joined to this many nearest nodes; the graph is the
          symmetric union (``cells`` use face adjacency of the grid instead, the pairs that
          Botsch et al.'s ``w_jk`` does not make zero).
        - `seed`: picks the first farthest-point sample; the result is deterministic.
        - `sampling`: `"farthest_point"` (default) or `"voxel"` (one node per occupied voxel,
          at the input point nearest the voxel's centroid). ``cells`` always use the voxel
          grid and put each node at its cell's centre.
        - `width_scale`: multiplies the default widths.
        - `sigma`: explicit widths, a positive scalar or `(n,)`, overriding the rule.

        **Width rule** (`AbstractWeightFamily.default_width`). With ``s_j`` the mean
        distance from ``g_j`` to its three nearest other nodes: Gaussian ``sigma_j = s_j``;
        Wendland radius ``2.5 s_j``; embedded ``s_j`` (reported only); cells: half the
        cell edge. All times `width_scale`.

        Raises `ValueError` for bad shapes, NaN/inf, ``num_nodes`` outside
        ``1 .. #distinct points``, non-positive widths, or points left outside every node's
        support; warns with `DisconnectedGraphWarning` when the graph is disconnected.
        """
        family = resolve_family(weight)
        check_choice(sampling, "sampling", SAMPLINGS)
        checked = check_points(points, "points")
        pts = np.asarray(checked, dtype=np.float64)
        distinct = len(np.unique(pts, axis=0))
        check_positive_int(
            num_nodes, "num_nodes", upper=distinct, what="the number of distinct points"
        )
        if k_support is not None:
            check_positive_int(k_support, "k_support")
        check_positive_int(k_neighbors, "k_neighbors")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        if not (np.isfinite(width_scale) and width_scale > 0):
            raise ValueError(f"width_scale must be a positive number, got {width_scale!r}")

        if family.cells:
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
            widths = family.default_width(spacing) * width_scale

        return cls._assemble(
            checked, pts, nodes, widths, pairs, family, k_support, k_neighbors, sigma
        )

    @classmethod
    def from_mesh(
        cls,
        vertices,
        faces,
        num_nodes: int = 200,
        weight: str | AbstractWeightFamily = "gaussian",
        seed=0,
        *,
        distance: str = "geodesic",
        k_support: int | None = None,
        k_neighbors: int = 8,
        width_scale: float = 1.0,
        sigma=None,
        k_graph: int = 8,
    ) -> ReducedModel:
        """A model of the surface ``(vertices, faces)``, whose nodes, energy graph, widths
        and binding follow the surface, so that parts which touch in space but not along
        the surface (the tines of a fork, a limb resting on a body) are not coupled.

        **Arguments:**
        - `vertices`: `(N, 3)` float. Coincident vertices are welded (an unwelded STL is
          one surface, not F loose triangles).
        - `faces`: `(F, 3)` int, triangles indexing `vertices`; `None` or empty for a point
          cloud, whose symmetrised `k_graph`-nearest-neighbour graph stands in for the
          surface.
        - `distance`: `"geodesic"` (default) or `"euclidean"`, which gives exactly
          `from_points(vertices, ...)` (the faces are only checked).
        - the rest as in `from_points`. `weight="cells"` (a voxel grid) has no geodesic
          form: use `distance="euclidean"`.

        **What "geodesic" changes.** Distances are shortest-path lengths along the mesh
        (Dijkstra on its edges and the unfolded diagonals across them, limited in radius:
        see `reddeform_jax._geometry.geodesic` for that choice, its cost and its accuracy, 1.7%
        on average on a sphere):
        - nodes: farthest-point sampling in that distance, among the distinct vertices
          that faces use (the seed picks the first, as in `from_points`);
        - energy graph: each node joined to its `k_neighbors` nearest nodes along the
          surface, symmetric union;
        - widths: the rule of `from_points` with ``s_j`` the mean surface distance to the
          three nearest other nodes;
        - binding: a vertex binds to its K nodes nearest along the surface (stored with
          the model), with the weight family evaluated on the Euclidean offset
          ``x - g_j`` as everywhere else. Any other point binds through the face closest
          to it: to the union of the node sets of the face's three corners, each node's
          weight multiplied by the barycentric share (at the face's closest point) of
          the corners whose sets hold it, then normalised. At a vertex that is the
          vertex's own set, so a handle given by vertex positions binds exactly as that
          vertex; along the surface the blend is continuous (C1 inside each face, C0
          across its edges, where both faces give the same shares), so a denser copy of
          the mesh deforms without creases; off the surface it jumps only where the
          closest face does (the surface's medial axis). A point cloud (no faces) binds
          each point through its nearest vertex. `support` gives these nodes and shares
          to whatever binds points (`bind`, `rd.deform`, a solve's handles, a fit's
          sources). The closest face is found exactly on the host (`FaceSearch`; through
          a callback for traced points), per point on 2 cores: under 1 us for a vertex,
          about 8 us for a point on a face, 50-110 us for one 1% of the diagonal off
          the surface (the bunny and the armadillo).
        Keeping the weights Euclidean (and only their supports geodesic) keeps them
        differentiable in the points, nodes and widths, and keeps the energy's
        closed-form pair moments: the energy couples exactly the pairs of the geodesic
        graph, each with the moments of its two Gaussians in space. Across a gap, a
        node's Gaussian may still reach the other side, but no vertex there is bound to
        it and no pair joins it to nodes there.

        The surface's vertices, faces and node sets are kept with the model (static):
        ``(V, k)`` ints and ``(V, 3)`` floats, and per face its corners ``(F, 3)``, the
        union of their sets ``(F, U)`` (``U``: `slots`) and which corners hold each
        slot ``(F, U)`` (bits).

        Raises `ValueError` as `from_points` does, and for faces of the wrong shape,
        non-integer, NaN or out-of-range indices, or fewer nodes than the surface has
        connected components; a surface in several components (and vertices no face
        uses, bound through their nearest used vertex) is reported with a
        `DisconnectedGraphWarning` naming the count: nothing along the surface couples
        the components, and a vertex in a component holding fewer than K nodes fills its
        support with the Euclidean-nearest other nodes.
        """
        check_choice(distance, "distance", ("geodesic", "euclidean"))
        checked = check_points(vertices, "vertices")
        pts = np.asarray(checked, dtype=np.float64)
        tri = _geodesic.check_faces(faces, len(pts))
        if distance == "euclidean":
            return cls.from_points(
                checked, num_nodes, weight, k_support, k_neighbors, seed,
                width_scale=width_scale, sigma=sigma,
            )
        family = resolve_family(weight)
        if family.cells:
            raise ValueError(
                f"weight={family.name!r} (a voxel grid) has no geodesic form; use "
                "distance='euclidean'"
            )
        if k_support is not None:
            check_positive_int(k_support, "k_support")
        check_positive_int(k_neighbors, "k_neighbors")
        check_positive_int(k_graph, "k_graph")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        if not (np.isfinite(width_scale) and width_scale > 0):
            raise ValueError(f"width_scale must be a positive number, got {width_scale!r}")

        # The surface: distinct positions; with faces, only those the faces use.
        unique, inverse = np.unique(pts, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        if len(tri):
            used = np.zeros(len(unique), dtype=bool)
            used[inverse[tri].reshape(-1)] = True
            renumber = np.cumsum(used) - 1
            surface_pts = unique[used]
            surface_tri = renumber[inverse[tri]]
            graph = _geodesic.edge_graph(surface_pts, surface_tri)
            unused = int(np.sum(~used))
        else:
            surface_pts, surface_tri = unique, tri
            graph = _geodesic.knn_graph(surface_pts, k_graph)
            unused = 0
        check_positive_int(
            num_nodes, "num_nodes", upper=len(surface_pts),
            what="the number of distinct points on the surface",
        )
        parts, labels = _geodesic.components(graph)
        if num_nodes < parts:
            raise ValueError(
                f"the surface has {parts} connected components but num_nodes={num_nodes}: "
                "every component needs a node"
            )

        chosen, _ = _geodesic.farthest_point_sampling(graph, num_nodes, seed)
        nodes = surface_pts[chosen]
        n = len(nodes)
        kg = min(k_neighbors, n - 1) + 1  # a node finds itself first
        cover = float(np.max(_geodesic.voronoi(graph, chosen)[0]))

        def nearest_along(k, targets=None):
            radius = cover * max(2.0, np.sqrt(k)) if np.isfinite(cover) else np.inf
            return _geodesic.nearest_sources(graph, chosen, k, radius, targets)

        # The nodes' own nearest nodes (the graph, the widths) first; every vertex's
        # once K is known (with a given K, all at once: it is known now).
        k = max(kg, min(4, n))
        near = None
        if k_support is None:
            own, own_dist = nearest_along(k, chosen)
        else:
            k = max(k, support_size(family, k_support, n))
            near, dist = nearest_along(k)
            own, own_dist = near[chosen], dist[chosen]

        # Energy graph: each node's kg - 1 nearest others along the surface.
        rows = np.repeat(np.arange(n), kg - 1)
        cols = own[:, 1:kg].reshape(-1)
        ok = cols >= 0
        pairs = _graph.pairs_from_edges(rows[ok], cols[ok])

        # Widths: mean surface distance to the three nearest other nodes (Euclidean for a
        # node alone in its component).
        spacing = _node_spacing(nodes, pts)
        if n > 1:
            d3 = own_dist[:, 1:min(4, n)]
            has = np.isfinite(d3).all(axis=1)
            spacing[has] = d3[has].mean(axis=1)
        widths = _explicit_widths(family.default_width(spacing) * width_scale, sigma, n)

        # K: derived as in `from_points` (the Euclidean need, an upper bound of what the
        # surface binding needs, since a node no nearer in space is no nearer along the
        # surface); a given budget is taken as it is, since the surface leaves out, on
        # purpose, nodes that reach a vertex in space only. The table holds no node beyond
        # K for the budget check: nodes beyond the surface's K are not bound by design.
        if k_support is None:
            k_support = _derive_k_support(family, nodes, widths, pts, None)
        k_support = min(k_support, n)
        ks = min(k_support + family.extra_lookup, n)
        if near is None or ks > near.shape[1]:
            near, _ = nearest_along(ks)
        support = near[:, :ks]
        short = np.flatnonzero((support < 0).any(axis=1))
        if len(short):  # a component with fewer than ks nodes: fill from the nearest others
            _, by_space = scipy.spatial.cKDTree(nodes).query(surface_pts[short], k=ks)
            for row, fill in zip(short, np.asarray(by_space).reshape(len(short), ks)):
                have = support[row][support[row] >= 0]
                extra = [j for j in fill if j not in have][: ks - len(have)]
                support[row] = np.concatenate([have, extra])

        note = ""
        if parts > 1:
            sizes = np.sort(np.bincount(labels))[::-1]
            note = (
                f" (the surface has {parts} connected components, which nothing along it "
                f"couples, of {', '.join(map(str, sizes[:5]))}{', ...' if parts > 5 else ''}"
                " vertices)"
            )
        if unused:
            warnings.warn(
                f"{unused} of {len(unique)} distinct vertices are in no face; they bind "
                "through their nearest vertex on the surface",
                DisconnectedGraphWarning,
                stacklevel=2,
            )
        return cls._assemble(
            checked, pts, nodes, widths, pairs, family, k_support, k_neighbors, None,
            _Surface(surface_pts, support, surface_tri, min(k_support, n), n), note,
            derive=False,
        )

    @classmethod
    def _assemble(
        cls, checked, pts, nodes, widths, pairs, family, k_support, k_neighbors, sigma,
        surface=None, note="", derive=True,
    ) -> ReducedModel:
        """The model from its parts: explicit ``sigma``, checks, K, the binding of ``pts``."""
        widths = _explicit_widths(widths, sigma, len(nodes))
        if derive:
            k_support = _derive_k_support(family, nodes, widths, pts, k_support)
        dtype = checked.dtype
        _check_resolution(pts, dtype, stacklevel=4)
        components = _graph.connected_components(len(nodes), pairs)
        model = cls(
            jnp.asarray(nodes, dtype=dtype),
            jnp.asarray(widths, dtype=dtype),
            StaticArray(pairs),
            family,
            int(k_support),
            int(k_neighbors),
            components,
            surface,
        )
        with warnings.catch_warnings():  # a cut budget was reported above, once
            warnings.simplefilter("ignore", SupportBudgetWarning)
            model.bind(pts)  # refuses points outside every support
        if components > 1:
            warnings.warn(
                f"the energy graph has {components} connected components{note}; raise "
                "k_neighbors or expect each component to move rigidly on its own",
                DisconnectedGraphWarning,
                stacklevel=3,
            )
        return model

    def bind(self, points) -> Binding:
        """Sparse weights of ``points`` `(N, 3)`: see `Binding`.

        Outside a trace, points that no node supports raise `ValueError`, and points
        that more than `k_support` nodes reach (`Binding.dropped` positive: possible for
        points other than those the model was built on) warn with `SupportBudgetWarning`;
        inside one, the first raise at run time (`equinox.error_if`), never a silent NaN,
        and the second is the value `Binding.dropped`. A concrete binding of ball
        supports keeps only as many columns as some point has nodes of positive weight
        (`reddeform_jax._weights.binding.compacted`); a traced one has `slots`.
        """
        points = check_points(points, "points", dtype=self.nodes.dtype)
        indices, surface = self.support(points)
        b = bind(self.family, self.nodes, self.sigma, points, self.slots, indices, surface)
        if not (is_traced(b.raw_sum)):
            outside = np.flatnonzero(~(np.asarray(b.raw_sum) > 0))
            if len(outside):
                raise ValueError(
                    f"{len(outside)} of {points.shape[0]} points lie outside every node's "
                    f"support (first: index {outside[0]}); add nodes or widen sigma"
                )
            cut = np.flatnonzero(np.asarray(b.dropped) > 0)
            if len(cut):
                need = int(needed_support(self.family, self.nodes, self.sigma,
                                          np.asarray(points)[cut]).max())
                warnings.warn(
                    f"{len(cut)} of {points.shape[0]} points are reached by more than "
                    f"k_support={self.k_support} nodes (up to {need}; first: index "
                    f"{cut[0]}): their weights are cut to the nearest {self.k_support}, "
                    f"where the blend may jump; build the model with k_support >= {need}",
                    SupportBudgetWarning,
                    stacklevel=2,
                )
            return compacted(b) if has_ball_support(self.family) else b
        ok = jnp.all(b.raw_sum > 0)
        return eqx.error_if(b, ~ok, "some points lie outside every node's support")

    @property
    def slots(self) -> int:
        """How many nodes a bound point holds: `k_support`, or for a model of a mesh
        (`from_mesh` with faces) ``U``, the most nodes the union of a face's corners'
        sets holds (`support`)."""
        if self._surface is None or self._surface.slots is None:
            return self.k_support
        return self._surface.slots

    def support(self, points) -> tuple[Array, SurfaceSupport | None]:
        """The nodes that ``points`` `(N, 3)` bind to, and for a model of a mesh how each
        point shares them out: `(support_indices, None)`, or for a mesh ``(N, U)`` nodes
        (`slots`) and their `SurfaceSupport`. Pass both to
        `reddeform_jax._weights.binding.bind`, with ``k_support = slots``.

        A point on a mesh binds through its closest face: to the union of the node sets
        of the face's three corners, each node weighted by the share of the corners that
        hold it, interpolated barycentrically at the face's closest point. At a vertex
        that is the vertex's own set; along the surface it is continuous (on a shared
        edge both faces give the same shares), and off it, it jumps only where the
        closest face jumps (across the surface's medial axis). Concrete for concrete
        points (also inside a trace); traced points find their face by a host callback.
        """
        surface = self._surface
        if surface is None or surface.faces is None:
            return self.support_indices(points), None
        return surface.bound_through_faces(points, self.nodes.dtype)

    def support_indices(self, points) -> Array:
        """The nodes `(N, k)` int32 that ``points`` `(N, 3)` bind to, nearest first, with
        ``k = support_size(...)``: the ``indices`` argument of
        `reddeform_jax._weights.binding.bind`.

        Euclidean models: the k nearest nodes in space. Geodesic ones (`from_mesh`): for a
        point cloud, the node set of each point's nearest surface vertex; for a mesh, the
        ``(N, U)`` nodes of `support` (which also gives their shares). Concrete for
        concrete points (also inside a trace); traced points take a traced search.
        """
        if self._surface is None:
            k = support_size(self.family, self.k_support, self.num_nodes)
            return nearest_nodes(self.nodes, points, k)
        if self._surface.faces is not None:
            return self.support(points)[0]
        # The surface's table holds K nodes (and embedded's d_max node): no budget check.
        table = self._surface.support.array
        vertex = nearest_nodes(self._surface.vertices.array, points, 1)[:, 0]
        if is_traced(vertex):
            return jnp.asarray(table)[vertex]
        with jax.ensure_compile_time_eval():
            return jnp.asarray(table[np.asarray(vertex)])


def _explicit_widths(widths: np.ndarray, sigma, n: int) -> np.ndarray:
    """``sigma`` (a number or `(n,)`) where given, else ``widths``; checked positive."""
    if sigma is not None:
        try:
            given = np.asarray(sigma, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError(
                f"sigma must be a number or an array of numbers, got {sigma!r}"
            ) from None
        if given.shape not in ((), (n,)):
            raise ValueError(f"sigma must be a scalar or have shape ({n},), got {given.shape}")
        widths = np.broadcast_to(given, (n,)).copy()
    widths = np.asarray(widths, dtype=np.float64)
    if not np.all(np.isfinite(widths)) or np.any(widths <= 0):
        raise ValueError(f"widths (sigma) must be positive and finite; min is {widths.min():.3g}")
    return widths


def _derive_k_support(family, nodes, widths, points, k_support) -> int:
    """K for a model: for ball supports, the most nodes any of ``points`` needs (exact,
    `needed_support`), checked against a given budget; else the budget or the default."""
    n = len(nodes)
    if not has_ball_support(family):
        return min(DEFAULT_K_SUPPORT if k_support is None else k_support, n)
    need = needed_support(family, nodes, widths, points)
    most = int(need.max(initial=0))
    if k_support is None:
        return max(most, 1)
    if k_support < most:
        first = int(np.argmax(need > k_support))
        warnings.warn(
            f"k_support={k_support} is too small for these {family.name} weights: "
            f"{int(np.sum(need > k_support))} of {len(need)} points are reached by more "
            f"nodes (up to {most}; first: index {first}); their weights are cut to the "
            f"nearest {k_support}, where the blend jumps: pass k_support=None (derived) or "
            f"at least {most}",
            SupportBudgetWarning,
            stacklevel=4,
        )
    return min(k_support, n)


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
