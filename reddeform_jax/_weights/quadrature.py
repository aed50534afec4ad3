"""Quadrature rules for the energies' weighting densities: points -> moments (design.md §3).

Every rule turns the densities of an energy into weighted sample points and then into
moments with `moments_from_samples`; since the pair-residual identity holds exactly for any
measure, quadrature and closed forms share one code path. A rule answers two questions:

- `node_density(model)`: moments of ``w_k`` for every node (eq. 7; eq. 3-4 cells);
- `product_density(model, j, k)`: moments of ``w_j w_k`` per term (eq. 6, pair weights).

Rules:

| rule | points | exact for the quadratic integrand |
| --- | --- | --- |
| `GaussHermite(order)` | tensor Gauss-Hermite, Gaussian proposal | `gaussian`, order >= 2 |
| `BoxRule(order)` | tensor Gauss-Legendre on cells / box intersections | `cells`, order >= 2 |
| `MonteCarlo(num_samples, seed, spread)` | seeded importance sampling | never: ~ N^-1/2 |
| `PointSet(points, weights)` | the user's points, e.g. inside a mesh | the "shape-aware" energy |
| `PointSet.from_mesh(vertices, faces)` | a mesh's vertices, area-weighted | the surface energy |

The Gaussian proposal of a node uses its family's scale ``r_j``
(`AbstractWeightFamily.proposal_scale`: the weight's own standard deviation, ``sigma`` for
`gaussian`, ``h/sqrt(15)`` for `wendland`, ``h/sqrt(3)`` for `cells`, ``0.31 (K+1)^{1/3}
sigma`` for `embedded`), and that of a product the Gaussian-product formula of
`reddeform_jax._weights.gaussian` applied to these scales. Rules ask the family, never its
name, which integrands they integrate exactly.

Cost: O(terms x points per term). `embedded` weights (Sumner's ``d_max(x)``, the distance to
the (K+1)-th nearest node) are not integrable over R^3 (on the outer nodes they decay only like
``|x|^-2``), so only `PointSet` integrates them.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._geometry.geodesic import check_faces, vertex_areas
from .._geometry.neighbours import nearest_nodes
from .._geometry.validate import check_points
from .binding import bind
from .density import Density, _safe_divide, moments_from_samples, safe_cholesky


def family_weight(model, x: Float[Array, "T S 3"], idx) -> Float[Array, "T S"]:
    """Un-normalised ``w_idx[t](x[t, s])`` of the model's weight family (not truncated to K
    nearest nodes, except as `embedded`'s definition itself requires)."""
    fam = model.family
    if fam.extra_lookup:
        # Sumner's d_max at each sample: nodes outside the K nearest of x are at least
        # d_max away, so no explicit membership test is needed.
        n = model.num_nodes
        k = min(model.k_support, n)
        flat = x.reshape(-1, 3)
        near = nearest_nodes(model.nodes, flat, min(k + fam.extra_lookup, n))
        far = near[:, -1]
        d_max = fam.reach(flat, model.nodes[far], model.sigma[far], k == n)
        return fam.weight(x - model.nodes[idx][:, None, :], d_max.reshape(x.shape[:2]))
    return fam.weight(x - model.nodes[idx][:, None, :], model.sigma[idx][:, None])


def _proposal_scale(model) -> Float[Array, " n"]:
    return model.family.proposal_scale(model.sigma, min(model.k_support, model.num_nodes))


def _product_proposal(model, j, k):
    r = _proposal_scale(model)
    vj, vk = r[j] ** 2, r[k] ** 2
    v = vj + vk
    centre = (vk[:, None] * model.nodes[j] + vj[:, None] * model.nodes[k]) / v[:, None]
    return centre, r[j] * r[k] / jnp.sqrt(v)


class AbstractQuadrature(eqx.Module):
    """A quadrature rule for the energies' densities (see the module docstring)."""

    @abc.abstractmethod
    def node_density(self, model) -> Density:
        """Moments of ``w_k`` for every node k: `(n,)` terms."""

    @abc.abstractmethod
    def product_density(self, model, j: np.ndarray, k: np.ndarray) -> Density:
        """Moments of ``w_j w_k`` for each term ``(j[t], k[t])``."""

    def check_family(self, family) -> None:
        """Raise `ValueError` if the rule cannot integrate this weight family."""

    def exact_for(self, family) -> bool:
        """Whether the rule integrates the quadratic integrand exactly for this family (the
        family answers, `AbstractWeightFamily.quadrature_exact`)."""
        return family.quadrature_exact(self)


class _GaussianProposalRule(AbstractQuadrature):
    """Importance quadrature ``int rho f = E_q[(rho/q) f]`` under ``q = N(c, r^2 I)``."""

    @abc.abstractmethod
    def _standard_points(self, num_terms: int, salt: int, dtype):
        """Standard-normal points ``z`` `(T or 1, S, 3)` and weights ``a`` `(S,)` with
        ``E_N(0,I)[f] ~ sum_s a_s f(z_s)``."""

    def _samples(self, centre, r, num_terms, salt):
        z, a = self._standard_points(num_terms, salt, centre.dtype)
        x = centre[:, None, :] + r[:, None, None] * z
        # 1/q(x) = (2 pi r^2)^{3/2} exp(|z|^2 / 2)
        inv_q = (2.0 * jnp.pi) ** 1.5 * r[:, None] ** 3 * jnp.exp(0.5 * jnp.sum(z**2, axis=-1))
        return x, a * inv_q

    def node_density(self, model) -> Density:
        n = model.num_nodes
        x, base = self._samples(model.nodes, self._scale(model), n, 0)
        return moments_from_samples(x, base * family_weight(model, x, np.arange(n)))

    def product_density(self, model, j, k) -> Density:
        centre, r = _product_proposal(model, j, k)
        x, base = self._samples(centre, r * self._spread(), len(j), 1)
        rho = family_weight(model, x, j) * family_weight(model, x, k)
        return moments_from_samples(x, base * rho)

    def _scale(self, model):
        return _proposal_scale(model) * self._spread()

    def _spread(self) -> float:
        return 1.0

    def check_family(self, family):
        if family.cells:
            raise ValueError(
                f"{type(self).__name__} does not integrate {family.name!r} weights (indicator "
                "functions); use BoxRule, MonteCarlo or PointSet"
            )
        _check_integrable(self, family)


class GaussHermite(_GaussianProposalRule):
    """Tensor Gauss-Hermite rule with ``order^3`` points per term.

    For `gaussian` weights the proposal is the density's own Gaussian, so the ratio
    ``rho / q`` is constant and the rule is exact for the quadratic integrand when
    ``order >= 2`` (analytic = quadrature to round-off). For other smooth families it is
    an approximation that improves with ``order``.
    """

    order: int = eqx.field(static=True, default=3)

    def __check_init__(self):
        if not (isinstance(self.order, int) and self.order >= 1):
            raise ValueError(f"GaussHermite order must be a positive integer, got {self.order!r}")

    def _standard_points(self, num_terms, salt, dtype):
        z1, w1 = np.polynomial.hermite_e.hermegauss(self.order)
        w1 = w1 / np.sqrt(2.0 * np.pi)
        grid = np.stack(np.meshgrid(z1, z1, z1, indexing="ij"), -1).reshape(-1, 3)
        a = np.einsum("i,j,k->ijk", w1, w1, w1).reshape(-1)
        return jnp.asarray(grid[None], dtype), jnp.asarray(a, dtype)


class MonteCarlo(_GaussianProposalRule):
    """Seeded Monte Carlo: ``num_samples`` independent normal draws per term, importance
    weighted under a Gaussian proposal ``spread`` times wider than the density's scale
    (``spread > 1/sqrt(2)`` keeps the weights' variance finite for Gaussians). Works for
    every weight family; the error shrinks like ``num_samples^-1/2``; deterministic for a seed.
    """

    num_samples: int = eqx.field(static=True, default=512)
    seed: int = eqx.field(static=True, default=0)
    spread: float = eqx.field(static=True, default=1.5)

    def __check_init__(self):
        if not (isinstance(self.num_samples, int) and self.num_samples >= 1):
            raise ValueError(f"num_samples must be a positive integer, got {self.num_samples!r}")
        if not self.spread > 0:
            raise ValueError(f"spread must be positive, got {self.spread!r}")

    def _spread(self):
        return self.spread

    def _standard_points(self, num_terms, salt, dtype):
        key = jax.random.fold_in(jax.random.key(self.seed), salt)
        z = jax.random.normal(key, (num_terms, self.num_samples, 3), dtype)
        return z, jnp.full((self.num_samples,), 1.0 / self.num_samples, dtype)

    def check_family(self, family):
        _check_integrable(self, family)


def _check_integrable(rule, family):
    if not family.integrable:
        raise ValueError(
            f"{type(rule).__name__} integrates over all of R^3, where {family.name!r} weights "
            "are not integrable (for 'embedded': beyond the outermost nodes d_max grows with "
            "|x| and w_j decays only like |x|^-2); use PointSet with samples of the shape"
        )


class BoxRule(AbstractQuadrature):
    """Tensor Gauss-Legendre rule with ``order^3`` points on each cell (node densities) or
    on the intersection box of two cells (products): the exact rule for `cells` weights
    (indicators are constant on the box; ``order >= 2`` integrates quadratics exactly)."""

    order: int = eqx.field(static=True, default=2)

    def __check_init__(self):
        if not (isinstance(self.order, int) and self.order >= 1):
            raise ValueError(f"BoxRule order must be a positive integer, got {self.order!r}")

    def _on_boxes(self, centre, half):
        xi, w = np.polynomial.legendre.leggauss(self.order)
        grid = np.stack(np.meshgrid(xi, xi, xi, indexing="ij"), -1).reshape(-1, 3)
        a = jnp.asarray(np.einsum("i,j,k->ijk", w, w, w).reshape(-1), centre.dtype)
        x = centre[:, None, :] + half[:, None, :] * jnp.asarray(grid, centre.dtype)
        return x, a[None, :] * jnp.prod(half, axis=-1)[:, None]

    def node_density(self, model):
        n = model.num_nodes
        half = jnp.broadcast_to(model.sigma[:, None], (n, 3))
        x, base = self._on_boxes(model.nodes, half)
        return moments_from_samples(x, base * family_weight(model, x, np.arange(n)))

    def product_density(self, model, j, k):
        g, h = model.nodes, model.sigma
        lo = jnp.maximum(g[j] - h[j][:, None], g[k] - h[k][:, None])
        hi = jnp.minimum(g[j] + h[j][:, None], g[k] + h[k][:, None])
        x, base = self._on_boxes(0.5 * (lo + hi), 0.5 * jnp.maximum(hi - lo, 0.0))
        rho = family_weight(model, x, j) * family_weight(model, x, k)
        return moments_from_samples(x, base * rho)

    def check_family(self, family):
        if not family.cells:
            raise ValueError(
                f"BoxRule integrates 'cells' weights only, not {family.name!r}; use "
                "GaussHermite (gaussian), MonteCarlo or PointSet"
            )


class PointSet(AbstractQuadrature):
    """A user-given point set with weights, e.g. samples inside a mesh with their volumes:
    ``int rho f ~ sum_i weights_i rho(points_i) f(points_i)``.

    Restricting the densities to these points is the "shape-aware" energy: it penalises
    differences only where there is material. Each point sees the nodes the model binds
    it to (its ``model.k_support`` nearest in space, or along the surface for a geodesic
    model: `ReducedModel.support`), so the cost is O(M K^2) plus the
    nearest-node search (a KD-tree, on the host also inside a trace); terms whose nodes
    share no point get zero mass.

    **Fields:** `points` `(M, 3)`, `weights` `(M,)` (non-negative).
    """

    points: Float[Array, "M 3"]
    weights: Float[Array, " M"]

    def __init__(self, points, weights=None):
        points = jnp.asarray(points)
        if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
            raise ValueError(f"points must have shape (M, 3) with M > 0, got {points.shape}")
        if weights is None:
            weights = jnp.ones(points.shape[0], points.dtype)
        weights = jnp.asarray(weights, points.dtype)
        if weights.shape != (points.shape[0],):
            raise ValueError(f"weights must have shape ({points.shape[0]},), got {weights.shape}")
        if not isinstance(weights, jax.core.Tracer) and not bool(jnp.all(weights >= 0)):
            raise ValueError("weights must be non-negative")
        self.points = points
        self.weights = weights

    @classmethod
    def from_mesh(cls, vertices, faces=None) -> PointSet:
        """The surface of a mesh: its vertices `(N, 3)`, each weighted by its share of the
        area (a third of the area of each triangle of `faces` `(F, 3)` it belongs to,
        over the whole area), so that ``sum_i weights_i f(v_i)`` is the mean of ``f``
        over the surface to first order, whatever the mesh's units. Without faces, or
        where every triangle is degenerate, the weights are uniform (a point cloud).
        Vertices that no face uses get weight 0.

        With it, an energy integrates its densities over the surface alone: ``(j, k)``
        terms measure the nodes' disagreement where the shape is, and a pair of nodes
        that no vertex binds to both drops out (a geodesic model's vertices bind along
        the surface). On the libigl suite's meshes this brings the full solve's ARAP
        energy closer to libigl's than the closed form of the whole space does.
        """
        check_points(vertices, "vertices")
        points = np.asarray(vertices, dtype=np.float64)  # the areas in full precision
        tri = check_faces(faces, len(points))
        weights = vertex_areas(points, tri) if len(tri) else np.zeros(len(points))
        if not weights.sum() > 0:
            weights = np.ones(len(points))
        return cls(points, weights / weights.sum())

    def _binding(self, model):
        indices, surface = model.support(self.points)
        b = bind(model.family, model.nodes, model.sigma, self.points, model.slots, indices,
                 surface)  # fmt: skip
        return b.indices, b.weights * b.raw_sum[:, None]

    def node_density(self, model):
        idx, w = self._binding(model)
        val = self.weights[:, None] * w
        x = jnp.broadcast_to(self.points[:, None, :], idx.shape + (3,))
        return _segment_moments(val.reshape(-1), x.reshape(-1, 3), idx.reshape(-1), model.num_nodes)

    def product_density(self, model, j, k):
        idx, w = self._binding(model)
        n = model.num_nodes
        a, b = np.triu_indices(idx.shape[1])
        na, nb = idx[:, a], idx[:, b]
        kdt = jnp.int64 if n * n >= 2**31 else jnp.int32  # n >= 46341 needs x64
        key = jnp.minimum(na, nb).astype(kdt) * n + jnp.maximum(na, nb).astype(kdt)
        term_key = np.minimum(j, k).astype(np.int64) * n + np.maximum(j, k)
        order = np.argsort(term_key, kind="stable")
        sorted_key = jnp.asarray(term_key[order], key.dtype)
        pos = jnp.clip(jnp.searchsorted(sorted_key, key), 0, len(j) - 1)
        hit = sorted_key[pos] == key
        term = jnp.where(hit, jnp.asarray(order)[pos], len(j))  # misses go to a dump bucket
        val = self.weights[:, None] * w[:, a] * w[:, b]
        x = jnp.broadcast_to(self.points[:, None, :], term.shape + (3,))
        d = _segment_moments(val.reshape(-1), x.reshape(-1, 3), term.reshape(-1), len(j) + 1)
        return Density(*(f[: len(j)] for f in d))


def _segment_moments(val, x, seg, num) -> Density:
    """Moments of ``sum_i val_i delta(x - x_i)`` grouped by ``seg`` into ``num`` terms."""
    mass = jax.ops.segment_sum(val, seg, num)
    mean = _safe_divide(jax.ops.segment_sum(val[:, None] * x, seg, num), mass[:, None])
    d = x - mean[seg]
    second = jax.ops.segment_sum(val[:, None, None] * d[:, :, None] * d[:, None, :], seg, num)
    cov = _safe_divide(second, mass[:, None, None])
    ulp = jnp.finfo(x.dtype).eps * jnp.max(jnp.abs(x))
    return Density(mass, mean, cov, safe_cholesky(cov, jax.lax.stop_gradient((100.0 * ulp) ** 2)))


def default_quadrature(family) -> AbstractQuadrature | None:
    """The default rule of a family (`AbstractWeightFamily.default_quadrature`): exact for
    the quadratic integrand where one exists (untapered `gaussian`: `GaussHermite(3)`,
    `cells`: `BoxRule(2)`), `GaussHermite(3)` for the tapered Gaussian, `MonteCarlo(512,
    seed=0)` for `wendland` and other integrable families, and none for `embedded` (its
    weights are integrable only over a shape: pass a `PointSet`)."""
    return family.default_quadrature()
