"""How low the blend's own subspace can take the ARAP spokes energy (not a suite of
`python -m benchmarks`): it separates what the node set and weights allow from what the
deformation energy chooses.

``python -m benchmarks.subspace_arap MESH NODES [--iterations 40]``: on a scene of the
libigl suite (`_common.mesh_scene`), build the default model, solve with `rd.solve` and
deform, then minimise the spokes energy itself over the same blend with every node's map
freed to an affine one, ``D(v_i) = sum_j phi_ij A_j [v_i; 1]``, by local-global
iterations (Sorkine and Alexa's scheme, restricted to the blend): per-vertex best
rotations, then one linear least-squares solve in the ``4 n x 3`` coefficients, the
handles held by a soft weight ``1e4`` times the spokes' scale. It starts from the solve's
output. Affine nodes contain the rigid ones, so the result is a lower bound of what any
energy of rigid nodes could reach with this binding. Prints both ratios to libigl's
``arap_solve`` (its default 10 iterations), with the handle miss.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np


def _best_rotations(rest_spokes, spokes, weights, tails, num):
    """Per-vertex rotations ``R_i`` that best map the rest spokes to the deformed ones,
    `(num, 3, 3)` (weighted Procrustes, reflections fixed)."""
    cov = np.zeros((num, 3, 3))
    np.add.at(cov, tails, weights[:, None, None] * rest_spokes[:, :, None] * spokes[:, None, :])
    u, _, vt = np.linalg.svd(cov)
    flip = np.where(np.linalg.det(np.einsum("nji,nkj->nik", vt, u)) < 0, -1.0, 1.0)
    vt[:, 2, :] *= flip[:, None]
    return np.einsum("nji,nkj->nik", vt, u)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.subspace_arap", description=__doc__)
    p.add_argument("mesh", help="a file under ../shared/meshes, e.g. skull.obj")
    p.add_argument("nodes", type=int)
    p.add_argument("--iterations", type=int, default=40)
    args = p.parse_args(argv)

    import igl
    import jax
    import scipy.sparse as sp

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import reddeform_jax as rd

    from . import _common as C

    scene = C.mesh_scene(args.mesh)
    if scene is None:
        print(f"{args.mesh} not found under {C.MESH_DIR}")
        return 2
    v, f = scene.vertices, scene.faces
    e_igl = C.arap_spokes_energy(v, C.libigl_arap(scene), f)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a support budget or precision note is not the point
        model = rd.ReducedModel.from_points(v, num_nodes=args.nodes, seed=0)
        binding = model.bind(jnp.asarray(v))
    sol = rd.solve(model, jnp.asarray(scene.sources), jnp.asarray(scene.targets))
    ours = np.asarray(rd.deform(model, sol.transforms, jnp.asarray(v), binding=binding))

    def report(label, out):
        miss = np.max(np.linalg.norm(out[scene.handle_indices] - scene.targets, axis=1))
        print(f"{args.mesh}, {args.nodes} nodes (K {model.k_support}), {label}: "
              f"{C.arap_spokes_energy(v, out, f) / e_igl:.3g} x libigl's ARAP energy "
              f"({e_igl:.3g}); handle miss {miss / scene.extent:.1e} of the diagonal",
              flush=True)

    report(f"rd.solve ({int(sol.num_steps)} steps)", ours)

    # The blend as a linear map of the affine coefficients: row i holds phi_ij [v_i; 1].
    idx, phi = np.asarray(binding.indices), np.asarray(binding.weights)
    n_pts, k = idx.shape
    hom = np.concatenate([v, np.ones((n_pts, 1))], axis=1)
    blend = sp.csr_matrix(
        ((phi[:, :, None] * hom[:, None, :]).reshape(-1),
         (np.repeat(np.arange(n_pts), 4 * k),
          (idx[:, :, None] * 4 + np.arange(4)).reshape(-1))),
        shape=(n_pts, 4 * model.num_nodes))
    edges = C._edges(f)
    cot = igl.cotmatrix(v, f.astype(np.int64))
    w = np.maximum(np.asarray(cot[edges[:, 0], edges[:, 1]]).reshape(-1), 0.0)
    tails = np.concatenate([edges[:, 0], edges[:, 1]])
    heads = np.concatenate([edges[:, 1], edges[:, 0]])
    ww = np.concatenate([w, w])
    rest_spokes = v[tails] - v[heads]
    m = len(tails)
    diff = sp.csr_matrix((np.r_[np.ones(m), -np.ones(m)],
                          (np.r_[np.arange(m), np.arange(m)], np.r_[tails, heads])),
                         shape=(m, n_pts)) @ blend
    normal = (diff.T @ sp.diags(ww) @ diff).toarray()
    held = blend[scene.handle_indices]
    held_normal = (held.T @ held).toarray()
    lam = 1e4 * np.trace(normal) / np.trace(held_normal)
    system = normal + lam * held_normal
    chol = np.linalg.cholesky(system + 1e-12 * np.trace(system) / len(system) * np.eye(len(system)))
    out = ours
    for it in range(1, args.iterations + 1):
        rot = _best_rotations(rest_spokes, out[tails] - out[heads], ww, tails, n_pts)
        rhs = diff.T @ (ww[:, None] * np.einsum("nab,nb->na", rot[tails], rest_spokes))
        rhs = rhs + lam * (held.T @ scene.targets)
        coef = np.linalg.solve(chol.T, np.linalg.solve(chol, rhs))
        out = blend @ coef
        if it in (1, 10) or it == args.iterations:
            report(f"subspace ARAP, affine nodes, {it} local-global iterations", out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
