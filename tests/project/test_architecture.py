"""The import rules of ARCHITECTURE.md: imports run down the layers, never in a circle."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "reddeform_jax"

# Bottom to top; a module may import its own layer and those listed before it.
LAYERS = [
    ("_geometry",),
    ("_io",),
    ("_weights",),
    ("_model",),
    ("_energy",),
    ("_terms",),
    ("_linear",),
    ("_solvers",),
    ("_app", "cli", "render", "__main__", "internal", "__init__"),
]
RANK = {name: rank for rank, names in enumerate(LAYERS) for name in names}


def _layer(module: str) -> str:
    """``reddeform_jax._linear.cg`` -> ``_linear``; ``reddeform_jax`` -> ``__init__``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module of the package that ``path`` imports, at any depth of its code."""
    here = _module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("reddeform_jax"):
                continue
            for alias in node.names:  # `from . import x` may name a module
                sub = f"{target}.{alias.name}"
                found.add(sub if (PACKAGE.parent / sub.replace(".", "/")).exists() or
                          (PACKAGE.parent / (sub.replace(".", "/") + ".py")).exists() else target)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("reddeform_jax")}
    return found


def _graph() -> dict[str, set[str]]:
    files = [p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts]
    return {_module_name(p): _imports(p) for p in files}


def test_every_module_belongs_to_a_layer():
    unknown = {m for m in _graph() if _layer(m) not in RANK}
    assert not unknown, f"modules outside every layer of ARCHITECTURE.md: {sorted(unknown)}"


@pytest.mark.parametrize("module", sorted(_graph()))
def test_imports_run_down_the_layers(module):
    rank = RANK[_layer(module)]
    upward = {m for m in _graph()[module] if RANK.get(_layer(m), -1) > rank}
    assert not upward, f"{module} imports from a layer above it: {sorted(upward)}"


def test_geometry_and_io_are_independent():
    graph = _graph()
    for a, b in (("_geometry", "_io"), ("_io", "_geometry")):
        bad = {m for m in graph if _layer(m) == a and any(_layer(t) == b for t in graph[m])}
        assert not bad, f"{a} imports {b}: {sorted(bad)}"


def test_no_import_cycles():
    graph = _graph()
    state: dict[str, int] = {}  # 1 on the path, 2 done

    def visit(m, path):
        state[m] = 1
        for t in sorted(graph.get(m, ())):
            if t not in graph or t == m:
                continue
            if state.get(t) == 1:
                raise AssertionError("import cycle: " + " -> ".join(path + [m, t]))
            if state.get(t) is None:
                visit(t, path + [m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])


def test_the_package_is_type_checked_while_testing(request):
    """jaxtyping's hook checks the package's calls: a wrong shape passed from outside a
    test module (here code whose module is ``a_caller``) is a `TypeCheckError`."""
    if not request.config.getoption("jaxtyping_packages", None):
        pytest.skip("run without --jaxtyping-packages")
    import jax.numpy as jnp
    import jaxtyping

    from reddeform_jax._geometry import rigid

    call = eval("lambda: skew(jnp.zeros((2, 4)))", {"__name__": "a_caller", "jnp": jnp,
                                                      "skew": rigid.skew})  # fmt: skip
    with pytest.raises(jaxtyping.TypeCheckError, match="skew"):
        call()
    assert rigid.skew(jnp.zeros((2, 3))).shape == (2, 3, 3)
