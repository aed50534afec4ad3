"""The benchmarks' shared ARAP spokes energy (`benchmarks._common`): zero for a rigid
motion, exactly ``(s - 1)^2`` for a uniform scaling by ``s`` (the best rotation per vertex
is then the identity, whatever the edge weights), and its per-vertex shares sum to it and
sit where a local bump is."""

import numpy as np
import pytest

from benchmarks import _common as C

trimesh = pytest.importorskip("trimesh")


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=3)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_rigid_motion_costs_nothing(sphere):
    v, f = sphere
    moved = v @ _rotation(0).T + np.array([0.3, -1.0, 2.0])
    assert C.arap_spokes_energy(v, moved, f) < 1e-24


@pytest.mark.parametrize("s", [0.8, 1.1, 1.5])
def test_uniform_scaling_closed_form(sphere, s):
    v, f = sphere
    moved = s * v @ _rotation(1).T
    assert C.arap_spokes_energy(v, moved, f) == pytest.approx((s - 1.0) ** 2, rel=1e-10)


def test_per_vertex_shares_sum_and_locate(sphere):
    v, f = sphere
    bump = v.copy()
    near = np.linalg.norm(v - v[0], axis=1) < 0.3
    bump[near] *= 1.0 + 0.2 * (1.0 - np.linalg.norm(v[near] - v[0], axis=1) / 0.3)[:, None]
    share = C.arap_spokes_energy_per_vertex(v, bump, f)
    assert share.shape == (len(v),) and np.all(share >= 0)
    assert share.sum() == pytest.approx(C.arap_spokes_energy(v, bump, f), rel=1e-12)
    # The energy sits on the bump and its rim: nothing far from it.
    far = np.linalg.norm(v - v[0], axis=1) > 0.6
    assert share[far].max() < 1e-20 < share[near].sum()
