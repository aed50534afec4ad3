"""``reddeform fit SOURCE TARGET --out OUT``: register a mesh to a scan with `rd.fit`.

SOURCE is a mesh (its vertices are fitted, its faces kept); TARGET a mesh or a point
cloud (PLY, OBJ, XYZ, or any mesh trimesh reads), its normals from the file, its faces or
local PCA (`reddeform_jax._io.scan.load_scan`). ``--landmarks`` takes a handle file
(the format of ``reddeform deform --handles``): its vertices are landmarks of SOURCE and
its targets their positions on the scan. Exit codes, progress lines and atomic writes are
the command line's (`reddeform_jax.cli`), whose helpers are passed in as ``cli`` (this
module does not import it: the command line imports this one): 3 when the fit did not
converge (`FitResult.result` other than converged: out of rounds, no correspondences, a
non-finite result), as `deform` on a solve that did not, with nothing written.
"""

from __future__ import annotations

import time
from pathlib import Path

from .choices import DATA_TERMS, KERNELS


def add_parser(sub, kw: dict) -> None:
    """The ``fit`` subcommand's arguments on the subparsers ``sub``."""
    f = sub.add_parser("fit", help="fit a mesh to a scan (non-rigid ICP of the model)", **kw)
    f.add_argument("source", metavar="SOURCE", help="the mesh to fit (OBJ, OFF, PLY, STL, ...)")
    f.add_argument("target", metavar="TARGET", help="the scan: a mesh or a point cloud "
                   "(PLY, OBJ, XYZ)")  # fmt: skip
    f.add_argument("--out", required=True, metavar="OUT.obj", help="fitted mesh to write")
    f.add_argument("--landmarks", default=None, metavar="L.json",
                   help="landmarks: a handle file of SOURCE vertices and their targets")
    f.add_argument("--nodes", type=int, default=None, metavar="N",
                   help="number of nodes (default: 200, or every distinct vertex if fewer)")
    f.add_argument("--data", default="point_to_plane", choices=DATA_TERMS)
    f.add_argument("--robust", default="welsch", choices=(*KERNELS, "none"),
                   help="robust kernel of the data term (default: welsch, adaptive scale)")
    f.add_argument("--energy-weight", type=float, default=0.01, metavar="ALPHA",
                   help="weight of the deformation energy against the data (default 0.01)")
    f.add_argument("--max-iterations", type=int, default=20, metavar="R",
                   help="rounds of re-association at most (default 20)")
    f.add_argument("--png", default=None, metavar="PICTURE.png",
                   help="also draw the rest and fitted meshes side by side")


def fit_function(model, points, normals, landmarks, **options):
    """`reddeform_jax.fit` of ``points`` `(N, 3)` (their rest ``normals``) as a function of
    the scan's points and normals `(M, 3)` (and the targets `(K, 3)` of the ``landmarks``
    rows, where given), returning a dict of arrays: the body of the command's stored
    program. Its closest points are searched inside the program (``search="brute_force"``):
    a host callback can be neither exported nor kept in JAX's cache (bunny, 3.5k vertices on
    an 8k-point scan: the warm fit 0.4 -> 1.4 s, against recompiling it, 8 s, every run)."""
    import reddeform_jax as rd

    def fit(scan_points, scan_normals, targets=None):
        res = rd.fit(
            model, points, scan_points, target_normals=scan_normals, source_normals=normals,
            landmarks=None if landmarks is None else (landmarks, targets),
            search="brute_force", **options,
        )  # fmt: skip
        return {"points": res.points, "result": res.result, "rounds": res.num_iterations,
                "valid": res.valid, "report": res.report}  # fmt: skip

    return fit


def fit_command(args, *, cache, cli) -> int:
    """Run ``reddeform fit``; `cli` is `reddeform_jax.cli` (its helpers and exit codes)."""
    import numpy as np

    from .._io.handle_file import load_handles
    from .._io.mesh import MESH_SAVE_FORMATS, load_mesh
    from .._io.scan import face_normals_at_vertices, load_scan
    from .._solvers.fit import CONVERGED, RESULT_NAMES
    from .compiler import FIT_OPTIONS
    from .programs import build as build_program

    start = time.perf_counter()
    out = cli._check_output(args.out, MESH_SAVE_FORMATS, "--out")
    png = cli._check_output(args.png, ("png",), "--png") if args.png else None
    inputs = {"the source mesh": args.source, "the target scan": args.target}
    if args.landmarks:
        inputs["the landmark file"] = args.landmarks
    cli._check_distinct({"--out": out, "--png": png}, inputs)
    mesh = load_mesh(args.source)
    rest = np.asarray(mesh.vertices, dtype=np.float64)
    scan = load_scan(args.target)
    landmarks = None
    if args.landmarks:
        landmarks = load_handles(args.landmarks, rest)
    cli._say(args.quiet, f"source: {len(rest)} vertices, {len(mesh.faces)} faces; target: "
             f"{len(scan)} points (normals from {scan.normals_from})"
             + (f"; landmarks: {len(landmarks[0])}" if landmarks else ""))  # fmt: skip
    num_nodes = args.nodes or min(200, len(np.unique(rest, axis=0)))
    robust = None if args.robust == "none" else args.robust
    rows = None if landmarks is None else landmarks[0]
    options = {"data": args.data, "robust": robust, "energy_weight": args.energy_weight,
               "max_iterations": args.max_iterations}  # fmt: skip
    # The scan's points, normals and the landmarks' targets are the program's arguments:
    # any scan of as many points reuses it.
    arrays = tuple(np.asarray(a, np.float64) for a in (scan.points, scan.normals)
                   + (() if landmarks is None else (landmarks[1],)))  # fmt: skip
    stored = cli._stored_program(cache, "fit", rest, mesh.faces, rows, {"nodes": num_nodes},
                                 options, [a.shape for a in arrays])  # fmt: skip
    program = stored.program
    if program is not None:
        cli._stored_model_line(args.quiet, program.facts)
        facts = program.facts
    else:
        model, seen = cli._build_model(args.quiet, cache, rest, num_nodes=num_nodes,
                                       faces=mesh.faces)  # fmt: skip
        fn = fit_function(model, rest, face_normals_at_vertices(rest, mesh.faces), rows,
                          **options)  # fmt: skip
        facts = {"model": cli._model_line(model), "num_nodes": model.num_nodes,
                 "warnings": seen}  # fmt: skip
    with cli._phase(args.quiet, cache, f"fit: {args.data}, robust {args.robust}") as report:
        if program is None:
            program = build_program(fn, arrays, facts, stored.store, stored.key, FIT_OPTIONS)
        result = program.run(*arrays)
        code = int(result["result"])
        rounds = int(result["rounds"])
        after = result["points"]
        report.append(f"{RESULT_NAMES[code]} after {rounds} rounds")
    if not args.quiet:
        table = {name: np.asarray(v)[:rounds] for name, v in result["report"].items()}
        for k in range(rounds):
            print(f"  round {k + 1}: {100 * table['valid'][k]:.0f}% paired, mean distance "
                  f"{table['distance'][k]:.3g}, {100 * table['changed'][k]:.1f}% re-paired")
    # As for `deform`: a fit that did not converge (out of rounds, no pairs, a
    # non-finite result) is exit 3 and writes nothing.
    if code != CONVERGED or not np.all(np.isfinite(after)):
        reason = RESULT_NAMES[code] if code != CONVERGED else "not_finite"
        print(f"reddeform: error: the fit did not converge after {rounds} rounds "
              f"({reason}); nothing written", file=cli.sys.stderr)  # fmt: skip
        return cli.EXIT_NOT_CONVERGED
    diag = float(np.linalg.norm(np.ptp(rest, axis=0)))
    distance = float(np.asarray(result["report"]["distance"])[rounds - 1])
    paired = 100 * float(np.mean(result["valid"]))
    summary = (f"{facts['num_nodes']} nodes, {rounds} rounds, {paired:.0f}% of the vertices "
               f"paired, mean distance {distance:.3g} ({distance / diag:.2g} of the "
               "diagonal)")  # fmt: skip
    files = [(out, cli._mesh_bytes(after, mesh.faces, out))]
    if png is not None:
        with cli._phase(args.quiet, cache, "picture"):
            files.append((png, cli._png(mesh.faces, rest, after,
                                        title=f"reddeform fit {Path(args.source).name}",
                                        summary=summary)))  # fmt: skip
    written = cli.commit_outputs(files)
    cli._say(args.quiet, summary, f"time: {time.perf_counter() - start:.1f} s",
             *(f"wrote {p}" for p in written))
    return cli.EXIT_OK
