"""Regenerate README.md's performance block from the committed result JSON.

``python -m benchmarks.readme_table [--results DIR] [--readme PATH]`` replaces only the text
between ``<!-- perf-table:start -->`` and ``<!-- perf-table:end -->``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import _common as C

START, END = "<!-- perf-table:start -->", "<!-- perf-table:end -->"


def _docs(results: Path) -> dict:
    return {p.stem: json.loads(p.read_text()) for p in sorted(results.glob("*.json"))}


def block(results: Path, rel: str = "benchmarks/results") -> str:
    docs = _docs(results)
    if not docs:
        return "No benchmark results committed yet (`python -m benchmarks run`).\n"
    dates = sorted(d["created"][:10] for d in docs.values())
    quick = any(d["quick"] for d in docs.values())
    # Suites rerun on another machine keep their own; the line names each with its suites.
    machines: dict[str, list[str]] = {}
    for name, d in docs.items():
        m = d["machine"]
        label = f"{m['cpu_model']}, {m['cores']} cores ({m['device']}), jax {m['jax']}"
        machines.setdefault(label, []).append(name)
    where = (next(iter(machines)) if len(machines) == 1 else "; ".join(
        f"{label} ({', '.join(names)})" for label, names in machines.items()))
    lines = [
        f"Measured on {where}, "
        f"float64, {dates[0]}{'' if dates[0] == dates[-1] else ' to ' + dates[-1]}"
        f"{' (quick run)' if quick else ''}: a shared 2-core machine with other jobs "
        "running, so absolute times are noisy (each figure is the median of >= 5 warm runs "
        "unless a table says fewer). Reproduce with `python -m benchmarks run` (results in "
        f"`{rel}/`, one JSON + Markdown file per suite); this block is regenerated from the "
        "JSON by `python -m benchmarks.readme_table`. No GPU was lent to this work: the GPU "
        "targets are open (`python -m benchmarks run --device gpu` measures them).",
        "",
        "**Targets**",
        "",
    ]
    targets = []
    for name, d in docs.items():
        targets += [{**t, "name": f"{t['name']} ({name})"} for t in d.get("targets", [])]
    lines.append(C.targets_table(targets))
    if "libigl" in docs:
        rows = []
        for r in docs["libigl"]["rows"]:
            # Quality is that of a full solve; rows without one show only the interactive
            # columns (their update's handle miss and objective excess over a converged one).
            full = r.get("full_solve_median_s") is not None
            rows.append({
                "mesh": r["mesh"], "vertices": r["vertices"], "handles": r["handles"],
                "method": "libigl arap" if r["side"] == "libigl" else f"rd {r['config']}",
                "interactive re-solve": C.fmt_t(r.get("interactive_median_s")),
                "vs libigl": _ratio(r.get("interactive_ratio_vs_igl")),
                "steps": r.get("interactive_iterations_median"),
                "update's handle error / diag": r.get("interactive_handle_error_rel"),
                "update's objective excess": r.get("interactive_energy_excess"),
                "full solve": C.fmt_t(r.get("full_solve_median_s")),
                "ARAP energy": r.get("arap_energy") if full else None,
                "ARAP energy vs libigl": _ratio(r.get("arap_ratio_vs_igl")),
                "edge strain (RMS)": r.get("edge_strain_rms") if full else None,
                "handle error / diag": r.get("handle_error_rel") if full else None,
            })
        lines += ["**vs libigl ARAP** (same handles; quality of both full-solve outputs by "
                  "one shared function)", "", C.markdown_table(rows)]
    if "scaling" in docs:
        rows = [{"nodes": r["nodes"], "points": r["points"], "handles": r["handles"],
                 "iterations": r["iterations"], "full solve": C.fmt_t(r["solve_median_s"])
                 if r["case"] == "full solve" else "(capped at 2 steps)",
                 "per iteration": C.fmt_t(r["per_iteration_s"]),
                 "cold compile": C.fmt_t(r["compile_s"])}
                for r in docs["scaling"]["rows"] if "per_iteration_s" in r]
        lines += ["**Scaling** (`rd.solve`, library defaults)", "", C.markdown_table(rows)]
    if "scipy" in docs:
        rows = [{"nodes": r["nodes"], "method": r["side"], "time": C.fmt_t(r["time_median_s"]),
                 "runs": r["time_runs"], "energy": r["energy"],
                 "speed-up": _ratio(r.get("speedup_vs_scipy"))} for r in docs["scipy"]["rows"]]
        lines += ["**vs scipy least_squares** (same residuals, same tolerance)", "",
                  C.markdown_table(rows)]
    if "natural" in docs:
        rows = [{"call": r["call"], "time": C.fmt_t(r["time_median_s"]),
                 "tuned call": r.get("tuned", ""), "tuned": C.fmt_t(r.get("tuned_median_s")),
                 "ratio": _ratio(r.get("ratio_vs_tuned"))} for r in docs["natural"]["rows"]]
        lines += ["**Natural calls** (`deform`, `energy` and `solve` as users write them, "
                  "against the tuned call: a pre-computed binding, `prepared.solve`)", "",
                  C.markdown_table(rows)]
    for png, alt in (("scaling.png", "time vs nodes"), ("libigl.png", "vs libigl"),
                     ("baselines.png", "vs scipy and naive optimistix")):
        if (results / png).is_file():
            lines.append(f"![{alt}]({rel}/{png})")
    lines.append("")
    lines.append(f"Every suite's full table: `{rel}/*.md`; all targets: `{rel}/targets.md`.")
    return "\n".join(lines) + "\n"


def _ratio(v):
    return "" if v is None else f"{v:.3g}x"


def update_readme(readme: Path, results: Path) -> None:
    text = readme.read_text()
    if START not in text or END not in text:
        raise SystemExit(f"{readme} has no {START} ... {END} markers")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    readme.write_text(head + START + "\n" + block(results) + END + tail)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.readme_table", description=__doc__)
    p.add_argument("--results", type=Path, default=C.REPO / "benchmarks" / "results")
    p.add_argument("--readme", type=Path, default=C.REPO / "README.md")
    p.add_argument("--print", action="store_true", help="print the block instead")
    args = p.parse_args(argv)
    if args.print:
        sys.stdout.write(block(args.results))
    else:
        update_readme(args.readme, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
