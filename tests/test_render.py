"""The picture helpers: one mesh into a given Axes, before/after as a Figure and as a PNG."""

import matplotlib.pyplot as plt
import numpy as np
import trimesh

from reddeform_jax.render import draw_mesh, figure_before_after, render_before_after, scene_bounds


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


def test_figure_and_png(tmp_path):
    v, f = _box()
    fig = figure_before_after(f, v, v * 1.5, handles=[0, 1], targets=v[:2] * 1.5,
                              title="t", summary="s\ns", labels=("a", "b"))
    assert len(fig.axes) == 2
    plt.close(fig)
    path = tmp_path / "p.png"
    render_before_after(path, f, v, v * 1.5, handles=[0, 1], targets=v[:2] * 1.5, title="t")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
