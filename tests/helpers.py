"""Scenes that several test files share: small, deterministic and quick to build.

Each returns plain numpy or jax arrays and a `ReducedModel`; a test file wraps the one it
needs in a fixture of the scope it wants.
"""

import types

import jax.numpy as jnp
import numpy as np
import trimesh

import reddeform_jax as rd
from reddeform_jax.internal import bind


def box_points(extents, subdivisions: int) -> np.ndarray:
    """`(N, 3)` vertices of a box with the given `extents`, centred at the origin, after
    `subdivisions` rounds of 1-to-4 triangle subdivision."""
    mesh = trimesh.creation.box(extents=extents)
    for _ in range(subdivisions):
        mesh = mesh.subdivide()
    return np.asarray(mesh.vertices)


def lifted_bar_points(edge: float = 0.5):
    """The vertices of a 4 x 1 x 1 box subdivided to `edge`, its end caps' rows and their
    targets, the right cap lifted by 1 along z: ``(points (N, 3), ends (L,), targets (L, 3))``."""
    pts = np.asarray(trimesh.creation.box(extents=(4, 1, 1)).subdivide_to_size(edge).vertices)
    ends = np.flatnonzero(np.abs(pts[:, 0]) > 1.99)
    targets = pts[ends].copy()
    targets[pts[ends, 0] > 0, 2] += 1.0
    return pts, ends, targets


def lifted_bar(num_nodes: int = 20, weight=None):
    """`lifted_bar_points` at edge 0.5 as a model with its handles: ``(model, sources (L, 3),
    targets (L, 3))``. With 20 nodes its solves take the dense linear path. `weight`
    defaults to the model's default family."""
    pts, ends, targets = lifted_bar_points()
    extra = {} if weight is None else {"weight": weight}
    model = rd.ReducedModel.from_points(pts, num_nodes, **extra)
    return model, pts[ends], targets


def turned_bar(num_nodes: int = 80):
    """A 4 x 1 x 1 box subdivided three times, both ends (0.2 deep) as handles and the
    right end turned by 0.6 rad about z and raised by 0.5:
    ``(points (N, 3), model, sources (L, 3), targets (L, 3))``."""
    pts = box_points([4.0, 1.0, 1.0], 3)
    model = rd.ReducedModel.from_points(pts, num_nodes=num_nodes, seed=0)
    x = pts[:, 0]
    left, right = np.flatnonzero(x < x.min() + 0.2), np.flatnonzero(x > x.max() - 0.2)
    src = pts[np.r_[left, right]]
    c, s = np.cos(0.6), np.sin(0.6)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    tg = src.copy()
    tg[len(left):] = src[len(left):] @ turn.T + [0.0, 0.5, 0.0]
    return pts, model, src, tg


def scattered_handles(num_nodes: int, num_handles: int, spread: float):
    """Handle points scattered over a 3 x 1 x 1 box (subdivided twice), each pulled by a
    normal draw of scale `spread`, and a random pose of every node; the model is the
    untapered Gaussian bound to its 5 nearest nodes, which keeps autodiff checks quick.

    Returns ``(model, sources (L, 3), targets (L, 3), binding, pose)``, the same for the
    same arguments.
    """
    pts = box_points([3.0, 1.0, 1.0], 2)
    model = rd.ReducedModel.from_points(pts, num_nodes=num_nodes, k_support=5, k_neighbors=5,
                                        weight=rd.Gaussian(cutoff=None))  # fmt: skip
    rng = np.random.default_rng(0)
    sources = jnp.asarray(pts[rng.choice(len(pts), num_handles, replace=False)] + 0.01)
    targets = sources + jnp.asarray(rng.normal(size=sources.shape) * spread)
    binding = bind(model.family, model.nodes, model.sigma, sources, model.k_support)
    pose = random_pose(model.num_nodes, 0.6, rng)
    return model, sources, targets, binding, pose


def random_pose(num_nodes: int, scale: float, rng: np.random.Generator) -> rd.RigidTransforms:
    """Node transforms ``exp(xi)`` of identity, ``xi`` normal of scale `scale`, `(n, 6)`."""
    xi = jnp.asarray(rng.normal(size=(num_nodes, 6)) * scale)
    return rd.RigidTransforms.identity(num_nodes).retract_exp(xi)


def stand_in_solve(converged: bool = True, seen: dict | None = None):
    """A stand-in for `rd.solve` (for `monkeypatch.setattr(rd, "solve", ...)`): identity
    transforms after 7 steps, with every field the command line reads. The model it was
    called with goes to ``seen["model"]``."""

    def solve(model, sources, targets, energy="generalized", solver="gauss_newton", **kw):
        assert sources.shape == targets.shape and sources.shape[1] == 3
        if seen is not None:
            seen["model"] = model
        result = rd.RESULTS.successful if converged else rd.RESULTS.max_steps_reached
        return types.SimpleNamespace(
            transforms=rd.RigidTransforms.identity(model.num_nodes),
            converged=np.array(converged), num_steps=np.array(7), energy=np.array(0.5),
            max_handle_error=np.array(0.25), result=result,
            energy_terms={"deformation": np.array(0.25), "constraint": np.array(0.25)},
        )

    return solve
