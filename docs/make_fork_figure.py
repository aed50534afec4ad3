"""Make ``docs/fork.png``: ``python docs/make_fork_figure.py`` (from the repository root,
about half a minute).

The tests' tuning fork (two tines 0.1 apart, joined at the base): the base pinned, the
upper tine's tip lifted by 0.5, solved with `rd.solve` and drawn from the side, once with
a model in Euclidean distance (`from_mesh(..., distance="euclidean")`, which is
`from_points`) and once in geodesic distance (the default of `from_mesh`).
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402

jax.config.update("jax_enable_x64", True)

import reddeform_jax as rd  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
from test_geodesic import tuning_fork  # noqa: E402


def lift(distance: str, num_nodes: int = 60):
    v, f = tuning_fork()
    model = rd.ReducedModel.from_mesh(v, f, num_nodes=num_nodes, distance=distance)
    base = np.flatnonzero(v[:, 0] < 0.2)
    upper = np.flatnonzero((v[:, 0] > 1.2) & (v[:, 2] > 0.1))
    lower = np.flatnonzero((v[:, 0] > 1.2) & (v[:, 2] < 0.1))
    sources = v[np.concatenate([base, upper])]
    targets = sources.copy()
    targets[len(base):, 2] += 0.5
    sol = rd.solve(model, sources, targets)
    after = np.asarray(rd.deform(model, sol.transforms, v))
    moved = float(np.linalg.norm(after[lower] - v[lower], axis=1).max())
    return v, f, after, model, np.concatenate([base, upper]), moved


def side(ax, v, f, after, model, handles, moved, distance):
    front = f[np.abs(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])[:, 1]) > 0]
    ax.add_collection(PolyCollection(v[front][:, :, [0, 2]], facecolor="0.85",
                                     edgecolor="none", label="rest pose"))
    base, upper = v[:, 0] <= 0.25, v[:, 2] > 0.1
    parts = ((base, "0.45"), (~base & upper, "tab:blue"), (~base & ~upper, "tab:orange"))
    for part, colour in parts:
        tri = front[part[front].any(axis=1)]
        ax.add_collection(PolyCollection(after[tri][:, :, [0, 2]], facecolor=colour,
                                         edgecolor="none", alpha=0.85))
    g = np.asarray(model.nodes)
    ax.plot(g[:, 0], g[:, 2], "k.", ms=3, label=f"{model.num_nodes} nodes (rest)")
    ax.plot(after[handles, 0], after[handles, 2], "r.", ms=2, label="handles")
    ax.set_title(f"{distance}: the other tine's tip moves {moved:.3f}", fontsize=11)
    ax.set_xlim(-0.05, 1.35)
    ax.set_ylim(-0.15, 0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.legend(loc="upper left", fontsize=8, frameon=False)


def fork_figure(path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), dpi=100)
    for ax, distance in zip(axes, ("euclidean", "geodesic")):
        v, f, after, model, handles, moved = lift(distance)
        side(ax, v, f, after, model, handles, moved, distance)
        print(f"{distance}: other tine's tip moved {moved:.4f}")
    fig.suptitle("Tuning fork, base pinned, upper tine's tip lifted by 0.5 "
                 "(tines 0.1 apart; from_mesh, 60 Gaussian nodes, generalized energy)",
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=100, facecolor="white")
    plt.close(fig)
    print(f"wrote {path}")


def main(argv: list[str]) -> int:
    out = Path(argv[1]) if len(argv) > 1 else HERE
    out.mkdir(parents=True, exist_ok=True)
    fork_figure(out / "fork.png")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
