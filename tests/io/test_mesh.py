"""Mesh I/O through trimesh: round trips, clear errors, atomic writes."""

import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from reddeform_jax._io.mesh import load_mesh, save_mesh

SHARED_MESHES = Path(__file__).resolve().parents[2].parent / "shared" / "meshes"


@pytest.fixture
def sphere():
    return trimesh.creation.icosphere(subdivisions=1)


@pytest.mark.parametrize("suffix", ["obj", "ply", "off", "stl"])
def test_round_trip(tmp_path, sphere, suffix):
    path = save_mesh(sphere, tmp_path / f"m.{suffix}")
    back = load_mesh(path)
    assert len(back.faces) == len(sphere.faces)
    if suffix != "stl":  # STL stores triangle soup: vertex order is not kept
        np.testing.assert_allclose(back.vertices, sphere.vertices, atol=1e-6)
        np.testing.assert_array_equal(back.faces, sphere.faces)


@pytest.mark.parametrize("suffix", ["obj", "ply", "off", "stl"])
def test_a_save_leaves_no_temporary_file(tmp_path, sphere, suffix):
    save_mesh(sphere, tmp_path / f"m.{suffix}")
    assert [p.name for p in tmp_path.iterdir()] == [f"m.{suffix}"], "no temp files left"


def test_obj_vertex_order_is_kept(tmp_path):
    # Duplicate vertices and texture coordinates must not re-order or merge vertices.
    text = ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
            "f 1/1 2/2 3/3\nf 4/1 3/3 2/2\n")
    (tmp_path / "a.obj").write_text(text)
    m = load_mesh(tmp_path / "a.obj")
    np.testing.assert_array_equal(m.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0]])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [3, 2, 1]])


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        load_mesh(tmp_path / "nope.obj")


def test_folder_is_not_a_mesh(tmp_path):
    with pytest.raises(ValueError, match="not a file"):
        load_mesh(tmp_path)


@pytest.mark.parametrize(
    "name, content",
    [("bad.obj", b""), ("bad.off", b"OFF\n3 1 0\n0 0 0\n"), ("bad.xyzzy", b"hello"),
     ("bad.ply", b"\x00\x01garbage")],
)
def test_unreadable_or_empty(tmp_path, name, content):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(ValueError, match=r"cannot read|empty"):
        load_mesh(tmp_path / name)


def test_nan_vertices(tmp_path):
    (tmp_path / "n.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match="NaN or inf"):
        load_mesh(tmp_path / "n.obj")


def test_save_refuses_unknown_suffix_and_missing_folder(tmp_path, sphere):
    with pytest.raises(ValueError, match="unknown mesh format"):
        save_mesh(sphere, tmp_path / "m.xyzzy")
    with pytest.raises(ValueError, match="does not exist"):
        save_mesh(sphere, tmp_path / "nowhere" / "m.obj")
    assert list(tmp_path.iterdir()) == []


def test_failed_save_leaves_existing_file_untouched(tmp_path, sphere, monkeypatch):
    target = tmp_path / "m.obj"
    target.write_text("precious")

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        save_mesh(sphere, target)
    assert target.read_text() == "precious"
    assert [p.name for p in tmp_path.iterdir()] == ["m.obj"], "temp file cleaned up"


@pytest.mark.skipif(not SHARED_MESHES.is_dir() or not any(SHARED_MESHES.glob("*.o*")),
                    reason="shared test meshes not present")
def test_shared_meshes_load():
    for path in sorted(SHARED_MESHES.iterdir()):
        if path.suffix in (".off", ".obj", ".ply") and path.stat().st_size < 300_000:
            mesh = load_mesh(path)
            assert len(mesh.vertices) > 0 and len(mesh.faces) > 0
