"""Closest-point correspondences: against brute force, under jit and vmap, the gates, the
gradient at fixed indices, and errors at the boundary."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reddeform_jax._geometry.correspondence import Correspondences, closest_points


def _clouds(n_source=300, n_target=500, seed=0):
    rng = np.random.default_rng(seed)
    target = rng.normal(size=(n_target, 3))
    source = rng.normal(size=(n_source, 3)) * 1.2
    return source, target


def _brute(source, target):
    d = np.linalg.norm(source[:, None, :] - target[None], axis=-1)
    return np.argmin(d, axis=1), np.min(d, axis=1)


def test_matches_brute_force():
    source, target = _clouds()
    c = closest_points(source, target)
    idx, dist = _brute(source, target)
    np.testing.assert_array_equal(np.asarray(c.indices), idx)
    np.testing.assert_allclose(np.asarray(c.distances), dist, rtol=1e-14)
    assert bool(jnp.all(c.valid)) and int(c.num_valid) == len(source)
    np.testing.assert_array_equal(np.asarray(c.gather(target)), target[idx])


@pytest.mark.parametrize("method", ["auto", "callback", "brute_force"])
def test_under_jit_matches_concrete(method):
    source, target = _clouds(seed=1)
    normals_s = np.tile([0.0, 0.0, 1.0], (len(source), 1))
    normals_t = np.random.default_rng(2).normal(size=target.shape)

    @jax.jit
    def associate(s, t, nt, limit):
        return closest_points(s, t, source_normals=normals_s, target_normals=nt,
                              max_distance=limit, max_angle=60.0, method=method)

    limit = 0.3
    traced = associate(source, target, normals_t, limit)
    eager = closest_points(source, target, source_normals=normals_s, target_normals=normals_t,
                           max_distance=limit, max_angle=60.0)
    np.testing.assert_array_equal(np.asarray(traced.indices), np.asarray(eager.indices))
    np.testing.assert_array_equal(np.asarray(traced.valid), np.asarray(eager.valid))
    np.testing.assert_allclose(np.asarray(traced.distances), np.asarray(eager.distances),
                               rtol=1e-14)
    assert 0 < int(eager.num_valid) < len(source)  # both gates bite somewhere


def test_one_trace_for_new_points():
    import equinox as eqx

    source, target = _clouds(seed=10)

    @jax.jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def associate(s, limit):
        return closest_points(s, target, max_distance=limit).indices

    for shift in (0.0, 0.1, 0.2):
        out = associate(jnp.asarray(source + shift), 0.5 + shift)
        np.testing.assert_array_equal(np.asarray(out), _brute(source + shift, target)[0])


def test_under_vmap():
    source, target = _clouds(n_source=50, seed=3)
    batch = np.stack([source, source + 0.1, source - 0.2])
    out = jax.vmap(lambda s: closest_points(s, target).indices)(jnp.asarray(batch))
    for b in range(3):
        np.testing.assert_array_equal(np.asarray(out[b]), _brute(batch[b], target)[0])


def test_distance_gate():
    source, target = _clouds(seed=4)
    _, dist = _brute(source, target)
    limit = float(np.median(dist))
    c = closest_points(source, target, max_distance=limit)
    np.testing.assert_array_equal(np.asarray(c.valid), dist <= limit)


ANGLES = np.array([0.0, 20.0, 44.0, 46.0, 90.0, 134.0, 136.0, 179.0])


def _turned_normals():
    """Every source point sits above a target point; the target normals (not unit) turn by
    `ANGLES` from the sources' (0, 0, 1): ``(source, target, source normals, target
    normals)``."""
    target = np.stack([np.arange(len(ANGLES)) * 1.0, np.zeros(len(ANGLES)),
                       np.zeros(len(ANGLES))], axis=1)
    source = target + [0.0, 0.0, 0.1]
    t = np.deg2rad(ANGLES)
    target_normals = np.stack([np.sin(t), np.zeros_like(t), np.cos(t)], axis=1) * 3.0
    source_normals = np.tile([0.0, 0.0, 1.0], (len(ANGLES), 1))
    return source, target, source_normals, target_normals


def test_the_oriented_angle_gate_passes_normals_within_the_angle():
    source, target, ns, nt = _turned_normals()
    kw = dict(source_normals=ns, target_normals=nt)
    c = closest_points(source, target, max_angle=45.0, **kw)
    np.testing.assert_array_equal(np.asarray(c.indices), np.arange(len(ANGLES)))
    np.testing.assert_array_equal(np.asarray(c.valid), ANGLES <= 45.0)
    every = closest_points(source, target, max_angle=180.0, **kw)
    assert bool(jnp.all(every.valid))


def test_the_unoriented_angle_gate_also_passes_opposite_normals():
    source, target, ns, nt = _turned_normals()
    u = closest_points(source, target, max_angle=45.0, oriented=False, source_normals=ns,
                       target_normals=nt)
    np.testing.assert_array_equal(np.asarray(u.valid), (ANGLES <= 45.0) | (ANGLES >= 135.0))


def test_a_zero_normal_fails_the_angle_gate_rather_than_giving_nan():
    source, target, ns, nt = _turned_normals()
    zero = ns.copy()
    zero[0] = 0.0
    z = closest_points(source, target, max_angle=90.0, source_normals=zero, target_normals=nt)
    assert not bool(z.valid[0]) and bool(jnp.all(z.valid[1:5]))


def test_both_gates_together():
    source, target = _clouds(seed=5)
    rng = np.random.default_rng(6)
    ns, nt = rng.normal(size=source.shape), rng.normal(size=target.shape)
    idx, dist = _brute(source, target)
    cos = np.sum(ns * nt[idx], 1) / np.linalg.norm(ns, axis=1) / np.linalg.norm(nt[idx], axis=1)
    c = closest_points(source, target, source_normals=ns, target_normals=nt, max_distance=0.4,
                       max_angle=70.0)
    np.testing.assert_array_equal(np.asarray(c.valid),
                                  (dist <= 0.4) & (cos >= np.cos(np.deg2rad(70.0))))


def _coinciding_clouds():
    """40 source points, the first on its partner, and each one's partner (brute force)."""
    source, target = _clouds(n_source=40, seed=7)
    source[0] = target[5]
    return source, target, _brute(source, target)[0]


def _total_distance(s, t):
    return jnp.sum(closest_points(s, t).distances)


def _unit_to_partner(source, target, idx):
    """(s_i - t_c(i)) / |s_i - t_c(i)|, and 0 where a point coincides with its partner."""
    diff = source - target[idx]
    norm = np.linalg.norm(diff, axis=1, keepdims=True)
    return np.where(norm > 0, diff / np.where(norm > 0, norm, 1), 0.0)


def test_the_gradient_at_fixed_indices_is_the_unit_vectors_to_the_partners():
    """d sum|s_i - t_c(i)| / d s = unit vectors (no gradient through the indices), and it
    is finite where a source point coincides with its partner."""
    source, target, idx = _coinciding_clouds()
    gs, gt = jax.grad(_total_distance, argnums=(0, 1))(jnp.asarray(source), jnp.asarray(target))
    unit = _unit_to_partner(source, target, idx)
    np.testing.assert_allclose(np.asarray(gs), unit, atol=1e-14)
    expect_t = np.zeros_like(target)
    np.add.at(expect_t, idx, -unit)
    np.testing.assert_allclose(np.asarray(gt), expect_t, atol=1e-14)


def test_the_gradient_through_the_traced_search_under_jit_is_the_same():
    source, target, idx = _coinciding_clouds()
    gs_jit = jax.jit(jax.grad(_total_distance))(jnp.asarray(source), jnp.asarray(target))
    np.testing.assert_allclose(np.asarray(gs_jit), _unit_to_partner(source, target, idx),
                               atol=1e-14)


def test_the_gradient_is_the_central_difference_where_the_indices_do_not_change():
    """On one coordinate of one point."""
    source, target, _ = _coinciding_clouds()
    gs = jax.grad(_total_distance)(jnp.asarray(source), jnp.asarray(target))
    h = 1e-6
    e = np.zeros_like(source)
    e[3, 1] = h
    fd = (_total_distance(source + e, target) - _total_distance(source - e, target)) / (2 * h)
    np.testing.assert_allclose(float(gs[3, 1]), float(fd), rtol=1e-7)


def test_result_is_a_pytree():
    source, target = _clouds(n_source=10, seed=8)
    c = closest_points(source, target)
    leaves = jax.tree_util.tree_leaves(c)
    assert isinstance(c, Correspondences) and len(leaves) == 3


def test_errors():
    source, target = _clouds(n_source=10, seed=9)
    with pytest.raises(ValueError, match="empty"):
        closest_points(source, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="NaN"):
        closest_points(source, np.where(np.arange(500)[:, None] == 3, np.nan, target))
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        closest_points(source[:, :2], target)
    with pytest.raises(ValueError, match="needs both"):
        closest_points(source, target, source_normals=source, max_angle=30.0)
    with pytest.raises(ValueError, match="shape of its points"):
        closest_points(source, target, source_normals=source[:5], target_normals=target,
                       max_angle=30.0)
    with pytest.raises(ValueError, match=r"\(0, 180\]"):
        closest_points(source, target, source_normals=source, target_normals=target,
                       max_angle=0.0)
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="max_distance"):
            closest_points(source, target, max_distance=bad)
    with pytest.raises(ValueError, match="method"):
        closest_points(source, target, method="octree")


def test_float32_points():
    source, target = _clouds(seed=11)
    c = closest_points(source.astype(np.float32), target.astype(np.float32), max_distance=0.3)
    assert c.distances.dtype == np.float32 and c.indices.dtype == np.int32
    idx, dist = _brute(source.astype(np.float32).astype(float), target.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(c.indices), idx)
    np.testing.assert_allclose(np.asarray(c.distances), dist, rtol=1e-6)
