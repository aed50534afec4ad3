"""Is ``D(x)`` continuous along a mesh's surface? (not a suite of `python -m benchmarks`)

``python -m benchmarks.surface_continuity [MESH] [--nodes 300] [--segments 100000]``: on
``../shared/meshes/MESH`` (the bunny by default), models by `ReducedModel.from_mesh` with
``distance="euclidean"`` and ``"geodesic"``, random node motions (rotations up to 0.3 rad,
translations of 2% of the diagonal, one seed), and short segments ``a -> b`` inside the
mesh's faces (``a`` sampled on the surface, ``b`` a step of 1e-5 of the diagonal in the
plane of ``a``'s face), and one segment of that length across the midpoint of every edge,
along it (from one end's vertex cell into the other's, where a binding through the
nearest vertex changes its node set). A continuous blend keeps ``|D(a) - D(b)| / |a - b|``
near the motions' own stretch; a jump of the blend shows as a ratio of its size over 1e-5.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.surface_continuity",
                                description=__doc__)
    p.add_argument("mesh", nargs="?", default="bunny.off")
    p.add_argument("--nodes", type=int, default=300)
    p.add_argument("--segments", type=int, default=100000)
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import trimesh
    from scipy.spatial.transform import Rotation

    import reddeform_jax as rd

    from . import _common as C

    scene = C.mesh_scene(args.mesh)
    if scene is None:
        print(f"{args.mesh} not found under {C.MESH_DIR}")
        return 2
    v, f, diag = scene.vertices, scene.faces, scene.extent
    rng = np.random.default_rng(0)
    a, face = trimesh.sample.sample_surface(trimesh.Trimesh(v, f, process=False),
                                            args.segments, seed=1)
    normal = np.cross(v[f[face, 1]] - v[f[face, 0]], v[f[face, 2]] - v[f[face, 0]])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    step = rng.normal(size=a.shape)
    step -= np.sum(step * normal, axis=1, keepdims=True) * normal
    step /= np.linalg.norm(step, axis=1, keepdims=True)
    h = 1e-5 * diag
    b = a + h * step
    edges = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]),
                              axis=1), axis=0)  # fmt: skip
    p, q = v[edges[:, 0]], v[edges[:, 1]]
    along = (q - p) / np.linalg.norm(q - p, axis=1, keepdims=True)
    a_e, b_e = (p + q) / 2 - h / 2 * along, (p + q) / 2 + h / 2 * along
    for distance in ("euclidean", "geodesic"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # budget notes for off-vertex points
            model = rd.ReducedModel.from_mesh(v, f, num_nodes=args.nodes, distance=distance)
            n = model.num_nodes
            rot = Rotation.from_rotvec(
                rng.normal(size=(n, 3)) * (0.3 * rng.random((n, 1)) / np.sqrt(3.0)))
            motion = rd.RigidTransforms.from_matrices(
                rot.as_matrix(), 0.02 * diag * rng.normal(size=(n, 3)))
            ratios = [
                np.linalg.norm(np.asarray(rd.deform(model, motion, x))
                               - np.asarray(rd.deform(model, motion, y)), axis=1) / h
                for x, y in ((a, b), (a_e, b_e))
            ]  # fmt: skip
        for what, ratio in zip(("in the faces", "across the edges"), ratios):
            print(f"{args.mesh}, {n} nodes, {distance:9s} (K {model.k_support}), "
                  f"{what}: max |D(a) - D(b)| / |a - b| = {ratio.max():.3g}, 99.9th "
                  f"percentile {np.quantile(ratio, 0.999):.3g}, 99th "
                  f"{np.quantile(ratio, 0.99):.3g}; {int(np.sum(ratio > 50))} of "
                  f"{len(ratio)} segments above 50", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
