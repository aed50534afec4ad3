"""The tests' run-time type checker: jaxtyping's shapes and dtypes, checked by beartype, on
every function and class of the package (``--jaxtyping-packages`` in pyproject.toml).

Calls written in a test module are a user's calls, and are not checked: the package's
entry points check their own arguments and raise the errors users see, which the
bad-input tests ask for word for word, and a type checker in front of them would answer
first with its own. Every call the package makes, to itself or through jax, is checked."""

import sys

from beartype import beartype

# Frames between a call and this checker, skipped to find who made the call.
_PLUMBING = ("jaxtyping", "beartype", "equinox", __name__)


def _called_from_a_test() -> bool:
    frame = sys._getframe(2)
    while frame is not None:
        module = frame.f_globals.get("__name__", "")
        if not module.startswith(_PLUMBING):
            return module.rpartition(".")[2].startswith("test_")
        frame = frame.f_back
    return False


def typechecker(fn):
    """`beartype` for `fn`, except in calls made by a test."""
    checked = beartype(fn)

    def call(*args, **kwargs):
        return (fn if _called_from_a_test() else checked)(*args, **kwargs)

    return call
