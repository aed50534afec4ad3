"""The built-in demo: a bar bent by 90 degrees and twisted by 90 degrees.

`bar_scene` builds everything the demo needs: the mesh, the reduced model, and handles at
both end caps whose targets come from an exact bend-and-twist map (`bend_twist`); the demo
then solves for the node transforms with `rd.solve`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import TYPE_CHECKING

import numpy as np
import trimesh

if TYPE_CHECKING:
    from .._model.model import ReducedModel


@dataclasses.dataclass(frozen=True)
class BarScene:
    """A bar along x with handles at both ends.

    - `mesh`: the rest-pose bar.
    - `num_nodes`: the size of its reduced model, `model` (built on first use: a command
      whose solve program is stored never needs it).
    - `handle_indices`: `(L,)` vertex indices: the left end (held fixed) then the right end.
    - `targets`: `(L, 3)` where the handle vertices must go (the exact bend-and-twist map).
    - `bend`, `twist`: total angles in radians.
    """

    mesh: trimesh.Trimesh
    num_nodes: int
    handle_indices: np.ndarray
    targets: np.ndarray
    bend: float
    twist: float

    @functools.cached_property
    def model(self) -> ReducedModel:
        """The bar's reduced model: `ReducedModel.from_points` of its vertices."""
        from .._model.model import ReducedModel  # the library, loaded to build alone

        v = np.asarray(self.mesh.vertices)
        return ReducedModel.from_points(v, num_nodes=self.num_nodes, k_neighbors=8)

    @property
    def sources(self) -> np.ndarray:
        """`(L, 3)` the handle vertices in the rest pose."""
        return np.asarray(self.mesh.vertices)[self.handle_indices]


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    o, i = np.zeros_like(a), np.ones_like(a)
    rows = [np.stack([i, o, o], -1), np.stack([o, c, -s], -1), np.stack([o, s, c], -1)]
    return np.stack(rows, -2)


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    o, i = np.zeros_like(a), np.ones_like(a)
    rows = [np.stack([c, o, s], -1), np.stack([o, i, o], -1), np.stack([-s, o, c], -1)]
    return np.stack(rows, -2)


def bend_twist(points, length: float, x0: float, bend: float, twist: float):
    """The exact map of a bar along x starting at ``x0``: twist by ``twist * s`` about the
    axis, then bend the axis upwards into a circular arc (in the x-z plane) turning by
    ``bend * s``,
    where ``s`` in [0, 1] is the fraction of the length. Returns the mapped points `(N, 3)`
    and the local rotations `(N, 3, 3)`; ``s = 0`` is the identity."""
    p = np.asarray(points, dtype=np.float64)
    s = np.clip((p[:, 0] - x0) / length, 0.0, 1.0)
    theta, phi = bend * s, twist * s
    rot = _rot_y(-theta) @ _rot_x(phi)  # R_y(-theta) turns +x towards +z
    if abs(bend) > 1e-12:
        rho = length / bend
        axis = np.stack([x0 + rho * np.sin(theta), 0 * s, rho * (1 - np.cos(theta))], -1)
    else:
        axis = np.stack([p[:, 0], 0 * s, 0 * s], -1)
    offset = p * np.array([0.0, 1.0, 1.0])
    # Points beyond the ends (none on the bar itself) continue rigidly with the end.
    along = (p[:, 0] - x0) - s * length
    mapped = axis + np.einsum("nij,nj->ni", rot, offset + along[:, None] * np.array([1, 0, 0]))
    return mapped, rot


def bar_scene(
    *,
    length: float = 4.0,
    width: float = 0.6,
    edge: float = 0.1,
    num_nodes: int = 60,
    bend: float = np.pi / 2,
    twist: float = np.pi / 2,
    end_fraction: float = 0.005,
) -> BarScene:
    """The demo's bar (a subdivided box from `trimesh.creation`), its model and handles."""
    mesh = trimesh.creation.box(extents=(length, width, width)).subdivide_to_size(edge)
    v = np.asarray(mesh.vertices)
    x0 = float(v[:, 0].min())
    left = np.flatnonzero(v[:, 0] <= x0 + end_fraction * length)
    right = np.flatnonzero(v[:, 0] >= x0 + (1 - end_fraction) * length)
    handles = np.concatenate([left, right])
    targets, _ = bend_twist(v[handles], length, x0, bend, twist)
    return BarScene(mesh, num_nodes, handles, targets, float(bend), float(twist))

