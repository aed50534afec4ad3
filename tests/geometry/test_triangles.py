"""The closest point of a triangle mesh (`reddeform_jax._geometry.triangles`): barycentric
coordinates against a dense search, the exact face search against brute force, and the
traced search."""

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from reddeform_jax._geometry import triangles as T


def _brute_force_barycentric(corners, x, n=400):
    """The best of a dense barycentric grid on each triangle (to within its spacing)."""
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = i + j <= n
    beta = np.stack([n - i[keep] - j[keep], i[keep], j[keep]], axis=1) / n
    best = []
    for c, p in zip(corners, x):
        d = np.linalg.norm(beta @ c - p, axis=1)
        best.append(d.min())
    return np.array(best)


def test_closest_barycentric_finds_the_closest_point_in_every_region():
    rng = np.random.default_rng(0)
    corners = rng.normal(size=(300, 3, 3))
    # Points around each triangle, so that all seven regions (three corners, three edges,
    # the inside) are hit; a few degenerate triangles (coincident, collinear corners).
    x = corners.mean(axis=1) + 1.5 * rng.normal(size=(300, 3))
    corners[:5, 1] = corners[:5, 0]
    corners[5:10, 2] = 0.5 * (corners[5:10, 0] + corners[5:10, 1])
    beta = T.closest_barycentric(corners, x, np)
    assert np.all(beta >= 0) and np.allclose(beta.sum(axis=1), 1)
    got = np.linalg.norm(np.einsum("nv,nvd->nd", beta, corners) - x, axis=1)
    want = _brute_force_barycentric(corners, x)
    assert np.all(got <= want + 1e-12)
    assert np.all(want - got < 2e-2)  # the grid's own error
    # jax gives the same, with finite derivatives everywhere (degenerate ones included).
    bj = T.closest_barycentric(jnp.asarray(corners), jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(bj), beta, atol=1e-12)
    jac = jax.jacfwd(lambda p: T.closest_barycentric(jnp.asarray(corners), p))(jnp.asarray(x))
    assert np.all(np.isfinite(np.asarray(jac)))


def test_closest_barycentric_is_continuous_where_regions_meet():
    rng = np.random.default_rng(1)
    corners = np.tile(rng.normal(size=(1, 3, 3)), (20000, 1, 1))
    x = corners.mean(axis=1) + rng.normal(size=(20000, 3))
    step = 1e-7 * rng.normal(size=x.shape)
    a = np.einsum("nv,nvd->nd", T.closest_barycentric(corners, x, np), corners)
    b = np.einsum("nv,nvd->nd", T.closest_barycentric(corners, x + step, np), corners)
    # The closest point is 1-Lipschitz in the point.
    assert np.all(np.linalg.norm(a - b, axis=1) <= np.linalg.norm(step, axis=1) * (1 + 1e-6))


def test_face_search_is_exact():
    """Against every face, for points on, near and far from a mesh with faces of very
    different sizes (the bound must hold where a few large faces widen it)."""
    mesh = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    v = np.concatenate([v, [[3.0, 0, 0], [3.0, 2, 0], [3.0, 0, 2]]])  # one large face
    f = np.concatenate([f, [[len(v) - 3, len(v) - 2, len(v) - 1]]])
    rng = np.random.default_rng(2)
    x = np.concatenate([
        v[rng.integers(len(v), size=200)],  # vertices (the fast path)
        rng.normal(size=(300, 3)) * [2.0, 1.5, 1.5] + [1.0, 0, 0],
        rng.normal(size=(100, 3)) * 10,
    ])  # fmt: skip
    face = T.FaceSearch(v, f)(x)
    every = np.broadcast_to(np.arange(len(f)), (len(x), len(f)))
    all_d2 = T._distances(v, f, x, every)
    np.testing.assert_allclose(all_d2[np.arange(len(x)), face], all_d2.min(axis=1), atol=1e-14)


def test_a_traced_search_agrees_and_remembers_its_query():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    search = T.FaceSearch(v, f)
    x = np.random.default_rng(3).normal(size=(50, 3))
    want = search(x)
    calls = []

    def counted(points):
        calls.append(points.shape)
        return search(points.reshape(-1, 3)).reshape(points.shape[:-1])

    def traced(p):
        shape = jax.ShapeDtypeStruct(p.shape[:-1], jnp.int32)
        return jax.pure_callback(T.LastQuery(counted), shape, p, vmap_method="expand_dims")

    fn = jax.jit(traced)
    np.testing.assert_array_equal(np.asarray(fn(x)), want)
    np.testing.assert_array_equal(np.asarray(fn(x)), want)
    assert len(calls) == 1  # the second call's points were the first's
    np.testing.assert_array_equal(np.asarray(fn(-x)), search(-x))
    assert len(calls) == 2
    batch = jax.jit(jax.vmap(traced))(jnp.stack([x, -x]))
    assert calls[-1] == (2, 50, 3)  # the batch in one call
    np.testing.assert_array_equal(np.asarray(batch[0]), want)
    np.testing.assert_array_equal(np.asarray(batch[1]), search(-x))
