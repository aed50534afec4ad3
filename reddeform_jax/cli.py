"""The ``reddeform`` command line: ``reddeform demo`` and ``reddeform deform``.

Exit status: 0 done; 2 bad input (one line on stderr, no traceback); 3 the solve did not
converge. On any non-zero exit no output file is created and an existing one is untouched:
every output is checked before the work starts and written atomically after it succeeds.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

EXIT_OK, EXIT_BAD_INPUT, EXIT_NOT_CONVERGED = 0, 2, 3
ENERGIES = ("sumner", "botsch", "generalized", "generalized_neighbor")
SOLVERS = ("gauss_newton", "levenberg_marquardt", "linearize_project", "jaxopt_lm")


class BadInput(Exception):
    """Raised for input the user must fix; reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump: the contract for bad input
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (try --help)\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="reddeform", description="Reduced deformable models (Chang 2007) in JAX.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    demo = sub.add_parser("demo", help="bend and twist a generated bar; write OBJ + PNG")
    demo.add_argument("--out", default="out", metavar="DIR",
                      help="folder for deformed.obj and before_after.png (default: ./out)")
    demo.add_argument("--quiet", action="store_true", help="print nothing on success")

    d = sub.add_parser("deform", help="deform a mesh from handle constraints")
    d.add_argument("mesh", metavar="MESH", help="any mesh trimesh reads (OBJ, OFF, PLY, STL, GLB)")
    d.add_argument("--handles", required=True, metavar="HANDLES.json", help="handle file")
    d.add_argument("--out", required=True, metavar="OUT.obj", help="deformed mesh to write")
    d.add_argument("--nodes", type=int, default=None, metavar="N",
                   help="number of nodes (default: 200, or every distinct vertex if fewer)")
    d.add_argument("--weight", default="gaussian",
                   choices=("gaussian", "wendland", "embedded", "cells"))
    d.add_argument("--energy", default="generalized", choices=ENERGIES)
    d.add_argument("--solver", default="gauss_newton", choices=SOLVERS)
    d.add_argument("--png", default=None, metavar="PICTURE.png",
                   help="also draw before/after side by side")
    d.add_argument("--quiet", action="store_true", help="no progress or summary on stdout")
    return p


def main(argv=None) -> int:
    """Entry point of ``reddeform`` and ``python -m reddeform_jax``; returns the exit status."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as e:  # --help, or a usage error already reported on one line
        return e.code if isinstance(e.code, int) else EXIT_BAD_INPUT
    import jax

    jax.config.update("jax_enable_x64", True)  # mesh coordinates in float64
    try:
        if args.command == "demo":
            return demo(args.out, quiet=args.quiet)
        return deform_command(args)
    except (BadInput, ValueError, TypeError, OSError) as e:
        print(f"reddeform: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _say(quiet: bool, *lines: str) -> None:
    if not quiet:
        print("\n".join(lines), flush=True)


def _check_output(path, suffixes, what: str) -> Path:
    path = Path(path)
    if path.suffix.lower().lstrip(".") not in suffixes:
        raise BadInput(f"{what} {path} must end in one of " + ", ".join("." + s for s in suffixes))
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise BadInput(f"cannot write {path}: folder {folder} does not exist")
    if path.is_dir():
        raise BadInput(f"cannot write {path}: it is a folder")
    return path


def demo(out_dir="out", *, quiet: bool = False) -> int:
    """``reddeform demo``: bend a generated bar by 90 degrees and twist it by 90 degrees.

    Writes ``out_dir/deformed.obj`` and ``out_dir/before_after.png`` and prints a summary.
    """
    import trimesh

    import reddeform_jax as rd

    from ._demo import bar_scene
    from ._mesh import save_mesh
    from ._render import render_before_after

    start = time.perf_counter()
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)

    scene = bar_scene()
    model, mesh = scene.model, scene.mesh
    solve_start = time.perf_counter()
    sol = _solve_with_progress(quiet, model, scene.sources, scene.targets)
    transforms = sol.transforms
    rest = np.asarray(mesh.vertices)
    after = np.asarray(rd.deform(model, transforms, rest))
    solve_time = time.perf_counter() - solve_start
    diag = float(np.linalg.norm(np.ptp(rest, axis=0)))
    handle_err = float(sol.max_handle_error)
    deformed = trimesh.Trimesh(after, mesh.faces, process=False)
    obj = save_mesh(deformed, out / "deformed.obj")

    summary = "\n".join([
        f"bar: {len(rest)} vertices, {len(mesh.faces)} faces; "
        f"model: {model.num_nodes} Gaussian nodes, {model.num_pairs} pairs, K = {model.k_support}",
        f"handles: {len(scene.handle_indices)} vertices at the two ends; the right end is bent "
        f"{np.degrees(scene.bend):.0f} deg and twisted {np.degrees(scene.twist):.0f} deg",
        f"solve: gauss_newton, {int(sol.num_steps)} iterations, "
        f"{'converged' if bool(sol.converged) else 'NOT converged'}, "
        f"{solve_time:.2f} s (including compilation)",
        f"energy: {float(sol.energy):.4g} (deformation {float(sol.energy_terms['deformation']):.4g}"
        f" + constraint {float(sol.energy_terms['constraint']):.4g})",
        f"max handle error: {handle_err:.3g} ({handle_err / diag:.3%} of the bounding-box "
        f"diagonal)",
    ])
    png = out / "before_after.png"
    render_before_after(
        png, mesh.faces, rest, after, handles=scene.handle_indices, targets=scene.targets,
        title="reddeform demo: a bar bent 90\u00b0 and twisted 90\u00b0 from handles at its ends",
        summary=summary,
    )
    elapsed = time.perf_counter() - start
    _say(quiet, "reddeform demo", summary,
         f"time: {elapsed:.1f} s", f"wrote {obj}", f"wrote {png}")
    return EXIT_OK


def _solve_with_progress(quiet: bool, *args, **kwargs):
    """`rd.solve`, showing the iteration, energy and handle error while it runs (a live
    status line on a terminal; nothing when quiet or not a terminal)."""
    import reddeform_jax as rd

    if quiet:
        return rd.solve(*args, **kwargs)
    from rich.console import Console

    console = Console(stderr=True)
    with console.status("compiling the solver ...") as status:

        def progress(step, energy, handle_error):
            status.update(
                f"iteration {step}: energy {energy:.6g}, max handle error {handle_error:.3g}"
            )

        return rd.solve(*args, progress=progress, **kwargs)


def deform_command(args) -> int:
    """``reddeform deform``: solve for node transforms from handles and deform the mesh."""
    import trimesh

    import reddeform_jax as rd

    from ._handles import load_handles
    from ._mesh import MESH_SAVE_FORMATS, load_mesh, save_mesh

    start = time.perf_counter()
    out = _check_output(args.out, MESH_SAVE_FORMATS, "--out")
    png = _check_output(args.png, ("png",), "--png") if args.png else None
    mesh = load_mesh(args.mesh)
    rest = np.asarray(mesh.vertices, dtype=np.float64)
    indices, targets = load_handles(args.handles, rest)
    _say(args.quiet, f"mesh: {len(rest)} vertices, {len(mesh.faces)} faces; "
         f"handles: {len(indices)} vertices")

    if args.nodes is None:
        num_nodes = min(200, len(np.unique(rest, axis=0)))
    else:
        num_nodes = args.nodes
    model = rd.ReducedModel.from_points(rest, num_nodes=num_nodes, weight=args.weight)
    _say(args.quiet, f"model: {model.num_nodes} {args.weight} nodes, {model.num_pairs} pairs; "
         f"solving ({args.energy} energy, {args.solver}) ...")

    sol = _solve_with_progress(
        args.quiet, model, rest[indices], targets, energy=args.energy, solver=args.solver
    )
    converged = bool(np.all(np.asarray(sol.converged)))
    steps = int(np.max(np.asarray(sol.num_steps)))
    err = float(sol.max_handle_error)
    if not converged:
        print(f"reddeform: error: the solve did not converge after {steps} steps "
              f"(max handle error {err:.3g}); nothing written", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    after = np.asarray(rd.deform(model, sol.transforms, rest))
    if not np.all(np.isfinite(after)):
        print("reddeform: error: the deformation is not finite; nothing written", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    save_mesh(trimesh.Trimesh(after, mesh.faces, process=False), out)
    diag = float(np.linalg.norm(np.ptp(rest, axis=0)))
    summary = (f"{model.num_nodes} nodes, {len(indices)} handle vertices, {steps} steps, "
               f"energy {float(sol.energy):.4g}, max handle error {err:.3g} "
               f"({err / diag:.2g} of the bounding-box diagonal)")
    if png is not None:
        from ._render import render_before_after

        render_before_after(png, mesh.faces, rest, after, handles=indices, targets=targets,
                            title=f"reddeform deform {Path(args.mesh).name}", summary=summary)
    lines = [summary, f"time: {time.perf_counter() - start:.1f} s", f"wrote {out}"]
    _say(args.quiet, *(lines + ([f"wrote {png}"] if png else [])))
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
