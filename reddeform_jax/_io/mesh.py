"""Mesh files in and out, through trimesh (no hand-written parsers).

`load_mesh` reads anything trimesh reads (OBJ, OFF, PLY, STL, GLB, ...) and keeps the
file's vertex order, so vertex indices in a handle file mean what the file says.
`save_mesh` writes atomically: the bytes go to a temporary file in the target folder,
which then replaces the target in one `os.replace`, so a failure never leaves a partial
file and never clobbers an existing one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import trimesh

__all__ = ["load_mesh", "save_mesh", "atomic_write_bytes", "write_temp", "MESH_SAVE_FORMATS"]

#: File suffixes `save_mesh` can write (trimesh's mesh exporters).
MESH_SAVE_FORMATS = ("obj", "off", "ply", "stl", "glb", "gltf")


def load_mesh(path) -> trimesh.Trimesh:
    """Read a triangle mesh from ``path``, vertices in file order.

    Scenes with several parts are concatenated into one mesh. Raises `ValueError` naming
    the file when it is missing, unreadable, not a mesh, empty, or has NaN/inf vertices.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"mesh file not found: {path}")
    if not path.is_file():
        raise ValueError(f"mesh path is not a file: {path}")
    suffix = path.suffix.lower().lstrip(".")
    kwargs = {"maintain_order": True} if suffix == "obj" else {}
    try:
        # process=False keeps vertices as written (no merging, no re-ordering).
        mesh = trimesh.load(str(path), force="mesh", process=False, **kwargs)
    except Exception as e:  # trimesh raises many types for unknown or corrupt files
        raise ValueError(f"cannot read mesh {path}: {_one_line(e)}") from None
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"cannot read mesh {path}: not a triangle mesh")
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise ValueError(f"mesh {path} is empty (no vertices or no faces)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"mesh {path} has NaN or inf vertex coordinates")
    return mesh


def save_mesh(mesh: trimesh.Trimesh, path) -> Path:
    """Write ``mesh`` to ``path`` atomically; the suffix picks the format.

    Raises `ValueError` for an unknown suffix or a missing folder (nothing is written).
    Returns the path written.
    """
    path = Path(path)
    suffix = path.suffix.lower().lstrip(".")
    if suffix not in MESH_SAVE_FORMATS:
        raise ValueError(
            f"cannot write {path}: unknown mesh format {path.suffix!r}; use one of "
            + ", ".join("." + s for s in MESH_SAVE_FORMATS)
        )
    data = mesh.export(file_type=suffix)
    if isinstance(data, str):
        data = data.encode("utf-8")
    atomic_write_bytes(path, data)
    return path


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder + `os.replace`."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ValueError(f"cannot write {path}: folder {folder} does not exist")
    tmp = write_temp(path, data)
    try:
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def write_temp(path: Path, data: bytes) -> str:
    """``data`` written and synced to a new temporary file beside ``path`` (a hidden name
    made from it), for an atomic rename onto ``path``; returns the temporary path."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
    except BaseException:
        os.unlink(tmp)
        raise
    return tmp


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return text if len(text) <= 200 else text[:197] + "..."
