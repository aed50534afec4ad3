"""A numpy array as static jit data: hashed once by its content, read-only."""

from __future__ import annotations

import numpy as np


class StaticArray:
    """A read-only copy of a numpy array, usable as a static pytree field or a static
    argument of `jax.jit` / `equinox.filter_jit`: two of them are equal when their shapes,
    dtypes and contents are, so an equal table reuses a compiled program."""

    __slots__ = ("array", "_hash")

    def __init__(self, array: np.ndarray):
        self.array = np.array(array, copy=True)
        self.array.setflags(write=False)
        self._hash = hash((self.array.shape, self.array.dtype.str, self.array.tobytes()))

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        return isinstance(other, StaticArray) and (
            other is self
            or (self._hash == other._hash and self.array.dtype == other.array.dtype
                and np.array_equal(self.array, other.array))
        )  # fmt: skip

    def __repr__(self):
        return f"StaticArray{self.array.shape}"
