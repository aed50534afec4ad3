"""Where along the height each solution's ARAP spokes energy sits (not a suite of
`python -m benchmarks`): the figures of the README's quality paragraph.

``python -m benchmarks.arap_location MESH NODES``: on a scene of the libigl suite
(`_common.mesh_scene`: the base held, the top turned and moved), the full solves of libigl's
``arap_solve``, of the library's defaults (`from_points`, the closed form over all of
space) and of the mesh route (`from_mesh` with the energy over the surface,
`rd.PointSet.from_mesh`). Prints each one's total energy and its share per tenth of the
height (y), the last column the top fifth, where the cap is turned.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.arap_location", description=__doc__)
    p.add_argument("mesh", help="a file under ../shared/meshes, e.g. skull.obj")
    p.add_argument("nodes", type=int)
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import reddeform_jax as rd

    from . import _common as C

    scene = C.mesh_scene(args.mesh)
    if scene is None:
        print(f"{args.mesh} not found under {C.MESH_DIR}")
        return 2
    v, f = scene.vertices, scene.faces
    outputs = {"libigl ARAP": C.libigl_arap(scene)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a support budget or precision note is not the point
        routes = {
            "defaults": (rd.ReducedModel.from_points(v, num_nodes=args.nodes, seed=0),
                         "generalized"),
            "mesh route": (rd.ReducedModel.from_mesh(v, f, args.nodes, seed=0),
                           rd.Generalized(method="quadrature",
                                          quadrature=rd.PointSet.from_mesh(v, f))),
        }  # fmt: skip
    for name, (model, energy) in routes.items():
        sol = rd.solve(model, scene.sources, scene.targets, energy=energy)
        outputs[name] = np.asarray(rd.deform(model, sol.transforms, v))

    height = (v[:, 1] - v[:, 1].min()) / np.ptp(v[:, 1])
    tenth = np.minimum((height * 10).astype(int), 9)
    print(f"{args.mesh}, {args.nodes} nodes: share of the ARAP spokes energy per tenth of the "
          "height (bottom to top)")
    for name, out in outputs.items():
        share = np.bincount(tenth, C.arap_spokes_energy_per_vertex(v, out, f), minlength=10)
        total = share.sum()
        print(f"{name:12s} total {total:.3g}: " + " ".join(f"{s / total:4.2f}" for s in share)
              + f" | top fifth {share[8:].sum() / total:.0%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
