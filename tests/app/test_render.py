"""The picture helpers: one mesh into a given Axes, before/after as a Figure and as a PNG."""

import matplotlib.pyplot as plt
import numpy as np
import trimesh

from reddeform_jax.render import (
    draw_mesh,
    figure_before_after,
    projected_pixels,
    render_before_after,
    scene_bounds,
)


def _box():
    mesh = trimesh.creation.box(extents=(2.0, 1.0, 1.0))
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def test_draw_mesh_into_given_axes_with_equal_scale():
    v, f = _box()
    fig = plt.figure()
    ax = fig.add_subplot(projection="3d")
    assert draw_mesh(ax, v, f, handles=[0, 1, 2], targets=v[:3] + 0.1, label="box") is ax
    assert len(ax.collections) == 2  # the triangles and the target marks
    lo, hi = np.array([ax.get_xlim(), ax.get_ylim(), ax.get_zlim()]).T
    np.testing.assert_allclose(ax.get_box_aspect() / ax.get_box_aspect()[0],
                               (hi - lo) / (hi - lo)[0], rtol=1e-6)
    plt.close(fig)


def test_scene_bounds_cover_every_point_set():
    v, _ = _box()
    lo, hi = scene_bounds(v, v + 5.0)
    assert np.all(lo < v.min(0)) and np.all(hi > (v + 5.0).max(0))


def test_the_before_after_figure_has_two_panels():
    v, f = _box()
    fig = figure_before_after(f, v, v * 1.5, handles=[0, 1], targets=v[:2] * 1.5,
                              title="t", summary="s\ns", labels=("a", "b"))
    assert len(fig.axes) == 2
    plt.close(fig)


def test_render_before_after_writes_a_png(tmp_path):
    v, f = _box()
    path = tmp_path / "p.png"
    render_before_after(path, f, v, v * 1.5, handles=[0, 1], targets=v[:2] * 1.5, title="t")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _lifted_bar():
    """The bar that the old fixed zoom cropped: long, seen at an angle, one end lifted."""
    mesh = trimesh.creation.box(extents=(4.0, 1.0, 1.0)).subdivide_to_size(0.5)
    v = np.asarray(mesh.vertices)
    ends = np.flatnonzero(np.abs(v[:, 0]) > 1.9)
    after = v + np.where(v[:, [0]] > 1.9, [0.0, 0.0, 1.0], 0.0)
    return v, np.asarray(mesh.faces), after, ends


def _inside_fraction(ax, points):
    """Where ``points`` project in ``ax``, as fractions of its drawn box (0..1 = inside)."""
    px = projected_pixels(ax, points)
    box = ax.bbox
    return (px - [box.x0, box.y0]) / [box.width, box.height]


def test_before_after_keeps_every_vertex_and_target_inside_its_panel():
    v, f, after, ends = _lifted_bar()
    fig = figure_before_after(f, v, after, handles=ends, targets=after[ends], title="t",
                              summary="s")
    fig.canvas.draw()
    for ax, points in zip(fig.axes, (v, np.concatenate([after, after[ends]]))):
        frac = _inside_fraction(ax, points)
        assert frac.min() > 0.02 and frac.max() < 0.98, (frac.min(0), frac.max(0))
        # and the shape fills its panel (fitted, not merely shrunk)
        assert np.ptp(frac, axis=0).max() > 0.75
    # one scale: the same zoom (and box size) in both panels
    a, b = (np.asarray(ax.get_box_aspect()) for ax in fig.axes)
    np.testing.assert_allclose(a, b, rtol=1e-9)
    plt.close(fig)


def test_draw_mesh_fits_its_mesh_by_default():
    v, f, after, ends = _lifted_bar()
    fig = plt.figure(figsize=(6, 3))
    ax = fig.add_subplot(projection="3d")
    draw_mesh(ax, after, f, handles=ends, targets=after[ends])
    frac = _inside_fraction(ax, after)
    assert frac.min() > 0.02 and frac.max() < 0.98
    plt.close(fig)


def test_draw_mesh_keeps_a_given_zoom():
    _, f, after, _ = _lifted_bar()
    fig = plt.figure(figsize=(6, 3))
    ax2 = fig.add_axes([0, 0, 0.5, 0.5], projection="3d")
    draw_mesh(ax2, after, f, zoom=1.3)
    lo, hi = np.array([ax2.get_xlim(), ax2.get_ylim(), ax2.get_zlim()]).T
    aspect = (hi - lo) * 1.8294640721620434 * 25 / 24 * 1.3 / np.linalg.norm(hi - lo)
    np.testing.assert_allclose(ax2.get_box_aspect(), aspect, rtol=1e-6)  # matplotlib's zoom
    plt.close(fig)


def test_winding_is_consistent_until_one_face_turns_over():
    from reddeform_jax._app.draw import _winding_consistent

    faces = np.asarray(trimesh.creation.icosphere(subdivisions=2).faces)
    assert _winding_consistent(faces)
    flipped = faces.copy()
    flipped[7] = flipped[7, ::-1]  # shares each edge in the same direction as a neighbour
    assert not _winding_consistent(flipped)
    assert _winding_consistent(faces[:0])
