"""Scans in: PLY/OBJ/XYZ point clouds and meshes, normals from the file, the faces or PCA
(against analytic normals), their orientation, and clear errors."""

import numpy as np
import pytest
import trimesh

from reddeform_jax._io.scan import (
    as_scan,
    estimate_normals,
    face_normals_at_vertices,
    load_scan,
    orient_normals,
)


def _sphere_points(num=800, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(num, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def _torus(num=3000, big=1.0, small=0.35, seed=0):
    """Points on a torus about z and its outward unit normals."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0, 2 * np.pi, (2, num))
    centre = np.stack([big * np.cos(u), big * np.sin(u), np.zeros(num)], 1)
    normal = np.stack([np.cos(u) * np.cos(v), np.sin(u) * np.cos(v), np.sin(v)], 1)
    return centre + small * normal, normal


def _write_ply(path, points, normals=None, faces=None):
    cols = [points] if normals is None else [points, normals]
    props = ["x", "y", "z"] + ([] if normals is None else ["nx", "ny", "nz"])
    lines = ["ply", "format ascii 1.0", f"element vertex {len(points)}"]
    lines += [f"property double {p}" for p in props]
    if faces is not None:
        lines += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    lines += [" ".join(repr(float(x)) for x in row) for row in np.hstack(cols)]
    if faces is not None:
        lines += ["3 " + " ".join(str(int(i)) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def _write_obj(path, points, normals=None, faces=None):
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in points.tolist()]
    if normals is not None:
        lines += [f"vn {x!r} {y!r} {z!r}" for x, y, z in normals.tolist()]
    if faces is not None:
        if normals is None:
            lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces.tolist()]
        else:
            lines += [f"f {a + 1}//{a + 1} {b + 1}//{b + 1} {c + 1}//{c + 1}"
                      for a, b, c in faces.tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path


def _assert_normals(actual, expected, min_cos):
    cos = np.sum(actual * expected, axis=1)
    np.testing.assert_allclose(np.linalg.norm(actual, axis=1), 1.0, rtol=1e-12)
    assert cos.min() >= min_cos, f"worst cosine {cos.min():.4f}"


# --- files -------------------------------------------------------------------------------


@pytest.mark.parametrize("writer", [_write_ply, _write_obj], ids=["ply", "obj"])
def test_point_cloud_with_normals_from_the_file(tmp_path, writer):
    p = _sphere_points(50)
    n = -p  # inward on purpose: the file's normals are kept as they are
    scan = load_scan(writer(tmp_path / f"c.{writer.__name__[-3:]}", p, n))
    assert scan.normals_from == "file" and scan.faces is None and len(scan) == 50
    np.testing.assert_allclose(scan.points, p, rtol=1e-12)
    np.testing.assert_allclose(scan.normals, n, rtol=1e-12)


@pytest.mark.parametrize("writer", [_write_ply, _write_obj], ids=["ply", "obj"])
def test_point_cloud_without_normals_estimates_them(tmp_path, writer):
    p = _sphere_points(600)
    scan = load_scan(writer(tmp_path / f"c.{writer.__name__[-3:]}", p))
    assert scan.normals_from == "pca" and scan.faces is None
    _assert_normals(scan.normals, p, 0.98)  # outward


def _sphere_mesh_files(tmp_path, writer):
    """An icosphere written without normals (``m``) and with the normals `given`, (0, 0, 2)
    at every vertex (``n``): ``(vertices, faces, given, path m, path n)``."""
    sphere = trimesh.creation.icosphere(3)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    ext = writer.__name__[-3:]
    given = np.tile([0.0, 0.0, 2.0], (len(v), 1))
    plain = writer(tmp_path / f"m.{ext}", v, faces=f)
    with_normals = writer(tmp_path / f"n.{ext}", v, given, f)
    return v, f, given, plain, with_normals


@pytest.mark.parametrize("writer", [_write_ply, _write_obj], ids=["ply", "obj"])
def test_mesh_normals_come_from_the_faces(tmp_path, writer):
    v, f, _, plain, _ = _sphere_mesh_files(tmp_path, writer)
    scan = load_scan(plain)
    assert scan.normals_from == "faces"
    np.testing.assert_array_equal(scan.faces, f)
    _assert_normals(scan.normals, v / np.linalg.norm(v, axis=1, keepdims=True), 0.999)


@pytest.mark.parametrize("writer", [_write_ply, _write_obj], ids=["ply", "obj"])
def test_a_meshs_normals_in_the_file_are_used_unit_length(tmp_path, writer):
    _, _, given, _, with_normals = _sphere_mesh_files(tmp_path, writer)
    scan = load_scan(with_normals)
    assert scan.normals_from == "file"
    np.testing.assert_allclose(scan.normals, given / 2, rtol=1e-12)


@pytest.mark.parametrize("writer", [_write_ply, _write_obj], ids=["ply", "obj"])
def test_the_normals_option_overrides_a_meshs_file_normals(tmp_path, writer):
    """normals="faces" overrides the file's; "pca" ignores both."""
    *_, with_normals = _sphere_mesh_files(tmp_path, writer)
    assert load_scan(with_normals, normals="faces").normals_from == "faces"
    pca = load_scan(with_normals, normals="pca")
    assert pca.normals_from == "pca" and pca.faces is not None


def test_off_mesh_through_trimesh(tmp_path):
    sphere = trimesh.creation.icosphere(2)
    path = tmp_path / "m.off"
    sphere.export(path)
    scan = load_scan(path)
    assert scan.normals_from == "faces" and len(scan.faces) == len(sphere.faces)


@pytest.mark.parametrize("delimiter", [" ", ","])
def test_xyz_normals_come_from_the_file(tmp_path, delimiter):
    p = _sphere_points(400, seed=2)
    n = p.copy()
    np.savetxt(tmp_path / "n.xyz", np.hstack([p, n]), delimiter=delimiter,
               header="x y z nx ny nz")
    scan = load_scan(tmp_path / "n.xyz")
    assert scan.normals_from == "file"
    np.testing.assert_allclose(scan.points, p, rtol=1e-12)
    np.testing.assert_allclose(scan.normals, n, rtol=1e-12)


@pytest.mark.parametrize("delimiter", [" ", ","])
def test_xyz_without_normals_estimates_them(tmp_path, delimiter):
    p = _sphere_points(400, seed=2)
    np.savetxt(tmp_path / "p.xyz", p, delimiter=delimiter)
    plain = load_scan(tmp_path / "p.xyz")
    assert plain.normals_from == "pca"
    _assert_normals(plain.normals, p, 0.98)


@pytest.mark.parametrize("delimiter", [" ", ","])
def test_six_xyz_columns_that_are_not_unit_vectors_are_colours(tmp_path, delimiter):
    p = _sphere_points(400, seed=2)
    colours = np.hstack([p, np.tile([255.0, 128.0, 0.0], (len(p), 1))])
    np.savetxt(tmp_path / "rgb.xyz", colours, delimiter=delimiter)
    assert load_scan(tmp_path / "rgb.xyz").normals_from == "pca"


@pytest.mark.parametrize("delimiter", [" ", ","])
def test_xyz_normals_of_zero_length_are_refused(tmp_path, delimiter):
    p = _sphere_points(400, seed=2)
    np.savetxt(tmp_path / "z.xyzn", np.hstack([p, np.zeros_like(p)]), delimiter=delimiter)
    with pytest.raises(ValueError, match="zero length"):
        load_scan(tmp_path / "z.xyzn")


def test_a_missing_empty_or_unreadable_file_is_refused(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        load_scan(tmp_path / "missing.ply")
    with pytest.raises(ValueError, match="not a file"):
        load_scan(tmp_path)
    (tmp_path / "empty.xyz").write_text("")
    with pytest.raises(ValueError, match="empty"):
        load_scan(tmp_path / "empty.xyz")
    (tmp_path / "bad.xyz").write_text("1 2 3\n4 5\n")
    with pytest.raises(ValueError, match="cannot read scan"):
        load_scan(tmp_path / "bad.xyz")
    (tmp_path / "nan.xyz").write_text("1 2 3\nnan 5 6\n0 0 1\n")
    with pytest.raises(ValueError, match="NaN"):
        load_scan(tmp_path / "nan.xyz")
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat ascii 1.0\ngarbage\n")
    with pytest.raises(ValueError, match="junk.ply"):
        load_scan(tmp_path / "junk.ply")


def test_a_normals_option_the_file_cannot_meet_is_refused(tmp_path):
    """A file without normals or faces cannot give them; unknown options and a too small
    k are refused too."""
    p = _sphere_points(20)
    _write_ply(tmp_path / "plain.ply", p)
    with pytest.raises(ValueError, match="no normals"):
        load_scan(tmp_path / "plain.ply", normals="file")
    with pytest.raises(ValueError, match="no faces"):
        load_scan(tmp_path / "plain.ply", normals="faces")
    with pytest.raises(ValueError, match="normals must be one of"):
        load_scan(tmp_path / "plain.ply", normals="mesh")
    with pytest.raises(ValueError, match="k "):
        load_scan(tmp_path / "plain.ply", k=2)


# --- arrays and estimation ---------------------------------------------------------------


def test_as_scan_keeps_given_normals_at_unit_length():
    p = _sphere_points(100)
    s = as_scan(p, normals=3 * p)
    assert s.normals_from == "file"
    np.testing.assert_allclose(s.normals, p, rtol=1e-12)


def test_as_scan_without_normals_estimates_them():
    assert as_scan(_sphere_points(100)).normals_from == "pca"


def test_bad_arrays_are_refused_naming_the_problem():
    p = _sphere_points(100)
    with pytest.raises(ValueError, match="empty"):
        as_scan(np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        as_scan(p[:, :2])
    with pytest.raises(ValueError, match="NaN"):
        as_scan(np.where(np.arange(100)[:, None] == 7, np.nan, p))
    with pytest.raises(ValueError, match=r"shape \(100, 3\)"):
        as_scan(p, normals=p[:50])
    with pytest.raises(ValueError, match="NaN or inf normals"):
        as_scan(p, normals=np.full_like(p, np.inf))
    with pytest.raises(ValueError, match="zero length"):
        as_scan(p, normals=np.zeros_like(p))
    with pytest.raises(ValueError, match="out of range"):
        as_scan(p, faces=np.array([[0, 1, 100]]))
    with pytest.raises(ValueError, match="at least 3"):
        estimate_normals(p[:2])


def test_pca_normals_of_a_torus_are_outward():
    """A non-convex closed surface: PCA directions plus tree propagation give the analytic
    outward normals everywhere (the global sign from the centroid vote)."""
    p, n = _torus()
    est = estimate_normals(p, k=12)
    _assert_normals(est, n, 0.95)


def test_orienting_normals_of_random_signs_on_a_torus_turns_them_outward():
    p, n = _torus()
    rng = np.random.default_rng(3)
    signs = rng.choice([-1.0, 1.0], size=(len(p), 1))
    _assert_normals(orient_normals(p, n * signs, k=12), n, 1 - 1e-12)


def test_normals_towards_a_viewpoint():
    """A noisy plane patch, seen from above: every normal points up."""
    rng = np.random.default_rng(4)
    p = np.column_stack([rng.uniform(-1, 1, (500, 2)), rng.normal(0, 1e-3, 500)])
    est = estimate_normals(p, k=10, viewpoint=[0.0, 0.0, 5.0])
    assert np.all(est[:, 2] > 0.95)
    below = estimate_normals(p, k=10, viewpoint=[0.0, 0.0, -5.0])
    assert np.all(below[:, 2] < -0.95)


def test_a_viewpoint_that_is_not_a_point_in_space_is_refused():
    rng = np.random.default_rng(4)
    p = np.column_stack([rng.uniform(-1, 1, (500, 2)), rng.normal(0, 1e-3, 500)])
    est = estimate_normals(p, k=10, viewpoint=[0.0, 0.0, 5.0])
    with pytest.raises(ValueError, match="viewpoint"):
        orient_normals(p, est, viewpoint=[0.0, 1.0])


def test_separate_parts_are_oriented_each():
    """Two spheres far apart: two components of the neighbour graph, each outward."""
    a = _sphere_points(400, seed=5)
    b = _sphere_points(400, seed=6) + [10.0, 0.0, 0.0]
    est = estimate_normals(np.concatenate([a, b]), k=10)
    _assert_normals(est, np.concatenate([a, b - [10.0, 0.0, 0.0]]), 0.95)


def test_face_normals_area_weighted_against_a_hand_case():
    # Two triangles sharing the edge (0, 1): one in z = 0 (area 1/2), one in y = 0 (area 1)
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 2]])
    f = np.array([[0, 1, 2], [0, 3, 1]])
    n = face_normals_at_vertices(v, f)
    # cross products (0, 0, 1) and (0, 2, 0): twice each area times its unit normal
    shared = np.array([0.0, 2.0, 1.0]) / np.sqrt(5.0)
    np.testing.assert_allclose(n[0], shared, atol=1e-15)
    np.testing.assert_allclose(n[1], shared, atol=1e-15)
    np.testing.assert_allclose(n[2], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(n[3], [0, 1, 0], atol=1e-15)


def test_a_vertex_in_no_face_has_a_zero_face_normal():
    """(load_scan and as_scan fill such a row by PCA.)"""
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 2]])
    f = np.array([[0, 1, 2], [0, 3, 1]])
    v5 = np.vstack([v, [[5.0, 5.0, 5.0]]])
    assert np.all(face_normals_at_vertices(v5, f)[4] == 0)


def test_binary_ply_point_cloud_with_float32_normals(tmp_path):
    p = _sphere_points(300, seed=7)
    rows = np.zeros(len(p), dtype=[(c, "<f4") for c in ("x", "y", "z", "nx", "ny", "nz")])
    for i, c in enumerate("xyz"):
        rows[c], rows["n" + c] = p[:, i], p[:, i]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(p)}\n"
              + "".join(f"property float {c}\n" for c in ("x", "y", "z", "nx", "ny", "nz"))
              + "end_header\n")
    path = tmp_path / "scanner.ply"
    path.write_bytes(header.encode() + rows.tobytes())
    scan = load_scan(path)
    assert scan.normals_from == "file" and scan.points.dtype == np.float64
    np.testing.assert_allclose(scan.points, p, atol=1e-7)
    np.testing.assert_allclose(scan.normals, p, atol=1e-6)


@pytest.mark.parametrize("name", ["bunny.off", "spot.ply", "cow-low-resolution.obj"])
def test_shared_meshes_keep_load_mesh_order(name):
    """A scan read from a mesh file has `load_mesh`'s vertices and faces, in its order (so
    that vertex indices, landmarks among them, mean the same in both)."""
    from benchmarks._common import MESH_DIR
    from reddeform_jax._io.mesh import load_mesh

    path = MESH_DIR / name
    if not path.is_file():
        pytest.skip(f"{path} not found")
    scan, mesh = load_scan(path), load_mesh(path)
    np.testing.assert_array_equal(scan.points, mesh.vertices)
    np.testing.assert_array_equal(scan.faces, mesh.faces)
    assert scan.normals_from == "faces"
    # area-weighted against trimesh's angle-weighted vertex normals: close, same side
    assert np.mean(np.sum(scan.normals * mesh.vertex_normals, axis=1) > 0.9) > 0.99
