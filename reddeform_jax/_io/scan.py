"""Scans in: a mesh or a point cloud as points with unit normals, from a file or arrays
(design.md §7).

`load_scan` reads PLY and OBJ through trimesh's readers (which keep per-vertex normals,
also for files without faces), XYZ with numpy (trimesh's XYZ reader takes a fourth to
sixth column for colours, which would lose normals), and any other mesh format trimesh
reads through `reddeform_jax._io.mesh.load_mesh`. Points keep the file's order.

Where the normals come from (`Scan.normals_from`), in the order ``normals="auto"`` tries:

- ``"file"``: the file's per-vertex normals (PLY ``nx ny nz``, OBJ ``vn``, XYZ columns 4-6).
- ``"faces"``: the area-weighted mean of the adjacent faces' normals (the sum of their
  unnormalised cross products), oriented by the faces' winding. Vertices in no face take
  the PCA estimate below.
- ``"pca"``: local PCA: the direction of least variance of each point's ``k`` nearest
  neighbours (itself included; scipy's KD-tree), oriented consistently by propagation
  along a minimum spanning tree of the neighbour graph with edge cost ``1 - |n_i . n_j|``
  (Hoppe et al. 1992), flipping a child whose normal opposes its parent's. Each connected
  part is then turned as a whole so that ``sum_i n_i . (p_i - c)`` is positive, ``c`` the
  part's centroid: outward for a closed surface (the sum is then about three times the
  enclosed volume per unit area) and away from the concave side of an open one. With a
  ``viewpoint`` (the scanner's position) every normal is instead turned towards it.

Everything here is host code on concrete data (numpy), run once per scan.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial

from .mesh import _one_line, load_mesh

__all__ = [
    "Scan",
    "load_scan",
    "as_scan",
    "estimate_normals",
    "orient_normals",
    "face_normals_at_vertices",
    "SCAN_NORMALS",
]

#: What `load_scan` and `as_scan` accept for ``normals``.
SCAN_NORMALS = ("auto", "file", "faces", "pca")

# Extra columns of an XYZ file are normals when every row's is unit to this tolerance.
_UNIT_TOLERANCE = 1e-3


@dataclasses.dataclass(frozen=True)
class Scan:
    """A scan: ``points`` `(N, 3)` float64, unit ``normals`` `(N, 3)` float64, the mesh's
    ``faces`` `(F, 3)` int64 or None for a point cloud, and where the normals came from
    (``normals_from``: ``"file"``, ``"faces"`` or ``"pca"``)."""

    points: np.ndarray
    normals: np.ndarray
    faces: np.ndarray | None
    normals_from: str

    def __len__(self) -> int:
        return len(self.points)


def load_scan(path, *, normals: str = "auto", k: int = 16, viewpoint=None) -> Scan:
    """Read a scan from ``path``: a mesh or a point cloud (PLY, OBJ, XYZ; other mesh
    formats trimesh reads, such as OFF or STL, as meshes).

    ``normals`` picks their source (`SCAN_NORMALS`, see the module's docstring):
    ``"auto"`` takes the file's, else the faces', else PCA over ``k`` neighbours;
    ``"file"`` raises `ValueError` when the file has none; ``"faces"`` needs faces.
    ``viewpoint`` `(3,)` orients estimated normals towards a scanner position.

    Raises `ValueError` naming the file when it is missing or unreadable, has no points,
    has NaN/inf coordinates or normals, or has normals of zero length.
    """
    path = Path(path)
    _check_choice(normals)
    if not path.exists():
        raise ValueError(f"scan file not found: {path}")
    if not path.is_file():
        raise ValueError(f"scan path is not a file: {path}")
    suffix = path.suffix.lower().lstrip(".")
    try:
        if suffix == "ply":
            points, faces, file_normals = _read_ply(path)
        elif suffix == "obj":
            points, faces, file_normals = _read_obj(path)
        elif suffix in ("xyz", "xyzn"):
            points, faces, file_normals = _read_xyz(path, suffix)
        else:
            mesh = load_mesh(path)  # raises its own ValueError naming the file
            points, faces, file_normals = mesh.vertices, mesh.faces, None
    except ValueError as e:
        if str(path) in str(e):
            raise
        raise ValueError(f"cannot read scan {path}: {_one_line(e)}") from None
    except Exception as e:  # trimesh and numpy raise many types for corrupt files
        raise ValueError(f"cannot read scan {path}: {_one_line(e)}") from None
    return _scan(points, file_normals, faces, normals=normals, k=k, viewpoint=viewpoint,
                 where=f"scan {path}")


def as_scan(points, normals=None, faces=None, *, k: int = 16, viewpoint=None,
            name: str = "target_points") -> Scan:
    """A `Scan` from arrays: ``points`` `(N, 3)`, optional ``normals`` `(N, 3)` (used as
    given, normalised), optional ``faces`` `(F, 3)` (normals from them when ``normals``
    is None), else PCA normals over ``k`` neighbours. Raises `ValueError` for empty or
    non-finite input, wrong shapes, zero normals or face indices out of range."""
    return _scan(points, normals, faces, normals="auto", k=k, viewpoint=viewpoint, where=name)


def _scan(points, file_normals, faces, *, normals, k, viewpoint, where) -> Scan:
    k = _check_k(k)
    points = _as_points(points, where)
    faces = _as_faces(faces, len(points), where)
    if normals not in ("auto", "file"):
        file_normals = None  # not used, so not checked either
    if file_normals is not None:
        file_normals = _as_normals(file_normals, len(points), where)
    if normals == "file" and file_normals is None:
        raise ValueError(f"{where} has no normals (normals='file')")
    if normals == "faces" and faces is None:
        raise ValueError(f"{where} has no faces to take normals from (normals='faces')")
    if file_normals is not None and normals in ("auto", "file"):
        return Scan(points, file_normals, faces, "file")
    if faces is not None and normals in ("auto", "faces"):
        n = face_normals_at_vertices(points, faces)
        loose = ~np.any(n != 0, axis=1)  # in no face, or only in degenerate ones
        if np.any(loose):
            n[loose] = estimate_normals(points, k, viewpoint=viewpoint)[loose]
        return Scan(points, n, faces, "faces")
    return Scan(points, estimate_normals(points, k, viewpoint=viewpoint), faces, "pca")


def face_normals_at_vertices(vertices, faces) -> np.ndarray:
    """Unit vertex normals `(N, 3)` from triangles ``faces`` `(F, 3)`: the sum of the
    adjacent faces' cross products (each twice the face's area times its unit normal),
    normalised. Rows of vertices in no (non-degenerate) face are zero."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    acc = np.zeros_like(v)
    for corner in range(3):
        np.add.at(acc, f[:, corner], cross)
    return _unit_rows(acc)


def estimate_normals(points, k: int = 16, *, viewpoint=None) -> np.ndarray:
    """Unit normals `(N, 3)` by local PCA over each point's ``k`` nearest neighbours,
    oriented consistently (`orient_normals`). Needs at least 3 points."""
    points = _as_points(points, "points")
    k = _check_k(k)
    if len(points) < 3:
        raise ValueError(f"estimating normals needs at least 3 points, got {len(points)}")
    k = min(k, len(points))
    _, idx = scipy.spatial.cKDTree(points).query(points, k=k)
    near = points[idx]  # (N, k, 3)
    centred = near - near.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    _, vectors = np.linalg.eigh(cov)  # ascending eigenvalues
    return orient_normals(points, vectors[:, :, 0], neighbours=idx, viewpoint=viewpoint)


def orient_normals(points, normals, *, k: int = 16, neighbours=None, viewpoint=None
                   ) -> np.ndarray:
    """``normals`` `(N, 3)` with signs made consistent (see the module's docstring):
    towards ``viewpoint`` `(3,)` when given, else by propagation along a minimum spanning
    tree of the ``k``-nearest-neighbour graph (or of ``neighbours`` `(N, k)`), each part
    then turned to point away from its centroid. Returns unit rows."""
    p = np.asarray(points, np.float64)
    n = _unit_rows(np.asarray(normals, np.float64))
    if viewpoint is not None:
        view = np.asarray(viewpoint, np.float64)
        if view.shape != (3,) or not np.all(np.isfinite(view)):
            raise ValueError(f"viewpoint must be a finite (3,) position, got {viewpoint!r}")
        return np.where((np.sum(n * (view - p), axis=1) < 0)[:, None], -n, n)
    num = len(p)
    if num < 2:
        return n
    if neighbours is None:
        _, neighbours = scipy.spatial.cKDTree(p).query(p, k=min(_check_k(k), num))
    rows = np.repeat(np.arange(num), neighbours.shape[1])
    cols = np.asarray(neighbours).reshape(-1)
    keep = rows != cols
    rows, cols = rows[keep], cols[keep]
    # A small floor keeps every edge in the sparse graph (an exact zero would drop it).
    cost = 1.0 - np.abs(np.sum(n[rows] * n[cols], axis=1)) + 1e-9
    graph = scipy.sparse.coo_matrix((cost, (rows, cols)), shape=(num, num)).tocsr()
    graph = graph.maximum(graph.T)
    tree = scipy.sparse.csgraph.minimum_spanning_tree(graph)
    parts, label = scipy.sparse.csgraph.connected_components(tree, directed=False)
    # Every part's first node is its root; one search from an extra node joined to every
    # root gives each node its parent in its part's tree (a root is its own parent).
    roots = np.unique(label, return_index=True)[1]
    edges = tree.tocoo()
    joined = scipy.sparse.coo_matrix(
        (np.concatenate([edges.data, np.ones(parts)]),
         (np.concatenate([edges.row, np.full(parts, num)]),
          np.concatenate([edges.col, roots]))), shape=(num + 1, num + 1)).tocsr()
    _, parent = scipy.sparse.csgraph.breadth_first_order(
        joined, num, directed=False, return_predecessors=True)
    parent = parent[:num]
    parent[roots] = roots
    # A node's sign is the product of the flips along its path to the root, each flip
    # saying whether a normal opposes its parent's. Pointer jumping multiplies them up the
    # tree in O(log depth) vectorised rounds: `sign[i]` is the product from `i` up to
    # `up[i]` (exclusive), and a root, its own parent, keeps +1.
    sign = np.where(np.sum(n * n[parent], axis=1) < 0, -1.0, 1.0)
    up = parent
    while np.any(up != up[up]):
        sign, up = sign * sign[up], up[up]
    out = n * sign[:, None]
    # Each part turned as a whole: away from its centroid on balance.
    count = np.bincount(label, minlength=parts)
    centre = np.stack([np.bincount(label, p[:, d], parts) for d in range(3)], 1) / count[:, None]
    vote = np.bincount(label, np.sum(out * (p - centre[label]), axis=1), parts)
    return np.where((vote[label] < 0)[:, None], -out, out)


# ---------------------------------------------------------------------------------------
# Readers: (points (N, 3), faces (F, 3) or None, normals (N, 3) or None)
# ---------------------------------------------------------------------------------------


def _read_ply(path: Path):
    from trimesh.exchange.ply import load_ply

    with open(path, "rb") as f:
        kw = load_ply(f, prefer_color=None)
    return _from_kwargs(kw)


def _read_obj(path: Path):
    from trimesh.exchange.obj import load_obj

    with open(path) as f:
        kw = load_obj(f, maintain_order=True)
    if "geometry" not in kw:  # a point cloud: one set of kwargs
        return _from_kwargs(kw)
    parts = [_from_kwargs(g) for g in kw["geometry"].values()]
    if not parts:
        raise ValueError("no geometry in the file")
    offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
    points = np.concatenate([p[0] for p in parts])
    faces = [p[1] + o for p, o in zip(parts, offsets) if p[1] is not None]
    normals = [p[2] for p in parts]
    return (points, np.concatenate(faces) if faces else None,
            np.concatenate(normals) if all(x is not None for x in normals) else None)


def _from_kwargs(kw: dict):
    points = np.asarray(kw.get("vertices", np.zeros((0, 3))), np.float64).reshape(-1, 3)
    faces = kw.get("faces")
    faces = None if faces is None or len(faces) == 0 else np.asarray(faces, np.int64)
    normals = kw.get("vertex_normals")
    normals = None if normals is None or len(normals) == 0 else np.asarray(normals, np.float64)
    return points, faces, normals


def _read_xyz(path: Path, suffix: str):
    text = path.read_text()
    first = next((ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")), "")
    delimiter = "," if "," in first else None
    data = np.loadtxt(path, delimiter=delimiter, comments="#", ndmin=2, dtype=np.float64)
    if data.size == 0:
        return np.zeros((0, 3)), None, None
    if data.shape[1] < 3:
        raise ValueError(f"an XYZ file needs at least 3 columns, got {data.shape[1]}")
    normals = None
    if data.shape[1] >= 6:
        extra = data[:, 3:6]
        unit = np.all(np.abs(np.linalg.norm(extra, axis=1) - 1.0) <= _UNIT_TOLERANCE)
        if suffix == "xyzn" or unit:
            normals = extra
    elif suffix == "xyzn":
        raise ValueError(f"an XYZN file needs 6 columns, got {data.shape[1]}")
    return data[:, :3], None, normals


# ---------------------------------------------------------------------------------------
# Checks
# ---------------------------------------------------------------------------------------


def _check_choice(normals) -> None:
    if normals not in SCAN_NORMALS:
        raise ValueError(f"normals must be one of {', '.join(map(repr, SCAN_NORMALS))}; "
                         f"got {normals!r}")


def _check_k(k) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 3:
        raise ValueError(f"k (neighbours for normal estimation) must be an integer >= 3, "
                         f"got {k!r}")
    return int(k)


def _as_points(points, where: str) -> np.ndarray:
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: points must be an (N, 3) array of numbers: {e}") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{where}: points must have shape (N, 3), got {p.shape}")
    if len(p) == 0:
        raise ValueError(f"{where} is empty: it has no points")
    bad = ~np.all(np.isfinite(p), axis=1)
    if np.any(bad):
        raise ValueError(f"{where} has NaN or inf coordinates ({int(bad.sum())} of {len(p)} "
                         "points)")
    return p


def _as_normals(normals, num: int, where: str) -> np.ndarray:
    try:
        n = np.asarray(normals, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: normals must be an (N, 3) array of numbers: {e}") from None
    if n.shape != (num, 3):
        raise ValueError(f"{where}: normals must have shape ({num}, 3), one per point, "
                         f"got {n.shape}")
    if not np.all(np.isfinite(n)):
        raise ValueError(f"{where} has NaN or inf normals")
    norm = np.linalg.norm(n, axis=1)
    if np.any(norm == 0):
        raise ValueError(f"{where} has normals of zero length ({int(np.sum(norm == 0))} of "
                         f"{num}); pass normals='pca' to estimate them instead")
    return n / norm[:, None]


def _as_faces(faces, num: int, where: str) -> np.ndarray | None:
    if faces is None:
        return None
    f = np.asarray(faces)
    if f.size == 0:
        return None
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{where}: faces must be an (F, 3) integer array, got {f.shape} "
                         f"{f.dtype}")
    if f.min() < 0 or f.max() >= num:
        raise ValueError(f"{where}: face indices out of range [0, {num})")
    return f.astype(np.int64)


def _unit_rows(x: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    return np.where(norm > 0, x / np.where(norm > 0, norm, 1.0), 0.0)
