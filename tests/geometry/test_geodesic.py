"""Surface-aware models (`ReducedModel.from_mesh`): distances along the surface, the
Euclidean equivalence, the tuning fork, and bad input."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from helpers import stand_in_solve

import reddeform_jax as rd
from reddeform_jax._geometry import geodesic as _geodesic


def voxel_surface(occupied, h):
    """The boundary of a union of cubes of edge ``h`` (``occupied[i, j, k]``): a welded,
    outward-oriented triangle mesh, every face an axis-aligned square cut in two."""
    occ = np.pad(np.asarray(occupied, bool), 1)
    quads = []
    for axis in range(3):
        for sign in (-1, 1):
            cells = np.argwhere(occ & ~np.roll(occ, -sign, axis=axis))
            base = cells.copy()
            base[:, axis] += sign > 0
            du, dv = np.eye(3, dtype=int)[(axis + 1) % 3], np.eye(3, dtype=int)[(axis + 2) % 3]
            corners = [base, base + du, base + du + dv, base + dv]
            quads.append(np.stack(corners[::-1] if sign < 0 else corners, axis=1))
    corners, inverse = np.unique(np.concatenate(quads).reshape(-1, 3), axis=0,
                                 return_inverse=True)
    q = inverse.reshape(-1, 4)
    return (corners - 1) * h, np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])


def tuning_fork():
    """Two tines 1.0 long, 0.05 thick, 0.1 apart, on a base x in [0, 0.25]; 0.05 deep."""
    occ = np.zeros((50, 2, 8), bool)
    occ[:10] = True  # base
    occ[10:, :, :2] = True  # lower tine, z in [0, 0.05]
    occ[10:, :, 6:] = True  # upper tine, z in [0.15, 0.2]
    return voxel_surface(occ, 0.025)


def grid(n=21, size=1.0):
    """A flat square ``n x n`` grid in z = 0, each square cut along one diagonal."""
    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n), indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _fork_lift(distance, num_nodes):
    v, f = tuning_fork()
    model = rd.ReducedModel.from_mesh(v, f, num_nodes=num_nodes, distance=distance)
    base = np.flatnonzero(v[:, 0] < 0.2)
    upper = np.flatnonzero((v[:, 0] > 1.2) & (v[:, 2] > 0.1))
    lower = np.flatnonzero((v[:, 0] > 1.2) & (v[:, 2] < 0.1))
    sources = v[np.concatenate([base, upper])]
    targets = sources.copy()
    targets[len(base):, 2] += 0.5
    sol = rd.solve(model, sources, targets)
    assert bool(np.all(sol.converged)) and float(sol.max_handle_error) < 1e-3
    moved = np.asarray(rd.deform(model, sol.transforms, v)) - v
    return np.linalg.norm(moved[upper], axis=1), np.linalg.norm(moved[lower], axis=1)


@pytest.mark.parametrize("distance", ["geodesic", "euclidean"])
@pytest.mark.slow
def test_fork_other_tine_stays_only_with_geodesic_distance(distance):
    lifted, other = _fork_lift(distance, 60)
    np.testing.assert_allclose(lifted, 0.5, atol=5e-3)
    if distance == "geodesic":
        assert other.max() < 0.05, other.max()  # measured 0.008 (60 nodes)
    else:
        assert other.min() > 0.4, other.min()  # measured 0.50


def test_fork_binding_and_graph_do_not_cross_the_gap():
    v, f = tuning_fork()
    model = rd.ReducedModel.from_mesh(v, f, num_nodes=60)
    g = np.asarray(model.nodes)
    on_tine = g[:, 0] > 0.5
    upper, lower = on_tine & (g[:, 2] > 0.1), on_tine & (g[:, 2] < 0.1)
    assert upper.any() and lower.any()
    p = model.pairs
    assert not np.any((upper[p[:, 0]] & lower[p[:, 1]]) | (lower[p[:, 0]] & upper[p[:, 1]]))
    tip = (v[:, 0] > 1.0) & (v[:, 2] < 0.1)
    idx = np.asarray(model.bind(v[tip]).indices)
    assert not upper[idx].any(), "lower-tine vertices bind to no upper-tine node"
    # The same model in Euclidean distance joins the tines across the gap.
    e = rd.ReducedModel.from_mesh(v, f, num_nodes=60, distance="euclidean")
    ge = np.asarray(e.nodes)
    up_e = (ge[:, 0] > 0.5) & (ge[:, 2] > 0.1)
    idx_e = np.asarray(e.bind(v[tip]).indices)
    assert up_e[idx_e].any()


def test_solve_binds_handles_through_the_model():
    v, f = tuning_fork()
    model = rd.ReducedModel.from_mesh(v, f, num_nodes=60)
    upper = np.flatnonzero((v[:, 0] > 1.2) & (v[:, 2] > 0.1))
    prepared = rd.prepare(model, v[upper])
    indices, _, _ = prepared.support
    table = np.asarray(model.support_indices(v[upper]))
    # Its slots are the positive ones of the model's surface support, then the budget
    # column; every row draws from its own row of that support.
    slots = prepared.problem.handles.binding.indices.shape[1]
    got = np.asarray(indices)
    assert got.shape[1] == slots + table.shape[1] - model.slots
    np.testing.assert_array_equal(got[:, slots:], table[:, model.slots:])
    assert all(set(a) <= set(b) for a, b in zip(got[:, :slots], table[:, : model.slots]))
    w = np.asarray(prepared.problem.handles.binding.weights)
    positive = np.asarray(model.bind(v[upper]).weights) > 0
    assert np.array_equal(np.sum(w > 0, axis=1), np.sum(positive, axis=1))


@pytest.mark.parametrize("weight", ["gaussian", "wendland", "embedded", "cells"])
def test_euclidean_equals_from_points(weight):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    kw = dict(num_nodes=30, weight=weight, seed=2, k_neighbors=5)
    if weight in ("embedded", "cells"):  # ball supports derive K: a budget of 6 cuts them
        kw["k_support"] = 6
    a = rd.ReducedModel.from_mesh(v, f, distance="euclidean", **kw)
    b = rd.ReducedModel.from_points(v, **kw)
    np.testing.assert_array_equal(np.asarray(a.nodes), np.asarray(b.nodes))
    np.testing.assert_array_equal(np.asarray(a.sigma), np.asarray(b.sigma))
    np.testing.assert_array_equal(a.pairs, b.pairs)
    assert a.distance == b.distance == "euclidean"
    assert a == b


def test_flat_grid_distances_are_euclidean_within_edge_path_error():
    v, f = grid()
    g = _geodesic.edge_graph(v, f)
    d = _geodesic.dijkstra(g, [0, 220])  # a corner, the centre
    exact = np.linalg.norm(v[None] - v[[0, 220]][:, None], axis=-1)
    off = exact > 0
    ratio = d[off] / exact[off]
    # Exact along the axes and both diagonals (the uncut one through the unfolded
    # segments); worst at 22.5 degrees from them. Edges alone: up to sqrt 2.
    assert ratio.min() >= 1 - 1e-12
    assert ratio.max() <= np.cos(np.pi / 8) + (np.sqrt(2) - 1) * np.sin(np.pi / 8) + 1e-12
    assert ratio.mean() < 1.03  # measured 1.022
    diagonal = np.flatnonzero(np.isclose(v[:, 0], v[:, 1]))
    np.testing.assert_allclose(d[0, diagonal], exact[0, diagonal], rtol=1e-12)


def test_sphere_distances_within_a_few_percent():
    mesh = trimesh.creation.icosphere(subdivisions=4)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    d = _geodesic.dijkstra(_geodesic.edge_graph(v, f), [0, 7])
    exact = np.arccos(np.clip(v[[0, 7]] @ v.T, -1, 1))  # great circles, radius 1
    far = exact > 0.05
    rel = d[far] / exact[far] - 1
    assert abs(rel.mean()) < 0.03 and np.abs(rel).max() < 0.06  # measured 1.6%, 4.9%


def test_cylinder_distances_match_the_unrolled_plane():
    r, h, sections, rings = 0.5, 2.0, 64, 41
    # An open tube with rings: the unrolled rectangle (r theta, z), triangulated as a grid.
    theta = np.arange(sections) * 2 * np.pi / sections
    z = np.linspace(-h / 2, h / 2, rings)
    tt, zz = np.meshgrid(theta, z, indexing="ij")
    v = np.stack([r * np.cos(tt).ravel(), r * np.sin(tt).ravel(), zz.ravel()], 1)
    i = np.arange(sections * rings).reshape(sections, rings)
    j = np.roll(i, -1, axis=0)
    a, b, c, d = i[:, :-1].ravel(), j[:, :-1].ravel(), j[:, 1:].ravel(), i[:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    g = _geodesic.edge_graph(v, f)
    src = int(i[0, rings // 2])
    d = _geodesic.dijkstra(g, src)
    dtheta = np.abs(((tt.ravel() - theta[0]) + np.pi) % (2 * np.pi) - np.pi)
    exact = np.hypot(r * dtheta, zz.ravel() - z[rings // 2])
    off = exact > 0
    rel = d[off] / exact[off] - 1
    # Chords shorten (0.1% at 64 sections), zig-zags lengthen (8.2% on square cells).
    assert rel.min() > -2e-3 and rel.max() < 0.09 and rel.mean() < 0.04  # 8.4%, 3.4%
    across = int(i[sections // 2, rings // 2])  # the far side: pi r along, 2r in space
    np.testing.assert_allclose(d[across], np.pi * r, rtol=2e-3)


def test_nearest_sources_agree_with_full_dijkstra():
    v, f = tuning_fork()
    g = _geodesic.edge_graph(v, f)
    chosen, cover = _geodesic.farthest_point_sampling(g, 40, seed=1)
    idx, dist = _geodesic.nearest_sources(g, chosen, 9, radius=cover.max())  # must grow
    full = _geodesic.dijkstra(g, chosen).T  # (N, 40)
    np.testing.assert_allclose(dist, np.sort(full, axis=1)[:, :9], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.take_along_axis(full, idx, 1), dist, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cover, full.min(axis=1), atol=1e-12)


def test_geodesic_model_is_deterministic_for_a_seed():
    v, f = tuning_fork()
    a = rd.ReducedModel.from_mesh(v, f, num_nodes=30, seed=4)
    b = rd.ReducedModel.from_mesh(v, f, num_nodes=30, seed=4)
    c = rd.ReducedModel.from_mesh(v, f, num_nodes=30, seed=5)
    np.testing.assert_array_equal(np.asarray(a.nodes), np.asarray(b.nodes))
    np.testing.assert_array_equal(np.asarray(a.sigma), np.asarray(b.sigma))
    np.testing.assert_array_equal(a.pairs, b.pairs)
    assert a == b and a.distance == "geodesic"
    assert not np.array_equal(np.asarray(a.nodes), np.asarray(c.nodes))


def test_widths_follow_the_surface_spacing():
    v, f = tuning_fork()
    m = rd.ReducedModel.from_mesh(v, f, num_nodes=40)
    g = np.asarray(m.nodes)
    gr = _geodesic.edge_graph(*tuning_fork())
    node_vertex = np.flatnonzero((v[:, None] == g[None]).all(-1).any(1))
    order = np.argsort(np.nonzero((v[node_vertex][:, None] == g[None]).all(-1))[1])
    d = _geodesic.dijkstra(gr, node_vertex[order])[:, node_vertex[order]]
    np.testing.assert_allclose(np.asarray(m.sigma), np.sort(d, axis=1)[:, 1:4].mean(1))


def _dense(model, binding):
    """A binding's normalised weights as a dense `(N, n)` matrix."""
    w = np.zeros((binding.indices.shape[0], model.num_nodes))
    np.add.at(w, (np.arange(len(w))[:, None], np.asarray(binding.indices)),
              np.asarray(binding.weights))  # fmt: skip
    return w


def _in_face_segments(v, f, num, length, seed=0):
    """``num`` points on the faces and a second point ``length`` from each, in the plane
    of its face (possibly in the next face)."""
    rng = np.random.default_rng(seed)
    face = rng.integers(len(f), size=num)
    beta = rng.dirichlet(np.ones(3), size=num)
    a = np.einsum("nv,nvd->nd", beta, v[f[face]])
    n = np.cross(v[f[face, 1]] - v[f[face, 0]], v[f[face, 2]] - v[f[face, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    step = rng.normal(size=a.shape)
    step -= np.sum(step * n, axis=1, keepdims=True) * n
    return a, a + length * step / np.linalg.norm(step, axis=1, keepdims=True)


@pytest.mark.parametrize("weight", ["gaussian", "wendland", "embedded"])
def test_points_on_a_mesh_bind_continuously_through_their_closest_face(weight):
    """Weights change by O(|a - b|) along the surface (short segments across the faces,
    many of them across the boundaries of vertex cells), and the old rule (each point
    binds to its nearest vertex's node set) fails the same bound."""
    import scipy.spatial

    from reddeform_jax._weights.binding import bind

    v, f = tuning_fork()
    m = rd.ReducedModel.from_mesh(v, f, num_nodes=40, weight=weight)
    h = 1e-6
    a, b = _in_face_segments(v, f, 2000, h)
    # And segments across every edge's midpoint, along the edge: from one end's vertex
    # cell into the other's.
    p, q = v[f].reshape(-1, 3), v[np.roll(f, -1, axis=1)].reshape(-1, 3)
    u = (q - p) / np.linalg.norm(q - p, axis=1, keepdims=True)
    a = np.concatenate([a, (p + q) / 2 - h / 2 * u])
    b = np.concatenate([b, (p + q) / 2 + h / 2 * u])
    change = np.abs(_dense(m, m.bind(a)) - _dense(m, m.bind(b))).sum(axis=1) / h
    # Embedded's weights have the steepest slopes (1 / d_max): up to 291 here, the same
    # at steps of 1e-7 and 1e-8.
    assert change.max() < 1e3, change.max()
    sv, table = m._surface.vertices.array, m._surface.support.array
    old = [bind(m.family, m.nodes, m.sigma, x, m.k_support,
                table[scipy.spatial.cKDTree(sv).query(x)[1]]) for x in (a, b)]  # fmt: skip
    jump = np.abs(_dense(m, old[0]) - _dense(m, old[1])).sum(axis=1) / h
    assert jump.max() > 1e4
    # The weights are a partition of unity everywhere on the surface.
    np.testing.assert_allclose(_dense(m, m.bind(a)).sum(axis=1), 1.0, atol=1e-12)


def test_a_point_on_a_face_binds_to_its_corners_node_sets():
    """At a vertex, exactly the vertex's own set (as the model's build bound it); inside a
    face, every node of its corners' sets that reaches the point, with the corners'
    barycentric shares."""
    from reddeform_jax._weights.binding import bind

    v, f = tuning_fork()
    m = rd.ReducedModel.from_mesh(v, f, num_nodes=40)
    sv, table = m._surface.vertices.array, m._surface.support.array
    order = {tuple(p): i for i, p in enumerate(sv)}
    own = table[[order[tuple(p)] for p in v]]
    np.testing.assert_allclose(
        _dense(m, m.bind(v)), _dense(m, bind(m.family, m.nodes, m.sigma, v, m.k_support, own)),
        atol=1e-14,
    )
    corners = v[f[:50]]
    beta = np.array([0.2, 0.3, 0.5])
    x = np.einsum("v,nvd->nd", beta, corners)
    got = _dense(m, m.bind(x))
    w = np.asarray(m.family.weight(x[:, None, :] - np.asarray(m.nodes)[None],
                                   np.asarray(m.sigma)[None]))  # fmt: skip
    share = np.zeros_like(w)
    for c in range(3):
        rows = own[f[:50, c], : m.k_support]
        np.add.at(share, (np.arange(50)[:, None], rows), beta[c])
    want = w * share / np.sum(w * share, axis=1, keepdims=True)
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_traced_points_on_a_mesh_bind_as_concrete_ones():
    """Traced points find their faces through the host search and agree; gradients reach
    the points, nodes and sigma, and match central differences along the surface."""
    v, f = tuning_fork()
    m = rd.ReducedModel.from_mesh(v, f, num_nodes=40, weight="embedded")
    near, _ = _in_face_segments(v, f, 300, 0.0, seed=1)
    t = rd.RigidTransforms.from_matrices(
        np.tile(np.eye(3), (m.num_nodes, 1, 1)), np.tile([0.0, 0.0, 0.1], (m.num_nodes, 1))
    )
    out = jax.jit(lambda x: rd.deform(m, t, x))(jnp.asarray(near))
    np.testing.assert_allclose(np.asarray(out), near + [0, 0, 0.1], atol=1e-12)
    rng = np.random.default_rng(2)
    moved = rd.RigidTransforms.from_matrices(
        np.tile(np.eye(3), (m.num_nodes, 1, 1)), 0.05 * rng.normal(size=(m.num_nodes, 3))
    )
    concrete = np.asarray(rd.deform(m, moved, near))
    np.testing.assert_allclose(np.asarray(jax.jit(lambda x: rd.deform(m, moved, x))(near)),
                               concrete, atol=1e-12)  # fmt: skip
    # Under vmap the host search answers the batch in one call.
    both = jax.jit(jax.vmap(lambda x: rd.deform(m, moved, x)))(jnp.stack([near, v[:300]]))
    np.testing.assert_allclose(np.asarray(both[0]), concrete, atol=1e-12)
    np.testing.assert_allclose(np.asarray(both[1]), np.asarray(rd.deform(m, moved, v[:300])),
                               atol=1e-12)  # fmt: skip
    grad = jax.grad(lambda mm: jnp.sum(rd.deform(mm, moved, near) ** 2))(m)
    assert np.all(np.isfinite(np.asarray(grad.nodes)))
    assert np.all(np.isfinite(np.asarray(grad.sigma)))
    # d/dx along the face: the shares' derivative included.
    loss = lambda x: jnp.sum(jnp.sin(rd.deform(m, moved, x)))
    g = np.asarray(jax.grad(loss)(jnp.asarray(near)))
    a, b = _in_face_segments(v, f, 300, 1.0, seed=1)
    d = b - a  # a unit direction in each point's face
    e = 1e-6
    fd = (float(loss(near + e * d)) - float(loss(near - e * d))) / (2 * e)
    np.testing.assert_allclose(np.sum(g * d), fd, rtol=1e-6)


def test_unwelded_mesh_is_one_surface():
    v, f = tuning_fork()
    loose_v, loose_f = v[f].reshape(-1, 3), np.arange(3 * len(f)).reshape(-1, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error", rd.DisconnectedGraphWarning)
        a = rd.ReducedModel.from_mesh(loose_v, loose_f, num_nodes=30)
    b = rd.ReducedModel.from_mesh(v, f, num_nodes=30)
    np.testing.assert_array_equal(a.pairs, b.pairs)
    np.testing.assert_allclose(np.asarray(a.sigma), np.asarray(b.sigma))


@pytest.mark.parametrize("faces", [None, np.zeros((0, 3), int), []])
def test_no_faces_takes_the_point_cloud_graph(faces):
    v, f = tuning_fork()
    m = rd.ReducedModel.from_mesh(v, faces, num_nodes=40, k_graph=6)
    assert m.distance == "geodesic" and m.num_components == 1
    # The points' 6-NN graph has no edge across the 0.1 gap (spacing 0.025): decoupled.
    g = np.asarray(m.nodes)
    upper, lower = (g[:, 0] > 0.5) & (g[:, 2] > 0.1), (g[:, 0] > 0.5) & (g[:, 2] < 0.1)
    p = m.pairs
    assert not np.any((upper[p[:, 0]] & lower[p[:, 1]]) | (lower[p[:, 0]] & upper[p[:, 1]]))


@pytest.mark.parametrize(
    "faces, message",
    [
        (np.array([[0, 1, 10**6]]), "out of range"),
        (np.array([[0, 1, -1]]), "out of range"),
        (np.array([[0, 1, 2, 3]]), r"shape \(F, 3\)"),
        (np.array([0, 1, 2]), r"shape \(F, 3\)"),
        (np.array([[0.0, 1.0, np.nan]]), "NaN"),
        (np.array([[0.0, 1.5, 2.0]]), "integer"),
        (np.array([["a", "b", "c"]]), "vertex indices"),
    ],
)
def test_bad_faces_are_refused(faces, message):
    v, _ = tuning_fork()
    with pytest.raises(ValueError, match=message):
        rd.ReducedModel.from_mesh(v, faces, num_nodes=10)
    with pytest.raises(ValueError, match=message):  # also when the faces are unused
        rd.ReducedModel.from_mesh(v, faces, num_nodes=10, distance="euclidean")


def test_bad_vertices_and_options_are_refused():
    v, f = tuning_fork()
    bad = v.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        rd.ReducedModel.from_mesh(bad, f)
    with pytest.raises(ValueError, match="distance"):
        rd.ReducedModel.from_mesh(v, f, distance="manhattan")
    with pytest.raises(ValueError, match="cells"):
        rd.ReducedModel.from_mesh(v, f, weight="cells")
    with pytest.raises(ValueError, match="num_nodes"):
        rd.ReducedModel.from_mesh(v, f, num_nodes=len(v) + 1)


def test_disconnected_mesh_is_reported():
    a = trimesh.creation.box(extents=(1, 1, 1))
    a = a.subdivide().subdivide()
    b = a.copy()
    b.apply_translation([1.05, 0, 0])  # 0.05 apart in space, not joined on the surface
    v = np.concatenate([a.vertices, b.vertices])
    f = np.concatenate([a.faces, b.faces + len(a.vertices)])
    message = r"graph has 2 connected components \(the surface has 2 connected"
    with pytest.warns(rd.DisconnectedGraphWarning, match=message):
        m = rd.ReducedModel.from_mesh(v, f, num_nodes=20)
    assert m.num_components == 2
    with pytest.raises(ValueError, match="2 connected components but num_nodes=1"):
        rd.ReducedModel.from_mesh(v, f, num_nodes=1)
    # A part holding fewer nodes than K binds to the nearest others as well.
    with pytest.warns(rd.DisconnectedGraphWarning):
        m = rd.ReducedModel.from_mesh(v, f, num_nodes=3, k_support=4)
    assert np.all(np.asarray(m.bind(v).raw_sum) > 0)


def test_unused_vertices_are_reported_and_bound():
    v, f = tuning_fork()
    extra = np.concatenate([v, [[0.6, 0.025, 0.1]]])  # in the gap, in no face
    with pytest.warns(rd.DisconnectedGraphWarning, match="1 of 875 distinct vertices"):
        m = rd.ReducedModel.from_mesh(extra, f, num_nodes=30)
    b = m.bind(extra)
    assert len(b.indices) == len(extra) and b.indices.shape[1] <= m.k_support
    assert np.all(np.asarray(b.raw_sum) > 0)


@pytest.mark.parametrize(
    "extra, distance",
    [([], "geodesic"), (["--distance", "euclidean"], "euclidean"),
     (["--weight", "cells"], "euclidean")],
)
def test_cli_deform_builds_a_geodesic_model_by_default(tmp_path, capsys, monkeypatch, extra,
                                                        distance):
    import json

    from reddeform_jax import cli

    seen = {}
    monkeypatch.setattr(rd, "solve", stand_in_solve(seen=seen), raising=False)
    v, f = tuning_fork()
    path = tmp_path / "fork.obj"
    trimesh.Trimesh(v, f, process=False).export(path)
    handles = tmp_path / "h.json"
    handles.write_text(json.dumps({"handles": [{"vertices": [0], "targets": [[0, 0, 1]]}]}))
    code = cli.main(["deform", str(path), "--handles", str(handles), "--out",
                     str(tmp_path / "o.obj"), "--nodes", "30", "--quiet", *extra])
    assert code == 0, capsys.readouterr().err
    assert seen["model"].distance == distance
    if distance == "geodesic":
        from reddeform_jax._io.mesh import load_mesh

        mesh = load_mesh(str(path))
        assert seen["model"] == rd.ReducedModel.from_mesh(mesh.vertices, mesh.faces, 30)


def test_cli_rejects_an_unknown_distance(tmp_path, capsys):
    from reddeform_jax import cli

    v, f = tuning_fork()
    path = tmp_path / "fork.obj"
    trimesh.Trimesh(v, f, process=False).export(path)
    code = cli.main(["deform", str(path), "--handles", "h.json", "--out",
                     str(tmp_path / "o.obj"), "--distance", "manhattan"])
    assert code == 2 and "--distance" in capsys.readouterr().err


@pytest.mark.parametrize("weight", ["gaussian", "wendland", "embedded"])
def test_vertices_bind_to_their_surface_nearest_nodes_with_euclidean_weights(weight):
    v, f = tuning_fork()
    m = rd.ReducedModel.from_mesh(v, f, num_nodes=40, weight=weight, k_support=6)
    g, sigma = np.asarray(m.nodes), np.asarray(m.sigma)
    node_vertex = np.argmin(np.linalg.norm(v[:, None] - g[None], axis=-1), axis=0)
    full = _geodesic.dijkstra(_geodesic.edge_graph(v, f), node_vertex).T  # (N, n)
    b = m.bind(v)
    idx = np.asarray(b.indices)
    # Each vertex's own node set (a vertex binds to it alone: the shares of the other
    # corners of its face are 0).
    order = {tuple(p): i for i, p in enumerate(m._surface.vertices.array)}
    own = m._surface.support.array[[order[tuple(p)] for p in v]]
    k = 7 if weight == "embedded" else 6  # embedded's d_max is the 7th
    # The supports are the nodes nearest along the surface (ties in any order).
    got = np.take_along_axis(full, own, 1)
    np.testing.assert_allclose(got, np.sort(full, axis=1)[:, :k], atol=1e-12)
    # Weights: the family on the Euclidean offset, normalised over that support.
    r = np.linalg.norm(v[:, None] - g[idx], axis=-1)
    if weight == "gaussian":  # the default taper: cut-off 1.25 sigma, over the whole support
        u = np.minimum(r**2 / (1.25 * sigma[idx]) ** 2, 1)
        w = np.exp(-(r**2) / (2 * sigma[idx] ** 2)) * (1 - u**3 * (10 - 15 * u + 6 * u**2))
    elif weight == "wendland":
        q = np.minimum(r / sigma[idx], 1)
        w = (1 - q) ** 4 * (4 * q + 1)
    else:
        d_max = np.linalg.norm(v - g[own[:, -1]], axis=1)
        w = np.maximum(1 - r / d_max[:, None], 0) ** 2
    w = w * (idx[:, :, None] == own[:, None, :6]).any(axis=-1)  # the vertex's own set only
    np.testing.assert_allclose(np.asarray(b.weights), w / w.sum(1, keepdims=True), atol=1e-12)


def test_the_surface_energy_of_a_geodesic_model_has_no_term_across_the_gap():
    """The surface rule (`PointSet.from_mesh`) binds its vertices as the model does: on a
    geodesic model no vertex binds to nodes of both tines, so every term coupling them
    has zero mass, while the same model in Euclidean distance couples them."""
    v, f = tuning_fork()
    energy = rd.Generalized(method="quadrature", quadrature=rd.PointSet.from_mesh(v, f))
    masses = {}
    for distance in ("geodesic", "euclidean"):
        model = rd.ReducedModel.from_mesh(v, f, num_nodes=60, distance=distance)
        g = np.asarray(model.nodes)
        tip = g[:, 0] > 1.0
        upper, lower = np.flatnonzero(tip & (g[:, 2] > 0.1)), np.flatnonzero(tip & (g[:, 2] < 0.1))
        across = np.stack(np.meshgrid(upper, lower, indexing="ij"), -1).reshape(-1, 2)
        masses[distance] = np.asarray(rd.energy_moments(model, energy, neighbors=across).mass)
    assert np.all(masses["geodesic"] == 0)
    assert np.any(masses["euclidean"] > 0)
