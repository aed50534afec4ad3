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


@pytest.mark.parametrize("writer", [_write_ply, _write_obj], ids=["ply", "obj"])
def test_mesh_normals_from_faces_and_from_the_file(tmp_path, writer):
    sphere = trimesh.creation.icosphere(3)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    ext = writer.__name__[-3:]
    scan = load_scan(writer(tmp_path / f"m.{ext}", v, faces=f))
    assert scan.normals_from == "faces"
    np.testing.assert_array_equal(scan.faces, f)
    _assert_normals(scan.normals, v / np.linalg.norm(v, axis=1, keepdims=True), 0.999)
    given = np.tile([0.0, 0.0, 2.0], (len(v), 1))
    with_normals = load_scan(writer(tmp_path / f"n.{ext}", v, given, f))
    assert with_normals.normals_from == "file"
    np.testing.assert_allclose(with_normals.normals, given / 2, rtol=1e-12)
    # normals="faces" overrides the file's; "pca" ignores both
    assert load_scan(tmp_path / f"n.{ext}", normals="faces").normals_from == "faces"
    pca = load_scan(tmp_path / f"n.{ext}", normals="pca")
    assert pca.normals_from == "pca" and pca.faces is not None


def test_off_mesh_through_trimesh(tmp_path):
    sphere = trimesh.creation.icosphere(2)
    path = tmp_path / "m.off"
    sphere.export(path)
    scan = load_scan(path)
    assert scan.normals_from == "faces" and len(scan.faces) == len(sphere.faces)


@pytest.mark.parametrize("delimiter", [" ", ","])
def test_xyz(tmp_path, delimiter):
    p = _sphere_points(400, seed=2)
    n = p.copy()
    np.savetxt(tmp_path / "n.xyz", np.hstack([p, n]), delimiter=delimiter,
               header="x y z nx ny nz")
    scan = load_scan(tmp_path / "n.xyz")
    assert scan.normals_from == "file"
    np.testing.assert_allclose(scan.points, p, rtol=1e-12)
    np.testing.assert_allclose(scan.normals, n, rtol=1e-12)
    np.savetxt(tmp_path / "p.xyz", p, delimiter=delimiter)
    plain = load_scan(tmp_path / "p.xyz")
    assert plain.normals_from == "pca"
    _assert_normals(plain.normals, p, 0.98)
    # six columns that are not unit vectors are colours, not normals
    colours = np.hstack([p, np.tile([255.0, 128.0, 0.0], (len(p), 1))])
    np.savetxt(tmp_path / "rgb.xyz", colours, delimiter=delimiter)
    assert load_scan(tmp_path / "rgb.xyz").normals_from == "pca"
    with pytest.raises(ValueError, match="zero length"):
        np.savetxt(tmp_path / "z.xyzn", np.hstack([p, np.zeros_like(p)]), delimiter=delimiter)
        load_scan(tmp_path / "z.xyzn")


def test_file_errors(tmp_path):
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


def test_as_scan_and_its_errors():
    p = _sphere_points(100)
    s = as_scan(p, normals=3 * p)
    assert s.normals_from == "file"
    np.testing.assert_allclose(s.normals, p, rtol=1e-12)
    assert as_scan(p).normals_from == "pca"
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
    # also when every input normal starts with a random sign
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
    # a vertex in no face has a zero row, and load/as_scan fill it by PCA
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
