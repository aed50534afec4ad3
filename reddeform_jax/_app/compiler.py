"""The XLA flags and compile options the command line compiles with.

XLA's CPU backend emits each fused kernel through a newer MLIR-based fusion emitter by
default. On this library's solver programs the older elemental emitter
(``--xla_cpu_use_fusion_emitters=false``) compiles them in about half to two thirds of the
time and the compiled code runs as fast: the bunny's stored solve program (200 nodes,
about 1000 kernels) 6.5 -> 3.3 s to compile, its run 11 -> 9 ms; a 1000-node `prepare`
and first solve 8-11 -> 5.5-7 s, later solves unchanged (``python -m
benchmarks.cpu_compile``). The flag changes no answer beyond rounding.

XLA reads ``XLA_FLAGS`` once, when JAX creates its backend, and aborts the process on a
flag it does not know, so the flag is added only where the installed jaxlib names it and
the user's own ``XLA_FLAGS`` does not set it either way.

A command compiles its programs and runs each of them once: on a small mesh with a small
model, LLVM's optimisations cost more time than they save, in the solve program
(`program_options`) and in every program before it (`use_quick_compiles`).
"""

from __future__ import annotations

import importlib.util
import mmap
import os
from collections.abc import Callable, MutableMapping
from pathlib import Path

FUSION_EMITTERS = "xla_cpu_use_fusion_emitters"
BACKEND_LEVEL = "xla_backend_optimization_level"


def _jaxlib_knows(flag: str) -> bool:
    """Whether the installed jaxlib's XLA library holds the name ``flag`` (its flag
    table does: a name absent there is not a flag this XLA parses)."""
    spec = importlib.util.find_spec("jaxlib")
    if spec is None or spec.origin is None:
        return False
    for path in sorted(Path(spec.origin).parent.glob("libjax_common*.so")):
        try:
            with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
                if m.find(flag.encode()) >= 0:
                    return True
        except (OSError, ValueError):
            continue
    return False


def use_fast_cpu_compiles(environ: MutableMapping[str, str] | None = None) -> bool:
    """Add ``--xla_cpu_use_fusion_emitters=false`` to ``environ["XLA_FLAGS"]`` (default
    `os.environ`) unless it already names that flag or this jaxlib lacks it. Takes effect
    only before JAX creates its backend (the first computation or device query of the
    process). Returns whether the flag is now in ``XLA_FLAGS`` with that value."""
    return _add_flag(environ, FUSION_EMITTERS, "false", lambda: _jaxlib_knows(FUSION_EMITTERS))


def _add_flag(environ, name: str, value: str, wanted: Callable[[], bool]) -> bool:
    """Add ``--name=value`` to ``environ["XLA_FLAGS"]`` (default `os.environ`) where
    ``wanted()``, unless ``XLA_FLAGS`` already names the flag (the user's setting wins).
    Returns whether ``XLA_FLAGS`` now sets it to ``value``."""
    environ = os.environ if environ is None else environ
    flags = environ.get("XLA_FLAGS", "")
    if name in flags:
        return f"--{name}={value}" in flags.split()
    if not wanted():
        return False
    environ["XLA_FLAGS"] = f"{flags} --{name}={value}".strip()
    return True


# Up to this many nodes a command's program compiles without LLVM's optimisations. The
# bunny's deform program (older emitter, level 2 -> 0; `python -m benchmarks.cpu_compile
# --nodes 200 1000 3000`): 200 nodes 3.3 -> 1.6 s to compile, 9 -> 40 ms to run; 1000
# nodes 2.9 -> 1.8 s, 0.12 -> 0.31 s; 3000 nodes 3.2 -> 1.9 s, 2.5 -> 12 s.
SMALL_MODEL = 1000


def program_options(num_nodes: int) -> dict:
    """The XLA compile options (`jax.jit`'s ``compiler_options``) of a command's solve
    program for a model of ``num_nodes`` nodes: backend optimisation level 0 up to
    `SMALL_MODEL` nodes, XLA's defaults above."""
    return {BACKEND_LEVEL: 0} if num_nodes <= SMALL_MODEL else {}


# Up to this many points (with at most `SMALL_MODEL` nodes), every program a command
# compiles does so without LLVM's optimisations: building the model, binding, the solve's
# set-up, the solve. Cold runs without and with, interleaved on a busy machine (`python -m
# benchmarks.quick_compiles 3`; medians): `reddeform demo` (7k vertices, 60 nodes) 18.7 ->
# 13.9 s; `reddeform deform` on the bunny (3.5k vertices, 200 nodes) 21.8 -> 20.2 s. On
# the armadillo (43k vertices, 200 nodes) the set-up runs slower by more than it compiles
# faster: 38.3 -> 48.2 s (``2 --armadillo``).
SMALL_MESH = 10_000


def use_quick_compiles(num_points: int, num_nodes: int,
                       environ: MutableMapping[str, str] | None = None) -> bool:  # fmt: skip
    """For a command on at most `SMALL_MESH` points and `SMALL_MODEL` nodes, add
    ``--xla_backend_optimization_level=0`` to ``environ["XLA_FLAGS"]`` (default
    `os.environ`), unless it already sets that level: every program of the process then
    compiles without LLVM's optimisations. Like `use_fast_cpu_compiles`, it takes effect
    only before JAX creates its backend. Returns whether ``XLA_FLAGS`` now sets level 0."""
    small = lambda: num_points <= SMALL_MESH and num_nodes <= SMALL_MODEL
    return _add_flag(environ, BACKEND_LEVEL, "0", small)


# The fit program's options. It closes over its model and points, and XLA's constant
# folding evaluates the set-up's array code on those constants at compile time in its
# slow evaluator (the bunny on an 8k-point scan: 2.5 s of 11 s); its rounds, not its
# compilation, dominate a run, so the backend's optimisations stay on. (The solve
# program compiles faster with the folding: 8.2 against 9.0 s cold.)
FIT_OPTIONS = {"xla_disable_hlo_passes": "constant_folding"}
