"""Pictures of meshes with matplotlib, headless (Agg): shaded triangles, before and after.

Shading is Lambert (``ambient + diffuse * max(0, n . l)``) with one light fixed relative to
the camera, so both panels are lit the same way whatever the pose. The projection is
orthographic with equal axes over the union of both meshes' bounding boxes, so the two
panels share one scale. Meshes with consistent winding are drawn with back faces culled
(which also keeps matplotlib's painter's sort from showing hidden faces); others are shaded
two-sided.
"""

from __future__ import annotations

import io
import os

import matplotlib

# Headless (no display needed), chosen before pyplot is imported; a notebook's inline
# backend (ipykernel sets MPLBACKEND="module://matplotlib_inline...") is kept, so that
# figures made with `figure_before_after` or `draw_mesh` show in the notebook.
if not os.environ.get("MPLBACKEND", "").startswith("module://"):
    matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from ._mesh import atomic_write_bytes  # noqa: E402

__all__ = [
    "render_before_after",
    "figure_before_after",
    "draw_mesh",
    "scene_bounds",
    "lambert_shade",
    "view_frame",
]

BEFORE_RGB = (0.62, 0.70, 0.80)
AFTER_RGB = (0.90, 0.62, 0.38)
HANDLE_FACE_RGB = (0.85, 0.12, 0.16)
TARGET_RGB = "#111111"
MAX_TARGET_MARKS = 120


def view_frame(elev: float, azim: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors ``(eye, up, right)`` of matplotlib's camera at ``elev``/``azim`` degrees;
    ``eye`` points from the scene towards the viewer."""
    e, a = np.deg2rad(elev), np.deg2rad(azim)
    eye = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    up = np.array([-np.sin(e) * np.cos(a), -np.sin(e) * np.sin(a), np.cos(e)])
    return eye, up, np.cross(up, eye)


def lambert_shade(
    normals: np.ndarray, light: np.ndarray, rgb, *, ambient: float = 0.28, two_sided=False
) -> np.ndarray:
    """Per-face RGBA `(F, 4)` for unit face ``normals`` `(F, 3)` lit from unit ``light``;
    ``rgb`` is one colour `(3,)` or one per face `(F, 3)`."""
    cos = normals @ light
    cos = np.abs(cos) if two_sided else np.maximum(cos, 0.0)
    intensity = ambient + (1.0 - ambient) * cos
    colors = np.empty((len(normals), 4))
    rgb = np.broadcast_to(np.asarray(rgb, dtype=np.float64), (len(normals), 3))
    colors[:, :3] = np.clip(rgb * intensity[:, None], 0.0, 1.0)
    colors[:, 3] = 1.0
    return colors


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def _winding_consistent(faces: np.ndarray) -> bool:
    # Consistent winding: every directed edge appears at most once.
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return len(np.unique(e, axis=0)) == len(e)


def _draw_mesh(ax, vertices, faces, rgb, eye, light, cull: bool, marked=None):
    """Add shaded triangles to ``ax``; faces flagged in ``marked`` `(F,)` get the handle
    colour."""
    normals = _face_normals(vertices, faces)
    rgbs = np.broadcast_to(np.asarray(rgb, dtype=np.float64), (len(faces), 3)).copy()
    if marked is not None:
        rgbs[marked] = HANDLE_FACE_RGB
    if cull:
        front = normals @ eye > 0
        if front.any():  # an inward-oriented mesh would lose every face: keep them then
            faces, normals, rgbs = faces[front], normals[front], rgbs[front]
    colors = lambert_shade(normals, light, rgbs, two_sided=not cull)
    # Edges in the face colour close the hairline gaps that antialiasing leaves.
    poly = Poly3DCollection(vertices[faces], facecolors=colors, edgecolors=colors,
                            linewidths=0.3)
    poly.set_zorder(1)
    ax.add_collection3d(poly)


def _light(eye, up, right) -> np.ndarray:
    light = eye + 0.7 * up - 0.45 * right  # upper left of the viewer, same in every panel
    return light / np.linalg.norm(light)


def _handle_faces(faces: np.ndarray, num_vertices: int, handles) -> np.ndarray | None:
    if handles is None or not len(handles):
        return None
    is_handle = np.zeros(num_vertices, dtype=bool)
    is_handle[np.asarray(handles)] = True
    return is_handle[faces].all(axis=1)


def scene_bounds(*point_sets, pad: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)``, each `(3,)`: the bounding box of all ``point_sets`` (each `(N_i, 3)`),
    padded by ``pad`` of its extent; pass it to `draw_mesh` so that several panels share one
    scale."""
    both = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in point_sets])
    lo, hi = both.min(axis=0), both.max(axis=0)
    span = np.maximum(hi - lo, 1e-3 * max(float(np.max(hi - lo)), 1e-12))
    return lo - pad * span, hi + pad * span


def draw_mesh(
    ax,
    vertices,
    faces,
    *,
    color=BEFORE_RGB,
    handles=None,
    targets=None,
    bounds=None,
    label: str | None = None,
    elev: float = 24.0,
    azim: float = -58.0,
    zoom: float = 1.25,
):
    """Draw one shaded mesh into the 3D matplotlib Axes ``ax`` and return ``ax``.

    **Arguments:**
    - `ax`: an Axes made with ``projection="3d"`` (e.g. ``fig.add_subplot(1, 2, 1,
      projection="3d")``).
    - `vertices` `(N, 3)`, `faces` `(F, 3)` int: the triangle mesh (numpy or JAX arrays).
    - `color`: RGB in [0, 1] of the surface (`BEFORE_RGB` by default; `AFTER_RGB` is the
      deformed colour used by `render_before_after`).
    - `handles` `(L,)` vertex indices: triangles whose three vertices are all handles are
      drawn red. `targets` `(L', 3)`: drawn as black dots over the surface (at most
      `MAX_TARGET_MARKS`).
    - `bounds`: ``(lo, hi)`` from `scene_bounds`, to share one scale between panels; by
      default the mesh's own (and the targets') bounding box.
    - `label`: a caption at the top of the panel. `elev`, `azim`: the camera in degrees
      (matplotlib's convention); the light is fixed relative to the camera.

    The projection is orthographic with equal scale on all three axes; axes are hidden.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    eye, up, right = view_frame(elev, azim)
    extra = [] if targets is None else [np.asarray(targets, dtype=np.float64).reshape(-1, 3)]
    lo, hi = scene_bounds(vertices, *extra) if bounds is None else map(np.asarray, bounds)
    ax.set_proj_type("ortho")
    ax.view_init(elev=elev, azim=azim)
    ax.computed_zorder = False  # target marks drawn over the surface, always visible
    marked = _handle_faces(faces, len(vertices), handles)
    _draw_mesh(ax, vertices, faces, color, eye, _light(eye, up, right),
               _winding_consistent(faces), marked)
    if targets is not None and len(targets):
        t = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
        t = t[:: max(1, -(-len(t) // MAX_TARGET_MARKS))]
        ax.scatter(*t.T, s=6, c=TARGET_RGB, marker="o", depthshade=False, zorder=4,
                   linewidths=0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(hi - lo), zoom=zoom)  # equal scale on all three axes
    ax.set_axis_off()
    if label:
        ax.text2D(0.5, 0.97, label, transform=ax.transAxes, ha="center", va="top",
                  fontsize=11)
    return ax


def figure_before_after(
    faces,
    before,
    after,
    *,
    handles=None,
    targets=None,
    title: str | None = None,
    summary: str | None = None,
    labels: tuple[str, str] = ("before (rest pose)", "after"),
    target_label: str = "handle targets",
    elev: float = 24.0,
    azim: float = -58.0,
    dpi: int = 110,
    width: float = 11.0,
):
    """The before/after picture of `render_before_after` as a matplotlib `Figure` (for a
    notebook, or to add to before saving); same arguments, plus `labels` for the two
    panels, `target_label` for what the black dots are, and the figure `width` in inches.
    Close it with ``plt.close(fig)`` when done."""
    faces = np.asarray(faces, dtype=np.int64)
    before = np.asarray(before, dtype=np.float64)
    after = np.asarray(after, dtype=np.float64)
    extra = [np.asarray(targets, dtype=np.float64)] if targets is not None else []
    bounds = scene_bounds(before, after, *extra)

    has_note = handles is not None and len(handles) > 0
    lines = (summary.count("\n") + 1 if summary else 0) + has_note
    fig = plt.figure(figsize=(width, width * 5.0 / 11.0 + 0.16 * lines), dpi=dpi)
    fig.patch.set_facecolor("white")
    bottom = 0.02 + 0.032 * lines
    top = 0.90 if title else 0.96
    panels = [(before, BEFORE_RGB, labels[0], None), (after, AFTER_RGB, labels[1], targets)]
    for i, (verts, rgb, label, marks) in enumerate(panels):
        ax = fig.add_axes([0.005 + 0.5 * i, bottom, 0.49, top - bottom], projection="3d")
        draw_mesh(ax, verts, faces, color=rgb, handles=handles, targets=marks, bounds=bounds,
                  label=label, elev=elev, azim=azim)
    if title:
        fig.suptitle(title, fontsize=13, y=0.985)
    if has_note:
        note = "red: handle region" + (f"   black dots: {target_label}" if targets is not None
                                         else "")
        fig.text(0.03, 0.015, note, fontsize=8, va="bottom", color="#555555")
    if summary:
        y = 0.015 + (0.032 if has_note else 0.0)
        fig.text(0.03, y, summary, family="monospace", fontsize=8.5, va="bottom")
    return fig


def render_before_after(
    path,
    faces,
    before,
    after,
    *,
    handles=None,
    targets=None,
    title: str | None = None,
    summary: str | None = None,
    elev: float = 24.0,
    azim: float = -58.0,
    dpi: int = 110,
) -> None:
    """Write a PNG: the rest shape ``before`` `(N, 3)` and the deformed ``after`` `(N, 3)`
    (same triangles ``faces`` `(F, 3)`) side by side, on one shared scale.

    Triangles whose vertices are all in ``handles`` `(L,)` are drawn red in both panels;
    ``targets`` `(L, 3)` are marked in the right panel (black dots, at most
    `MAX_TARGET_MARKS` of them), so a reader can see whether the handles landed.
    ``title`` goes on top, ``summary`` (monospace, a few lines) at the bottom. The file
    is written atomically. `figure_before_after` returns the same picture as a Figure.
    """
    fig = figure_before_after(faces, before, after, handles=handles, targets=targets,
                              title=title, summary=summary, elev=elev, azim=azim, dpi=dpi)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, facecolor="white")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
