"""The ``reddeform`` command line: ``reddeform demo``, ``reddeform deform`` and
``reddeform fit`` (its body in `reddeform_jax._app.fit_command`).

Exit status: 0 done; 2 bad input (one line on stderr, no traceback); 3 the solve (of
``deform``) or the fit (of ``fit``) did not converge; 130 interrupted (Ctrl-C or SIGINT;
one line on stderr). On any non-zero exit no output file is created and an existing one
is untouched: every destination is checked before the work starts (its suffix, that its
folder exists and takes new files, that it is neither an input nor the other output), and
the outputs are committed together after the work succeeds: each is written to a
temporary file beside its destination, then all are renamed into place; a failure or an
interrupt on the way removes the temporary files and undoes the renames already done.

Compilation cache: the command line (not the library on import) turns on JAX's
persistent compilation cache, so that the XLA programs of a solve are compiled once per
machine (and per mesh and settings: the programs depend on the sizes and the node graph)
instead of once per run. The folder is ``$REDDEFORM_CACHE_DIR`` if set, else
``$XDG_CACHE_HOME/reddeform_jax/jax``, else ``~/.cache/reddeform_jax/jax``;
``REDDEFORM_CACHE_DIR=off`` or ``--no-cache`` leaves JAX's cache settings alone (off,
unless JAX's own ``JAX_COMPILATION_CACHE_DIR`` is set). Every program is cached, however
small or quick to compile. The folder only grows; deleting it is always safe.

Progress: one line per long phase on stdout (unless ``--quiet``), completed with its time
and, when it compiled programs, how long that took and whether they are now cached.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import secrets
import sys
import tempfile
import time
import warnings
from pathlib import Path

from ._app.choices import ENERGIES, METHODS, SOLVERS, WEIGHTS

EXIT_OK, EXIT_BAD_INPUT, EXIT_NOT_CONVERGED, EXIT_INTERRUPTED = 0, 2, 3, 130
# The choices of --energy, --method, --solver and --weight (`_app.choices`) are the
# library's own aliases, named there without loading the library (a test holds them equal).
CACHE_ENV = "REDDEFORM_CACHE_DIR"

_EPILOG = f"""\
exit status: 0 done; 2 bad input (one line on stderr); 3 the solve or the fit did not
converge; 130 interrupted (Ctrl-C). On a non-zero exit no output file is written and an existing
one is left untouched.

compilation cache: compiled solver programs are kept in ${CACHE_ENV} if set, else
$XDG_CACHE_HOME/reddeform_jax/jax, else ~/.cache/reddeform_jax/jax, so that only the
first run with a given mesh and settings pays for compilation. {CACHE_ENV}=off or
--no-cache turns that off; deleting the folder is always safe."""


class BadInput(Exception):
    """Raised for input the user must fix; reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump: the contract for bad input
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (try --help)\n")


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--quiet", action="store_true",
                        help="no progress or summary on stdout")
    common.add_argument("--no-cache", action="store_true",
                        help=f"do not use the compilation cache (same as {CACHE_ENV}=off)")
    p = _Parser(prog="reddeform", description="Reduced deformable models (Chang 2007) in JAX.",
                epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    kw = dict(parents=[common], epilog=_EPILOG,
              formatter_class=argparse.RawDescriptionHelpFormatter)

    demo = sub.add_parser("demo", help="bend and twist a generated bar; write OBJ + PNG", **kw)
    demo.add_argument("--out", default="out", metavar="DIR",
                      help="folder for deformed.obj and before_after.png (default: ./out)")

    d = sub.add_parser("deform", help="deform a mesh from handle constraints", **kw)
    d.add_argument("mesh", metavar="MESH", help="any mesh trimesh reads (OBJ, OFF, PLY, STL, GLB)")
    d.add_argument("--handles", required=True, metavar="HANDLES.json", help="handle file")
    d.add_argument("--out", required=True, metavar="OUT.obj", help="deformed mesh to write")
    d.add_argument("--nodes", type=int, default=None, metavar="N",
                   help="number of nodes (default: 200, or every distinct vertex if fewer)")
    d.add_argument("--weight", default="gaussian", choices=WEIGHTS)
    d.add_argument("--energy", default=None, choices=ENERGIES,
                   help="default: generalized (botsch for --weight cells, whose cells do "
                        "not overlap)")
    d.add_argument("--method", default=None, choices=METHODS,
                   help="closed-form moments over all of space, or quadrature over the "
                        "mesh's surface (its vertices, area-weighted); default: quadrature "
                        "for the generalized energies, else analytic where the energy has a "
                        "closed form for the weight family")
    d.add_argument("--solver", default="gauss_newton", choices=SOLVERS)
    d.add_argument("--distance", default=None, choices=("geodesic", "euclidean"),
                   help="how nodes, their graph and the binding measure nearness: along the "
                        "surface (default; euclidean for --weight cells) or in space")
    d.add_argument("--png", default=None, metavar="PICTURE.png",
                   help="also draw before/after side by side")
    from ._app.fit_command import add_parser as add_fit_parser

    add_fit_parser(sub, kw)
    return p


def main(argv=None) -> int:
    """Entry point of ``reddeform`` and ``python -m reddeform_jax``; returns the exit status.

    Configures JAX for this process (float64; the compilation cache unless it is off).
    """
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("reddeform: interrupted", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED


def _main(argv) -> int:
    try:
        args = _parser().parse_args(argv)
    except SystemExit as e:  # --help, or a usage error already reported on one line
        return e.code if isinstance(e.code, int) else EXIT_BAD_INPUT
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        try:
            cache = _configure_jax(no_cache=args.no_cache)
            if args.command == "demo":
                return demo(args.out, quiet=args.quiet, cache=cache)
            if args.command == "fit":
                from ._app.fit_command import fit_command

                return fit_command(args, cache=cache, cli=sys.modules[__name__])
            return deform_command(args, cache=cache)
        except (BadInput, ValueError, TypeError, OSError) as e:
            print(f"reddeform: error: {_one_line(e)}", file=sys.stderr)
            return EXIT_BAD_INPUT


def _one_line(e) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _warn(message) -> None:
    print(f"reddeform: warning: {_one_line(message)}", file=sys.stderr, flush=True)


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """`warnings.showwarning` for the command line: one line, no source location."""
    text = _one_line(message)
    if "persistent compilation cache" in text:
        # JAX writes cache entries in place: a run killed mid-write leaves a bad one,
        # which JAX then reports (and recompiles) on every run.
        text += f" (deleting the cache folder, see {CACHE_ENV} in --help, is always safe)"
    _warn(text)


def _say(quiet: bool, *lines: str) -> None:
    if not quiet:
        print("\n".join(lines), flush=True)


# ----------------------------------------------------------------------------------------
# JAX set-up and the compilation cache


def cache_dir(environ=None) -> Path | None:
    """The folder of the compilation cache: ``$REDDEFORM_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/reddeform_jax/jax``, else ``~/.cache/reddeform_jax/jax``; `None`
    when ``REDDEFORM_CACHE_DIR=off``. ``environ`` defaults to `os.environ`."""
    environ = os.environ if environ is None else environ
    value = environ.get(CACHE_ENV, "").strip()
    if value:
        return None if value.lower() == "off" else Path(value).expanduser()
    xdg = environ.get("XDG_CACHE_HOME", "").strip()
    # The XDG spec: a relative XDG_CACHE_HOME is invalid and must be ignored.
    base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".cache"
    return base / "reddeform_jax" / "jax"


def _configure_jax(*, no_cache: bool) -> Path | None:
    """float64 (mesh coordinates), XLA's faster-compiling CPU fusion emitter
    (`reddeform_jax._app.compiler`), and JAX's persistent compilation cache in `cache_dir`
    unless it is off. Must run before the first compilation of the process. Returns the
    cache folder in use, or `None`."""
    import jax

    from ._app.compiler import use_fast_cpu_compiles

    use_fast_cpu_compiles()
    jax.config.update("jax_enable_x64", True)
    try:
        folder = None if no_cache else cache_dir()
    except RuntimeError as e:  # Path.home() without a home
        _warn(f"compilation cache off: {e}")
        return None
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        _probe_folder(folder)
    except OSError as e:
        _warn(f"compilation cache off: cannot use {folder}: {e.strerror or e}")
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # Every program, however quick to compile or small: a run compiles dozens of small
    # ones (one per primitive outside jit) besides the solver's two large ones.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)  # -1: no minimum
    return folder


class _CompileWatch:
    """Counts XLA compilations inside a ``with`` block, from JAX's monitoring events:
    `fresh` programs compiled (taking `fresh_seconds`) and `loaded` ones read from the
    persistent cache. Compilations run in the calling thread, one at a time, so a cache
    hit is the one that the next compile-duration event reports."""

    _HIT = "/jax/compilation_cache/cache_hits"
    _COMPILE = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.fresh, self.loaded, self.fresh_seconds = 0, 0, 0.0
        self._hit = False

    def _on_event(self, event, **kwargs):
        if event == self._HIT:
            self._hit = True

    def _on_duration(self, event, duration_secs, **kwargs):
        if event != self._COMPILE:
            return
        if self._hit:
            self.loaded += 1
        else:
            self.fresh += 1
            self.fresh_seconds += duration_secs
        self._hit = False

    def __enter__(self):
        import jax.monitoring

        # Bound methods are new objects on each access: keep the registered ones.
        self._listeners = (self._on_event, self._on_duration)
        jax.monitoring.register_event_listener(self._listeners[0])
        jax.monitoring.register_event_duration_secs_listener(self._listeners[1])
        return self

    def __exit__(self, *exc):
        import jax.monitoring

        jax.monitoring.unregister_event_listener(self._listeners[0])
        jax.monitoring.unregister_event_duration_listener(self._listeners[1])
        return False

    def describe(self, cache: Path | None) -> str:
        """What was compiled, for a progress line ('' when nothing was)."""
        if self.fresh == 0:
            return " (compiled programs loaded from the cache)" if self.loaded else ""
        what = f"{self.fresh_seconds:.1f} s compiling {self.fresh} programs"
        if cache is None:
            return f" ({what}; compilation cache off)"
        return f" (first run with this mesh and settings: {what}, now cached)"


@dataclasses.dataclass
class _PhaseReport:
    """What a phase's body reports (`results`, shown on its line) and what it compiled."""

    watch: _CompileWatch
    results: list = dataclasses.field(default_factory=list)

    def append(self, text: str) -> None:
        self.results.append(text)


@contextlib.contextmanager
def _phase(quiet: bool, cache: Path | None, text: str):
    """One progress line: ``text ...`` when the phase starts, completed when it ends with
    what the body appended to the yielded `_PhaseReport`, the time taken and what was
    compiled."""
    if not quiet:
        print(f"{text} ...", end="", flush=True)
    start = time.perf_counter()
    try:
        with _CompileWatch() as watch:
            yield (report := _PhaseReport(watch))
    except BaseException:
        if not quiet:
            print(flush=True)  # close the open line before the error is reported
        raise
    if not quiet:
        took = f"{time.perf_counter() - start:.1f} s{watch.describe(cache)}"
        print(" " + ", ".join([*report.results, took]), flush=True)


# ----------------------------------------------------------------------------------------
# Outputs: checked first, committed together at the end


def _probe_folder(folder: Path) -> None:
    """Raise `OSError` unless a new file can be created in ``folder``."""
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".reddeform.", suffix=".probe")
    os.close(fd)
    os.unlink(tmp)


def _check_output(path, suffixes, what: str) -> Path:
    """``path`` as a destination for ``what`` (an option's name): its suffix is one of
    ``suffixes``, it is not a folder, and its folder exists and takes new files."""
    path = Path(path)
    if path.suffix.lower().lstrip(".") not in suffixes:
        raise BadInput(f"{what} {path} must end in one of " + ", ".join("." + s for s in suffixes))
    folder = path.parent
    if not folder.is_dir():
        raise BadInput(f"cannot write {what} {path}: folder {folder} does not exist")
    if path.is_dir():
        raise BadInput(f"cannot write {what} {path}: it is a folder")
    try:
        _probe_folder(folder)
    except OSError as e:
        raise BadInput(f"cannot write {what} {path}: cannot create files in {folder} "
                       f"({e.strerror or e})") from None
    return path


def _same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` name one file: the same inode when both exist (symlinks,
    hard links, other spellings), else the same resolved path."""
    with contextlib.suppress(OSError):
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    return a.resolve() == b.resolve()


def _check_distinct(outputs: dict, inputs: dict) -> None:
    """Refuse an output that is an input or another output (``{what: path}``; `None`
    paths are skipped): writing it would destroy that file."""
    outs = [(w, Path(p)) for w, p in outputs.items() if p is not None]
    for i, (what, path) in enumerate(outs):
        for other, src in inputs.items():
            if src is not None and _same_file(path, Path(src)):
                raise BadInput(f"{what} {path} is {other} {src}: refusing to overwrite it")
        for other, dst in outs[:i]:
            if _same_file(path, dst):
                raise BadInput(f"{what} {path} and {other} {dst} are the same file")


@dataclasses.dataclass
class _Staged:
    """One output on its way: its temporary file, and how to undo its rename."""

    dest: Path
    tmp: str
    existed: bool = False
    backup: str | None = None  # a hard link to the file it replaces, while committing
    renamed: bool = False


def _keep_backup(item: _Staged) -> None:
    """Hard-link the file that ``item`` will replace, so that its rename can be undone
    (best effort: without hard links an undo cannot restore it)."""
    item.existed = item.dest.exists()
    if item.existed:
        name = item.dest.parent / f".{item.dest.name}.{secrets.token_hex(4)}.bak"
        with contextlib.suppress(OSError):
            os.link(item.dest, name)
            item.backup = str(name)


def commit_outputs(files) -> list[Path]:
    """Write every ``(path, bytes)`` of ``files`` or none of them.

    All temporary files are written first (beside their destinations), then all are
    renamed into place. On any failure or interrupt the temporary files are removed,
    renamed files that did not exist before are deleted and replaced ones restored,
    and the exception is re-raised. Returns the paths written.
    """
    from ._io.mesh import write_temp

    staged: list[_Staged] = []
    try:
        for dest, data in files:
            staged.append(_Staged(Path(dest), write_temp(Path(dest), data)))
        for item in staged:
            _keep_backup(item)
            os.replace(item.tmp, item.dest)
            item.renamed = True
    except BaseException:
        for item in reversed(staged):
            with contextlib.suppress(OSError):
                if not item.renamed:
                    os.unlink(item.tmp)
                elif item.backup is not None:
                    os.replace(item.backup, item.dest)
                    item.backup = None
                elif not item.existed:
                    os.unlink(item.dest)
        raise
    finally:
        for item in staged:
            if item.backup is not None:
                with contextlib.suppress(OSError):
                    os.unlink(item.backup)
    return [item.dest for item in staged]


def _mesh_bytes(vertices, faces, path: Path) -> bytes:
    """The mesh in the format of ``path``'s suffix (trimesh's exporters)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    data = mesh.export(file_type=path.suffix.lower().lstrip("."))
    return data.encode("utf-8") if isinstance(data, str) else data


# ----------------------------------------------------------------------------------------
# Solving


def default_energy(weight: str) -> str:
    """The CLI's energy for a weight family: the paper's generalized energy, except for
    ``cells`` (indicator functions of disjoint cells, whose products vanish), which get
    Botsch et al.'s cell energy."""
    return "botsch" if weight == "cells" else "generalized"


# The energies that integrate their densities over the shape's domain, and so take the
# surface as their domain where there is a mesh.
SURFACE_ENERGIES = ("generalized", "generalized_neighbor")


def pick_method(model, energy: str) -> str:
    """``"quadrature"`` (over the mesh's surface, `quadrature_rule`) for the energies that
    integrate a density over the shape (`SURFACE_ENERGIES`), on any family but cells;
    else ``"analytic"`` where ``energy`` has closed-form moments for the family, else
    ``"quadrature"``. Asks `reddeform_jax.energy_moments` itself (abstractly, nothing is
    computed): it refuses a combination without a closed form before tracing."""
    import jax

    import reddeform_jax as rd

    if energy in SURFACE_ENERGIES and not model.family.cells:
        return "quadrature"
    try:
        jax.eval_shape(lambda m: rd.energy_moments(m, kind=energy, method="analytic"), model)
    except ValueError:
        return "quadrature"
    return "analytic"


def quadrature_rule(weight: str, method: str, vertices, faces):
    """The rule for ``method="quadrature"``: the mesh's surface (`PointSet.from_mesh`: its
    vertices, area-weighted; uniform for a point cloud), except for ``cells``, whose
    energies integrate over the cells' boxes by the library's rule (`None`)."""
    import reddeform_jax as rd

    if method != "quadrature" or weight == "cells":
        return None
    return rd.PointSet.from_mesh(vertices, faces)


def _solve_function(model, points, sources, **options):
    """`reddeform_jax.solve` and the deformation of ``points`` as one function of the
    targets `(L, 3)`, returning a dict of arrays: the body of a command's stored program
    (without a per-iteration callback, which a stored program cannot hold)."""
    import jax.numpy as jnp

    import reddeform_jax as rd

    from ._solvers.results import result_code

    binding = model.bind(points)  # by the model's own neighbour search, outside the trace

    def solve_and_deform(targets):
        sol = rd.solve(model, sources, targets, **options)
        return {
            "deformed": rd.deform(model, sol.transforms, points, binding=binding),
            "converged": jnp.all(sol.converged), "steps": jnp.max(sol.num_steps),
            "max_handle_error": sol.max_handle_error, "energy": sol.energy,
            "deformation": sol.energy_terms["deformation"],
            "constraint": sol.energy_terms["constraint"], "result": result_code(sol.result),
        }  # fmt: skip

    return solve_and_deform


@dataclasses.dataclass(frozen=True)
class _Solved:
    converged: bool
    steps: int
    handle_error: float
    energy: float
    terms: dict  # the energy's "deformation" and "constraint" parts
    result: int  # the code of a `reddeform_jax.RESULTS` (`result_code`)
    deformed: object  # (N, 3) numpy
    compiled: _CompileWatch
    seconds: float  # the solve phase's time, compiling included
    facts: dict  # the program's (`reddeform_jax._app.programs.Program.facts`)


def _program_store(cache: Path | None):
    """The command's stored programs, beside JAX's cache (none when the cache is off)."""
    from ._app.programs import ProgramStore

    return None if cache is None else ProgramStore(cache / "programs")


@dataclasses.dataclass(frozen=True)
class _Stored:
    """Where a command's solve program is stored (`store` None when the cache is off),
    under which `key`, and the `program` found there (None when none is)."""

    store: object = None  # `reddeform_jax._app.programs.ProgramStore`
    key: str | None = None
    program: object = None  # `reddeform_jax._app.programs.Program`


def _stored_program(cache, *parts) -> _Stored:
    """The stored solve program of a command built from ``parts``, if there is one."""
    store = _program_store(cache)
    if store is None:
        return _Stored()
    key = store.key(*parts)
    return _Stored(store, key, store.load(key))


def _solve_and_deform(quiet, cache, targets, stored: _Stored, build):
    """Run a command's solve program on ``targets``, with one progress line: the stored
    one, else the one ``build()`` returns (``(function, facts)``, from `_solve_function`),
    stored for the next run."""
    import numpy as np

    from ._app.compiler import program_options
    from ._app.programs import build as build_program

    program = stored.program
    if program is None:
        fn, facts = build()
    else:
        facts = program.facts
    start = time.perf_counter()
    with _phase(quiet, cache, f"solve: {facts['label']}") as report:
        if program is None:
            program = build_program(fn, (targets,), facts, stored.store, stored.key,
                                    program_options(facts["num_nodes"]))
        out = program.run(np.asarray(targets, np.float64))
        converged = bool(out["converged"])
        steps = int(out["steps"])
        report.append(f"{'converged' if converged else 'NOT converged'} in {steps} steps")
    return _Solved(converged, steps, float(out["max_handle_error"]), float(out["energy"]),
                   {k: float(out[k]) for k in ("deformation", "constraint")},
                   int(out["result"]), out["deformed"], report.watch,
                   time.perf_counter() - start, facts)  # fmt: skip


def _not_converged(solved: _Solved) -> int:
    import reddeform_jax as rd

    from ._solvers.results import result_of_code

    reason = rd.RESULTS[result_of_code(solved.result)]
    print(f"reddeform: error: the solve did not converge after {solved.steps} steps "
          f"(max handle error {solved.handle_error:.3g})" + (f": {reason}" if reason else "")
          + "; nothing written", file=sys.stderr)  # fmt: skip
    return EXIT_NOT_CONVERGED


def _build_model(quiet, cache, points, **kwargs):
    """The model of ``points`` (`ReducedModel.from_mesh` when ``faces`` are given, else
    `from_points`), in a progress phase; returns it and the warnings it raised (shown
    after the phase's line, one line each)."""
    import reddeform_jax as rd

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", rd.DisconnectedGraphWarning)  # however filtered
        with _phase(quiet, cache, "model") as report:
            build = rd.ReducedModel.from_mesh if "faces" in kwargs else rd.ReducedModel.from_points
            model = build(points, **kwargs)
            report.append(_model_line(model))
    for w in caught:
        _show_warning(w.message, w.category, w.filename, w.lineno)
    return model, [_one_line(w.message) for w in caught]


def _model_line(model) -> str:
    return f"{model.num_nodes} {model.weight} nodes, {model.num_pairs} pairs"


def _stored_model_line(quiet: bool, facts: dict) -> None:
    """The model phase's line when the model comes with a stored program, and the warnings
    its building raised."""
    _say(quiet, f"model ... {facts['model']}, 0.0 s (kept with the stored solve program)")
    for text in facts.get("warnings", []):
        _warn(text)


# ----------------------------------------------------------------------------------------
# Commands


def demo(out_dir="out", *, quiet: bool = False, cache: Path | None = None) -> int:
    """``reddeform demo``: bend a generated bar by 90 degrees and twist it by 90 degrees.

    Writes ``out_dir/deformed.obj`` and ``out_dir/before_after.png`` and prints a summary.
    """
    import numpy as np

    start = time.perf_counter()
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out} exists and is not a folder")
    try:
        created = _make_folders(out)
    except OSError as e:
        raise BadInput(f"cannot create --out folder {out}: {e.strerror or e}") from None
    try:
        obj = _check_output(out / "deformed.obj", ("obj",), "--out")
        png = _check_output(out / "before_after.png", ("png",), "--out")
        from ._app.compiler import use_quick_compiles
        from ._app.demo import bar_scene

        scene = bar_scene()
        use_quick_compiles(len(scene.mesh.vertices), scene.num_nodes)  # before the backend
        stored = _stored_program(cache, "demo")
        if stored.program is not None:
            _stored_model_line(quiet, stored.program.facts)

        def build():
            # The model is built only for a program that is not stored.
            with _phase(quiet, cache, "model") as report:
                model = scene.model
                report.append(line := f"{model.num_nodes} gaussian nodes, bar of "
                                       f"{len(scene.mesh.vertices)} vertices")  # fmt: skip
            facts = {"label": "generalized energy, gauss_newton", "model": line,
                     "num_nodes": model.num_nodes, "num_pairs": model.num_pairs,
                     "k_support": model.k_support}  # fmt: skip
            rest = np.asarray(scene.mesh.vertices)
            return _solve_function(model, rest, scene.sources), facts

        solved = _solve_and_deform(quiet, cache, scene.targets, stored, build)
        if not solved.converged:
            _remove_folders(created)
            return _not_converged(solved)
        after, mesh, facts = solved.deformed, scene.mesh, solved.facts
        rest = np.asarray(mesh.vertices)
        diag = float(np.linalg.norm(np.ptp(rest, axis=0)))
        summary = "\n".join([
            f"bar: {len(rest)} vertices, {len(mesh.faces)} faces; model: {facts['num_nodes']} "
            f"Gaussian nodes, {facts['num_pairs']} pairs, K = {facts['k_support']}",
            f"handles: {len(scene.handle_indices)} vertices at the two ends; the right end "
            f"is bent {np.degrees(scene.bend):.0f} deg and twisted "
            f"{np.degrees(scene.twist):.0f} deg",
            f"solve: gauss_newton, {solved.steps} iterations, converged, {solved.seconds:.2f} s "
            + (f"(of which {solved.compiled.fresh_seconds:.2f} s compiling)"
               if solved.compiled.fresh else "(compiled programs from the cache)"),
            f"energy: {solved.energy:.4g} (deformation {solved.terms['deformation']:.4g} "
            f"+ constraint {solved.terms['constraint']:.4g})",
            f"max handle error: {solved.handle_error:.3g} "
            f"({solved.handle_error / diag:.3%} of the bounding-box diagonal)",
        ])
        with _phase(quiet, cache, "picture"):
            picture = _png(mesh.faces, rest, after, handles=scene.handle_indices,
                           targets=scene.targets, summary=summary,
                           title="reddeform demo: a bar bent 90\u00b0 and twisted 90\u00b0 "
                                 "from handles at its ends")
        commit_outputs([(obj, _mesh_bytes(after, mesh.faces, obj)), (png, picture)])
    except BaseException:
        _remove_folders(created)
        raise
    _say(quiet, "reddeform demo", summary, f"time: {time.perf_counter() - start:.1f} s",
         f"wrote {obj}", f"wrote {png}")
    return EXIT_OK


def _make_folders(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents; return the ones created, deepest first."""
    missing = []
    while not folder.exists():
        missing.append(folder)
        folder = folder.parent
    for f in reversed(missing):
        f.mkdir()
    return missing


def _remove_folders(folders) -> None:
    """Remove folders this run created (deepest first), if they are still empty."""
    for f in folders:
        with contextlib.suppress(OSError):
            f.rmdir()


def _png(faces, before, after, **kwargs) -> bytes:
    from ._app.draw import png_before_after

    return png_before_after(faces, before, after, **kwargs)


def deform_command(args, *, cache: Path | None = None) -> int:
    """``reddeform deform``: solve for node transforms from handles and deform the mesh."""
    import numpy as np

    from ._app.compiler import use_quick_compiles
    from ._io.handle_file import load_handles
    from ._io.mesh import MESH_SAVE_FORMATS, load_mesh

    start = time.perf_counter()
    out = _check_output(args.out, MESH_SAVE_FORMATS, "--out")
    png = _check_output(args.png, ("png",), "--png") if args.png else None
    _check_distinct({"--out": out, "--png": png},
                    {"the input mesh": args.mesh, "the handle file": args.handles})
    mesh = load_mesh(args.mesh)
    rest = np.asarray(mesh.vertices, dtype=np.float64)
    indices, targets = load_handles(args.handles, rest)
    _say(args.quiet, f"mesh: {len(rest)} vertices, {len(mesh.faces)} faces; "
         f"handles: {len(indices)} vertices")

    if args.nodes is None:
        num_nodes = min(200, len(np.unique(rest, axis=0)))
    else:
        num_nodes = args.nodes
    # Cells are a voxel grid, with no geodesic form.
    distance = args.distance or ("euclidean" if args.weight == "cells" else "geodesic")
    settings = {"nodes": num_nodes, "weight": args.weight, "distance": distance,
                "energy": args.energy, "method": args.method, "solver": args.solver}
    use_quick_compiles(len(rest), num_nodes)  # before JAX's backend: `_stored_program` makes it
    stored = _stored_program(cache, "deform", rest, mesh.faces, indices, settings)
    if stored.program is not None:
        _stored_model_line(args.quiet, stored.program.facts)

    def build():
        # The model is built only for a program that is not stored.
        model, seen = _build_model(args.quiet, cache, rest, num_nodes=num_nodes,
                                   weight=args.weight, faces=mesh.faces, distance=distance)
        energy = args.energy or default_energy(args.weight)
        method = args.method or pick_method(model, energy)
        fn = _solve_function(model, rest, rest[indices], energy=energy, solver=args.solver,
                             method=method,
                             quadrature=quadrature_rule(args.weight, method, rest, mesh.faces))
        facts = {"label": f"{energy} energy ({method}), {args.solver}",
                 "model": _model_line(model), "num_nodes": model.num_nodes, "warnings": seen}
        return fn, facts

    solved = _solve_and_deform(args.quiet, cache, targets, stored, build)
    if not solved.converged:
        return _not_converged(solved)
    after = solved.deformed
    if not np.all(np.isfinite(after)):
        print("reddeform: error: the deformation is not finite; nothing written", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    err = solved.handle_error
    diag = float(np.linalg.norm(np.ptp(rest, axis=0)))
    summary = (f"{solved.facts['num_nodes']} nodes, {len(indices)} handle vertices, "
               f"{solved.steps} steps, energy {solved.energy:.4g}, max handle error "
               f"{err:.3g} ({err / diag:.2g} of the bounding-box diagonal)")
    files = [(out, _mesh_bytes(after, mesh.faces, out))]
    if png is not None:
        with _phase(args.quiet, cache, "picture"):
            files.append((png, _png(mesh.faces, rest, after, handles=indices, targets=targets,
                                    title=f"reddeform deform {Path(args.mesh).name}",
                                    summary=summary)))
    written = commit_outputs(files)
    _say(args.quiet, summary, f"time: {time.perf_counter() - start:.1f} s",
         *(f"wrote {p}" for p in written))
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
