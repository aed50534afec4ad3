"""Handle files: which vertices are constrained and where they must go.

The format (the README's "Command line")::

    {"handles": [
      {"vertices": [0, 1, 2], "transform": [[1,0,0,0],[0,1,0,0],[0,0,1,0.5],[0,0,0,1]]},
      {"vertices": [10, 11],  "targets": [[0.1, 0.2, 0.3], [0.1, 0.3, 0.3]]}
    ]}

A ``transform`` is a 4x4 row-major matrix ``M`` applied to each listed vertex ``v`` as
``(M @ [v, 1])[:3]``; ``targets`` gives one target per listed vertex. A vertex may appear in
at most one handle. Vertices in no handle are free.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["load_handles", "parse_handles"]


def load_handles(path, vertices) -> tuple[np.ndarray, np.ndarray]:
    """Read a handle file and resolve it against the mesh ``vertices`` `(N, 3)`.

    Returns ``(vertex_indices, targets)``: `(L,)` int64 and `(L, 3)` float64, handles in
    file order. Raises `ValueError` with a one-line message for a missing or unreadable
    file, malformed JSON, or any problem `parse_handles` finds.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"handle file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"cannot read handle file {path}: {e}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"handle file {path} is not valid JSON: {e}") from None
    try:
        return parse_handles(data, vertices)
    except ValueError as e:
        raise ValueError(f"handle file {path}: {e}") from None


def parse_handles(data, vertices) -> tuple[np.ndarray, np.ndarray]:
    """Validate decoded handle JSON ``data`` against ``vertices`` `(N, 3)`.

    Checks: a top-level object with a non-empty list ``"handles"``; each handle an object
    with a non-empty list of integer ``"vertices"`` in ``0 .. N-1`` and exactly one of a
    finite 4x4 ``"transform"`` or finite ``"targets"`` with one ``[x, y, z]`` per vertex;
    no vertex in two places. Returns ``(vertex_indices (L,), targets (L, 3))``.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    num = len(vertices)
    if not isinstance(data, dict) or "handles" not in data:
        raise ValueError('expected a JSON object with a "handles" list')
    handles = data["handles"]
    if not isinstance(handles, list) or not handles:
        raise ValueError('"handles" must be a non-empty list')
    all_idx, all_targets = [], []
    seen: dict[int, int] = {}
    for h, handle in enumerate(handles):
        where = f"handles[{h}]"
        if not isinstance(handle, dict):
            raise ValueError(f"{where} must be an object")
        unknown = set(handle) - {"vertices", "transform", "targets", "name"}
        if unknown:
            raise ValueError(f"{where} has unknown keys {sorted(unknown)}")
        idx = _vertex_indices(handle.get("vertices"), num, where)
        for i in idx:
            if i in seen:
                other = "the same handle" if seen[i] == h else f"handles[{seen[i]}]"
                raise ValueError(f"{where}: vertex {i} already appears in {other}")
            seen[i] = h
        has_t, has_m = "targets" in handle, "transform" in handle
        if has_t == has_m:
            raise ValueError(f'{where} needs exactly one of "transform" or "targets"')
        if has_m:
            m = _finite_array(handle["transform"], (4, 4), f"{where}.transform", "a 4x4 matrix")
            homogeneous = np.concatenate([vertices[idx], np.ones((len(idx), 1))], axis=1)
            targets = (homogeneous @ m.T)[:, :3]
        else:
            targets = _finite_array(
                handle["targets"], (len(idx), 3), f"{where}.targets",
                f"{len(idx)} rows of [x, y, z] (one per vertex)",
            )
        all_idx.append(np.asarray(idx, dtype=np.int64))
        all_targets.append(targets)
    return np.concatenate(all_idx), np.concatenate(all_targets, axis=0)


def _vertex_indices(value, num: int, where: str) -> list[int]:
    if not isinstance(value, list) or not value:
        raise ValueError(f'{where}.vertices must be a non-empty list of vertex indices')
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"{where}.vertices: {v!r} is not an integer vertex index")
        if not 0 <= v < num:
            raise ValueError(
                f"{where}.vertices: index {v} is out of range (the mesh has {num} vertices)"
            )
        out.append(v)
    return out


def _finite_array(value, shape, where: str, what: str) -> np.ndarray:
    def numeric(x):
        if isinstance(x, list):
            return all(numeric(y) for y in x)
        return isinstance(x, (int, float)) and not isinstance(x, bool)

    if not isinstance(value, list) or not numeric(value):
        raise ValueError(f"{where} must be {what} of numbers")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except ValueError:
        raise ValueError(f"{where} must be {what}; its rows have different lengths") from None
    if arr.shape != shape:
        raise ValueError(f"{where} must be {what}, got shape {arr.shape}")
    if not all(math.isfinite(x) for x in arr.reshape(-1)):
        raise ValueError(f"{where} contains NaN or inf")
    return arr
