"""Pictures of meshes (matplotlib, headless): the helpers used by ``reddeform demo``, the
CLI's ``--png`` and the notebooks.

- `draw_mesh(ax, vertices, faces, ...)`: one shaded mesh into a 3D Axes;
- `figure_before_after(faces, before, after, ...)`: before and after side by side, a Figure;
- `render_before_after(path, faces, before, after, ...)`: the same, written to a PNG
  (`png_before_after`: the PNG's bytes);
- `scene_bounds(*point_sets)`: one shared box, so that several panels share one scale;
- `fit_zoom(ax, points)`, `projected_pixels(ax, points)`: the zoom at which points fit
  inside a 3D Axes, and where its camera draws them.

Importing this module selects matplotlib's headless Agg backend unless one is already in
use (in a notebook, the inline backend stays).
"""

from ._app.draw import (
    AFTER_RGB as AFTER_RGB,
    BEFORE_RGB as BEFORE_RGB,
    draw_mesh as draw_mesh,
    figure_before_after as figure_before_after,
    fit_zoom as fit_zoom,
    lambert_shade as lambert_shade,
    png_before_after as png_before_after,
    projected_pixels as projected_pixels,
    render_before_after as render_before_after,
    scene_bounds as scene_bounds,
    view_frame as view_frame,
)
