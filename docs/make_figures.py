"""Make the README's pictures: ``python docs/make_figures.py`` (from the repository root,
about half a minute) writes ``docs/demo.png``.

It is the scene of ``reddeform demo``: a generated bar (no download) bent 90 degrees and
twisted 90 degrees from handles at its two end caps, solved with `rd.solve` and drawn
with `reddeform_jax.render.figure_before_after`.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import matplotlib.pyplot as plt
import numpy as np

jax.config.update("jax_enable_x64", True)

import reddeform_jax as rd  # noqa: E402
from reddeform_jax._app.demo import bar_scene  # noqa: E402
from reddeform_jax.render import figure_before_after  # noqa: E402

HERE = Path(__file__).resolve().parent


def demo_figure(path: Path) -> None:
    scene = bar_scene()
    sol = rd.solve(scene.model, scene.sources, scene.targets)
    rest = np.asarray(scene.mesh.vertices)
    after = np.asarray(rd.deform(scene.model, sol.transforms, rest))
    diag = float(np.linalg.norm(np.ptp(rest, axis=0)))
    summary = (
        f"{len(rest)} vertices driven by {scene.model.num_nodes} Gaussian nodes "
        f"(generalized energy, Chang 2007); gauss_newton, {int(sol.num_steps)} steps; "
        f"max handle error {float(sol.max_handle_error) / diag:.2%} of the diagonal"
    )
    fig = figure_before_after(
        scene.mesh.faces, rest, after, handles=scene.handle_indices, targets=scene.targets,
        title="A bar bent 90\u00b0 and twisted 90\u00b0 by moving its end caps",
        summary=summary, labels=("rest pose", "solved from the handles"), dpi=100,
    )
    fig.savefig(path, dpi=100, facecolor="white")
    plt.close(fig)
    print(f"wrote {path}")


def main(argv: list[str]) -> int:
    out = Path(argv[1]) if len(argv) > 1 else HERE
    out.mkdir(parents=True, exist_ok=True)
    demo_figure(out / "demo.png")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
