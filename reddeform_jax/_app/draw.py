"""Pictures of meshes with matplotlib, headless (Agg): shaded triangles, before and after.

Shading is Lambert (``ambient + diffuse * max(0, n . l)``) with one light fixed relative to
the camera, so both panels are lit the same way whatever the pose. The projection is
orthographic with equal axes; the two panels of a before/after picture share one scale
(one box size, one zoom), each centred on its own shape. The zoom is fitted: every vertex
and target, projected with the panel's own camera, lands inside the panel with a margin
(matplotlib draws a 3D Axes in the largest square of its rectangle and clips there, so a
fixed zoom crops long shapes seen at an angle). Meshes with consistent winding are drawn
with back faces culled (which also keeps matplotlib's painter's sort from showing hidden
faces); others are shaded two-sided.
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
from mpl_toolkits.mplot3d import proj3d  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from .._io.mesh import atomic_write_bytes  # noqa: E402

__all__ = [
    "render_before_after",
    "png_before_after",
    "figure_before_after",
    "draw_mesh",
    "scene_bounds",
    "lambert_shade",
    "view_frame",
    "projected_pixels",
    "fit_zoom",
]

BEFORE_RGB = (0.62, 0.70, 0.80)
AFTER_RGB = (0.90, 0.62, 0.38)
HANDLE_FACE_RGB = (0.85, 0.12, 0.16)
TARGET_RGB = "#111111"
MAX_TARGET_MARKS = 120
#: Free space kept between the drawn shape and the panel's edges, as fractions of the
#: panel: on the left, right and bottom, and at the top (where the panel's label goes).
MARGIN, TOP_MARGIN = 0.04, 0.10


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
    # Consistent winding: every directed edge appears at most once. Each edge as one
    # integer key, so that one 1-D sort finds repeats (rows sorted as records are slow).
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    keys = np.sort(e[:, 0] * (int(e.max(initial=0)) + 1) + e[:, 1])
    return not np.any(keys[1:] == keys[:-1])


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


def _centred_bounds(points: np.ndarray, span: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A box of size ``span`` `(3,)` centred on the bounding box of ``points``."""
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    return centre - 0.5 * span, centre + 0.5 * span


def projected_pixels(ax, points) -> np.ndarray:
    """`(N, 2)` display (pixel) coordinates of ``points`` `(N, 3)` seen through the 3D
    Axes ``ax``'s current camera, limits and zoom: where matplotlib draws them."""
    ax.apply_aspect()  # the square "active" box that matplotlib draws a 3D Axes in
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    x, y, _ = proj3d.proj_transform(p[:, 0], p[:, 1], p[:, 2], ax.get_proj())
    return ax.transData.transform(np.column_stack([x, y]))


def _room_factor(ax, points, margin: float, top_margin: float) -> float:
    """By how much the current zoom can grow (> 1) or must shrink (< 1) for ``points`` to
    fill ``ax`` up to the margins. The projection scales about the panel's centre."""
    px = projected_pixels(ax, points)
    box = ax.bbox
    cx, cy = 0.5 * (box.x0 + box.x1), 0.5 * (box.y0 + box.y1)
    room = np.array([  # from the centre to each usable edge: left, right, bottom, top
        (0.5 - margin) * box.width, (0.5 - margin) * box.width,
        (0.5 - margin) * box.height, (0.5 - top_margin) * box.height,
    ])
    reach = np.array([cx - px[:, 0].min(), px[:, 0].max() - cx,
                      cy - px[:, 1].min(), px[:, 1].max() - cy])
    reach = np.maximum(reach, 1e-9 * max(box.width, box.height))
    return float(np.min(room / reach))


def fit_zoom(ax, points, *, margin: float = MARGIN, top_margin: float = TOP_MARGIN) -> float:
    """The largest zoom of the 3D Axes ``ax`` (its limits and box aspect already set) at
    which every one of ``points`` `(N, 3)` projects inside the panel, ``margin`` of its
    size from the left, right and bottom edges and ``top_margin`` from the top. Leaves
    ``ax`` at that zoom and returns it."""
    zoom = 1.0
    aspect = _aspect_of(ax)
    for _ in range(3):  # linear in the zoom: the second pass only absorbs round-off
        ax.set_box_aspect(aspect, zoom=zoom)
        factor = _room_factor(ax, points, margin, top_margin)
        if abs(factor - 1.0) < 1e-3:
            break
        zoom *= factor
    ax.set_box_aspect(aspect, zoom=zoom)
    return zoom


def _aspect_of(ax) -> tuple[float, float, float]:
    """The box aspect that gives equal scale on all three axes: the limits' extents."""
    return tuple(float(np.diff(lim)[0]) for lim in (ax.get_xlim(), ax.get_ylim(),
                                                    ax.get_zlim()))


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
    zoom: float | None = None,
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
    - `zoom`: matplotlib's 3D zoom; `None` (default) fits it (`fit_zoom`) so that the
      whole mesh and its targets are inside the panel with a margin, or, when `bounds` are
      given, the whole box of `bounds` (so panels that share `bounds` share the zoom too).

    The projection is orthographic with equal scale on all three axes; axes are hidden.
    Fitting reads the Axes' size in the figure, so make the figure and place the Axes
    first (as ``fig.add_subplot`` does).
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
    ax.set_box_aspect(tuple(hi - lo), zoom=1.0 if zoom is None else zoom)  # equal scale
    if zoom is None:
        corners = np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), -1).reshape(-1, 3)
        fit_zoom(ax, corners if bounds is not None else np.concatenate([vertices, *extra]))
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
    extra = [np.asarray(targets, dtype=np.float64).reshape(-1, 3)] if targets is not None else []
    # One box size for both panels (the larger extent on each axis), each panel's box
    # centred on its own shape: one scale, and neither shape pushed to a corner.
    shown = [before, np.concatenate([after, *extra])]
    lo, hi = zip(*(scene_bounds(p) for p in shown))
    span = np.max(np.array(hi) - np.array(lo), axis=0)

    has_note = handles is not None and len(handles) > 0
    lines = (summary.count("\n") + 1 if summary else 0) + has_note
    fig = plt.figure(figsize=(width, width * 5.0 / 11.0 + 0.16 * lines), dpi=dpi)
    fig.patch.set_facecolor("white")
    bottom = 0.02 + 0.032 * lines
    top = 0.90 if title else 0.96
    panels = [(before, BEFORE_RGB, labels[0], None), (after, AFTER_RGB, labels[1], targets)]
    axes = []
    for i, (verts, rgb, label, marks) in enumerate(panels):
        ax = fig.add_axes([0.005 + 0.5 * i, bottom, 0.49, top - bottom], projection="3d")
        draw_mesh(ax, verts, faces, color=rgb, handles=handles, targets=marks,
                  bounds=_centred_bounds(shown[i], span), label=label, elev=elev,
                  azim=azim, zoom=1.0)
        axes.append(ax)
    zoom = min(fit_zoom(ax, points) for ax, points in zip(axes, shown))  # one scale
    for ax in axes:
        ax.set_box_aspect(_aspect_of(ax), zoom=zoom)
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
    is written atomically. `figure_before_after` returns the same picture as a Figure,
    `png_before_after` as PNG bytes.
    """
    atomic_write_bytes(path, png_before_after(
        faces, before, after, handles=handles, targets=targets, title=title,
        summary=summary, elev=elev, azim=azim, dpi=dpi,
    ))


def png_before_after(faces, before, after, *, dpi: int = 110, **kwargs) -> bytes:
    """The picture of `render_before_after` as PNG bytes (same arguments, no path)."""
    fig = figure_before_after(faces, before, after, dpi=dpi, **kwargs)
    try:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi, facecolor="white")
    finally:
        plt.close(fig)
    return buf.getvalue()
