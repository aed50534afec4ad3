"""Stored programs: a command's whole computation, traced once per machine and kept on disk.

JAX's persistent compilation cache saves the XLA compile of a program, not the Python work
in front of it: building the model, tracing the solver and lowering it (about 5 s of a
10 s repeated run on a 3.5k-vertex mesh, more than the solve). A command therefore wraps
its computation as one function of the few arrays that vary between runs (the handle
targets), with everything else (the model, the points, the solver's set-up) closed over as
constants, exports it (`jax.export`: StableHLO, serialised) and stores it under a key made
of the content of all it was built from. A repeated run with the same inputs loads the
program and its facts (what the command reports about the set-up it skips), and JAX's
cache supplies the compiled code: nothing is built, traced or compiled.

A key covers the arrays and settings a command names, this package's source files, the
versions of the libraries that trace it, the backend and the precision: any change
builds a new program. Entries are written whole (a temporary file, then a rename); one
that cannot be read is ignored, rebuilt and replaced.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import warnings
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

import jax
import numpy as np

OPTIONS = "compiler_options"  # the facts' entry of a program's XLA compile options
_TRACED_BY = ("jax", "jaxlib", "equinox", "lineax", "optimistix", "jaxopt", "numpy", "scipy")


@dataclasses.dataclass(frozen=True)
class Program:
    """A command's computation as one compiled function: ``run(*args)`` returns a dict of
    numpy arrays. `facts`: JSON-able values the command reports about the set-up it was
    built from (node counts, the method chosen, warnings raised while building), and
    under `OPTIONS` the XLA compile options it is compiled with."""

    run: Callable
    facts: dict


def _digest_of_sources() -> str:
    """sha256 of this package's Python sources and of the versions of what traces them."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[1]
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    for name in _TRACED_BY:
        try:
            h.update(f"{name}={metadata.version(name)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{name}=none".encode())
    return h.hexdigest()


def _update(h, part) -> None:
    """Feed ``part`` (arrays, numbers, strings, None, and tuples, lists and dicts of them)
    to the hash ``h``, with its type and shape, so that distinct parts never collide."""
    if isinstance(part, dict):
        h.update(b"dict")
        for k in sorted(part):
            _update(h, k)
            _update(h, part[k])
    elif isinstance(part, (tuple, list)):
        h.update(f"seq{len(part)}".encode())
        for p in part:
            _update(h, p)
    elif isinstance(part, (np.ndarray, jax.Array)):
        a = np.ascontiguousarray(part)
        h.update(f"array{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    elif part is None or isinstance(part, (str, int, float, bool)):
        h.update(repr((type(part).__name__, part)).encode())
    else:
        raise TypeError(f"cannot key a stored program on a {type(part).__name__}")


class ProgramStore:
    """Stored programs in ``folder`` (created when the first one is saved)."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self._sources = _digest_of_sources()

    def key(self, *parts) -> str:
        """The key of a program built from ``parts`` by this package, on this machine."""
        h = hashlib.sha256(self._sources.encode())
        device = jax.devices()[0]
        _update(h, (jax.default_backend(), device.device_kind, bool(jax.config.jax_enable_x64)))
        _update(h, parts)
        return h.hexdigest()[:32]

    def _path(self, key: str) -> Path:
        return self.folder / f"{key}.program"

    def load(self, key: str) -> Program | None:
        """The program stored under ``key``, or None (never stored, or unreadable)."""
        path = self._path(key)
        try:
            data = path.read_bytes()
        except OSError:
            return None
        try:
            header, _, body = data.partition(b"\n")
            facts = json.loads(header)
            exported = jax.export.deserialize(bytearray(body))
        except Exception as e:  # noqa: BLE001 - a damaged entry of a cache: rebuild it
            warnings.warn(f"ignoring the unreadable stored program {path.name} ({e})",
                          stacklevel=2)  # fmt: skip
            return None
        return Program(_call(exported, facts.get(OPTIONS)), facts)

    def save(self, key: str, exported: jax.export.Exported, facts: dict) -> None:
        """Store ``exported`` and its facts under ``key``, whole or not at all; a folder that
        cannot be written costs a warning, not the run."""
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            data = json.dumps(facts).encode() + b"\n" + bytes(exported.serialize())
            fd, tmp = tempfile.mkstemp(dir=self.folder, prefix=".", suffix=".tmp")
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                os.replace(tmp, self._path(key))
            except BaseException:
                os.unlink(tmp)
                raise
        except OSError as e:
            warnings.warn(f"could not store the compiled program in {self.folder}: "
                          f"{e.strerror or e}", stacklevel=2)  # fmt: skip


def _call(exported: jax.export.Exported, options: dict | None) -> Callable:
    return _numpy(jax.jit(exported.call, compiler_options=options or None))


def _numpy(run: Callable) -> Callable:
    return lambda *args: jax.tree.map(np.asarray, run(*args))


def build(fn: Callable, args: tuple, facts: dict, store: ProgramStore | None = None,
          key: str | None = None, options: dict | None = None) -> Program:  # fmt: skip
    """``fn`` (a function of the arrays ``args`` returning a dict of arrays) as a `Program`
    compiled with the library's `compile_options` and the XLA compile ``options`` (both
    kept in its facts), stored under ``key`` when a `store` is given.

    ``fn`` is traced here, so that the errors of the computation itself (bad input) are
    raised as they are. A program that cannot be exported (one with a host callback) is
    run without being stored, with a warning."""
    from .._geometry.compiled import compile_options  # the library: loaded to build alone

    options = {**compile_options(), **(options or {})}  # the library's, then the command's
    facts = {**facts, OPTIONS: options}
    jitted = jax.jit(fn, compiler_options=options or None)
    specs = tuple(jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype) for a in args)
    jitted.trace(*specs)
    if store is None:
        return Program(_numpy(jitted), facts)
    try:
        exported = jax.export.export(jitted)(*specs)  # reuses the trace above
    except (ValueError, NotImplementedError) as e:  # host callbacks: either, by version
        warnings.warn(f"the compiled program is not stored: {e}", stacklevel=2)
        return Program(_numpy(jitted), facts)
    store.save(key, exported, facts)
    return Program(_call(exported, options), facts)
