"""PNG plots from the result JSON files: time vs nodes (log-log), bars vs libigl."""

from __future__ import annotations

import json
from pathlib import Path


def _load(out: Path, suite: str):
    path = out / f"{suite}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def make_all(out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    made = []
    for fn in (scaling_plot, libigl_plot, baselines_plot):
        p = fn(Path(out))
        if p is not None:
            made.append(p)
    return made


def _machine(doc) -> str:
    m = doc["machine"]
    return f"{m['cpu_model']}, {m['cores']} cores, {m['device']}"


def scaling_plot(out: Path):
    import matplotlib.pyplot as plt

    doc = _load(out, "scaling")
    if doc is None:
        return None
    solves = [r for r in doc["rows"] if r.get("case", "").startswith(("full solve", "solve"))]
    deform = [r for r in doc["rows"] if r.get("case") == "deform"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    ax = axes[0]
    full = [r for r in solves if r["case"] == "full solve"]
    if full:
        ax.loglog([r["nodes"] for r in full], [r["solve_median_s"] for r in full], "o-",
                  label="full solve (median)")
    ax.loglog([r["nodes"] for r in solves], [r["per_iteration_s"] for r in solves], "s-",
              label="per outer iteration")
    ax.loglog([r["nodes"] for r in solves], [r["compile_s"] for r in solves], "^--",
              label="cold compile")
    if solves:
        n0, t0 = solves[0]["nodes"], solves[0]["per_iteration_s"]
        ns = [r["nodes"] for r in solves]
        ax.loglog(ns, [t0 * n / n0 for n in ns], ":", color="grey", label="linear in nodes")
    ax.set_xlabel("nodes")
    ax.set_ylabel("seconds")
    ax.set_title("rd.solve vs nodes")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax = axes[1]
    if deform:
        ax.loglog([r["points"] for r in deform], [r["time_median_s"] for r in deform], "o-",
                  label="rd.deform (bound points)")
        ax.set_xlabel("points")
        ax.set_ylabel("seconds")
        ax.set_title(f"deform, {deform[0]['nodes']} nodes")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(_machine(doc), fontsize=9)
    fig.tight_layout()
    path = out / "scaling.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def libigl_plot(out: Path):
    import matplotlib.pyplot as plt
    import numpy as np

    doc = _load(out, "libigl")
    if doc is None or not doc["rows"]:
        return None
    rows = doc["rows"]
    meshes = list(dict.fromkeys(r["mesh"] for r in rows))
    sides = list(dict.fromkeys((r["side"], r["config"]) for r in rows if r["side"] == "libigl"
                               or True))
    labels = []
    for side, config in sides:
        label = "libigl arap" if side == "libigl" else f"rd {config}"
        if label not in labels:
            labels.append(label)

    def find(mesh, label):
        for r in rows:
            lab = "libigl arap" if r["side"] == "libigl" else f"rd {r['config']}"
            if r["mesh"] == mesh and lab == label:
                return r
        return None

    metrics = [("interactive_median_s", "interactive re-solve (s)", True),
               ("full_solve_median_s", "full solve from rest (s)", True),
               ("arap_energy", "ARAP spokes energy (normalised)", False),
               ("edge_strain_rms", "RMS edge strain", False)]
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 4.2))
    x = np.arange(len(meshes))
    width = 0.8 / len(labels)
    for ax, (key, title, log) in zip(axes, metrics):
        for i, label in enumerate(labels):
            vals = [(find(m, label) or {}).get(key) for m in meshes]
            vals = [np.nan if v is None else v for v in vals]
            ax.bar(x + (i - (len(labels) - 1) / 2) * width, vals, width, label=label)
        ax.set_xticks(x, [m.split(" ")[0] for m in meshes], rotation=20, fontsize=8)
        ax.set_title(title, fontsize=9)
        if log:
            ax.set_yscale("log")
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"reddeform_jax vs libigl ARAP — {_machine(doc)}", fontsize=9)
    fig.tight_layout()
    path = out / "libigl.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def baselines_plot(out: Path):
    """Solve time of scipy, naive optimistix and rd.solve at the same node counts."""
    import matplotlib.pyplot as plt

    sp, nv = _load(out, "scipy"), _load(out, "naive")
    if sp is None and nv is None:
        return None
    fig, ax = plt.subplots(figsize=(6, 4.2))
    series = {}
    for doc in (sp, nv):
        if doc is None:
            continue
        for r in doc["rows"]:
            name = r["side"] if doc is sp else r["side"]
            if doc is sp and name == "reddeform_jax":
                name = "rd.solve gauss_newton (rtol 1e-8)"
            series.setdefault(name, []).append((r["nodes"], r["time_median_s"]))
    for name, pts in series.items():
        pts.sort()
        ax.loglog([p[0] for p in pts], [p[1] for p in pts], "o-", label=name)
    ax.set_xlabel("nodes")
    ax.set_ylabel("solve time, median (s)")
    ax.set_title("same reduced problem: scipy trf, naive optimistix, rd.solve", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.suptitle(_machine(sp or nv), fontsize=8)
    fig.tight_layout()
    path = out / "baselines.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
