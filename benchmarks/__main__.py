"""``python -m benchmarks run [--quick] [--suite NAME ...] [--device cpu|gpu] [--out DIR]``."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
import traceback
from pathlib import Path

SUITES = ("libigl", "scipy", "naive", "solvers", "scaling", "gradients", "natural", "fit",
          "cli")


def _parse(argv):
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run benchmark suites and write results")
    r.add_argument("--quick", action="store_true", help="small sizes (< 2 min on 2 cores)")
    r.add_argument("--smoke", action="store_true",
                   help="the smallest configuration (CI smoke test); implies --quick")
    r.add_argument("--suite", action="append", default=None,
                   help=f"suite(s) to run, repeatable or comma-separated: {', '.join(SUITES)}")
    r.add_argument("--device", choices=("cpu", "gpu"), default="cpu")
    r.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    r.add_argument("--repeats", type=int, default=5, help="timed runs after warm-up (>= 5)")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    r.add_argument("--rows", action="append", default=[],
                   help="run only the rows whose name contains this (repeatable; the "
                        "natural suite), e.g. --rows 'solve:'")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = _parse(argv)
    suites = []
    for item in args.suite or [",".join(SUITES)]:
        suites += [s.strip() for s in item.split(",") if s.strip()]
    unknown = [s for s in suites if s not in SUITES]
    if unknown:
        print(f"unknown suite(s): {', '.join(unknown)}; choose from {', '.join(SUITES)}",
              file=sys.stderr)
        return 2
    # The platform must be chosen before jax is imported anywhere.
    os.environ["JAX_PLATFORMS"] = "cuda" if args.device == "gpu" else "cpu"
    os.environ.setdefault("MPLBACKEND", "Agg")
    import jax

    jax.config.update("jax_enable_x64", True)
    try:
        jax.devices()
    except Exception as e:  # noqa: BLE001 - jax raises RuntimeError or AssertionError
        print(f"--device {args.device}: no such device here ({type(e).__name__}: {e})",
              file=sys.stderr)
        return 2

    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from . import _common

    console = Console(stderr=True)
    ctx = _common.Context(quick=args.quick or args.smoke, smoke=args.smoke,
                          repeats=max(2 if args.smoke else 5, args.repeats), device=args.device,
                          rows=tuple(args.rows))
    info = _common.machine_info()
    console.print(f"[bold]benchmarks[/] on {info['cpu_model']} ({info['cores']} cores), "
                  f"{info['device']}, jax {info['jax']}; "
                  f"{'smoke' if args.smoke else 'quick' if args.quick else 'full'} run; "
                  f"results -> {args.out}")
    failed = []
    # Redrawn only when a suite advances: a refresh thread redrawing ten times a second
    # ran beside the timed calls and slowed them (the 1000-node full solve: 247 -> 289 ms).
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}"),
                  TimeElapsedColumn(), console=console, transient=False,
                  auto_refresh=False) as progress:
        overall = progress.add_task("suites", total=len(suites))
        for name in suites:
            task = progress.add_task(f"  {name}", total=None)

            def advance(text, task=task, name=name):
                progress.update(task, advance=1, description=f"  {name}: {text}", refresh=True)

            ctx.advance = advance
            ctx.log = progress.console.print
            start = time.perf_counter()
            try:
                module = importlib.import_module(f"benchmarks.suite_{name}")
                rows, targets, notes = module.run(ctx)
            except Exception:  # noqa: BLE001 - report and go on with the other suites
                failed.append(name)
                progress.console.print(f"[red]suite {name} failed[/]\n{traceback.format_exc()}")
                progress.advance(overall)
                continue
            elapsed = time.perf_counter() - start
            notes = (notes + " " if notes else "") + f"Suite wall time {elapsed:.1f} s."
            _common.write_results(args.out, name, rows, targets, ctx, info, notes)
            _write_markdown(args.out, name, rows, targets, notes, info, ctx, module)
            progress.update(task, description=f"  {name}: done in {elapsed:.0f} s", refresh=True)
            progress.advance(overall)
    if not args.no_plots:
        try:
            from . import plots

            for path in plots.make_all(args.out):
                console.print(f"plot: {path}")
        except Exception:  # noqa: BLE001
            console.print(f"[red]plots failed[/]\n{traceback.format_exc()}")
    _write_index(args.out)
    if failed:
        console.print(f"[red]failed suites: {', '.join(failed)}[/]")
        return 1
    return 0


def _write_markdown(out: Path, name, rows, targets, notes, info, ctx, module) -> None:
    from . import _common

    columns = getattr(module, "COLUMNS", None)
    title = getattr(module, "TITLE", name)
    md = [f"# {title}\n", f"{'Quick' if ctx.quick else 'Full'} run on {info['cpu_model']}, "
          f"{info['cores']} cores, {info['device']}, jax {info['jax']} "
          f"(float64). {notes}\n"]
    if targets:
        md += ["## Targets\n", _common.targets_table(targets)]
    md += ["## Measurements\n", _common.markdown_table(rows, columns)]
    if columns:
        md += ["<details><summary>All columns</summary>\n", _common.markdown_table(rows),
               "</details>\n"]
    (out / f"{name}.md").write_text("\n".join(md))


def _write_index(out: Path) -> None:
    import json

    from . import _common

    out.mkdir(parents=True, exist_ok=True)
    targets = []
    for path in sorted(out.glob("*.json")):
        doc = json.loads(path.read_text())
        for t in doc.get("targets", []):
            targets.append({**t, "name": f"{doc['suite']}: {t['name']}"})
    (out / "targets.md").write_text("# All targets\n\n" + _common.targets_table(targets))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] if len(sys.argv) > 1 else ["--help"]))
