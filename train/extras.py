"""The optional dependencies (``pyproject.toml``'s extras): found or not, and one clear error
naming the extra to install when a command needs one that is missing.

A command that needs an extra calls ``require`` before its work, where the heavy libraries are
imported; the error is a ``ValueError`` (a user's environment, not a bug), so the CLI prints
its message and exits 2 instead of reporting an internal error.
"""

from __future__ import annotations

import importlib.util

#: Each extra's top-level modules that the code paths needing the extra import.
EXTRAS: dict[str, tuple[str, ...]] = {
    "train": ("torch", "stable_baselines3"),
    "bench": ("mpe2", "vmas"),
    "marl": ("torch", "torchrl", "tensordict"),
}


class MissingExtra(ValueError):
    """An optional dependency is not installed; the message says which extra brings it."""


def missing(extra: str) -> tuple[str, ...]:
    """The modules of ``extra`` that do not import here (empty when all do)."""
    if extra not in EXTRAS:
        raise KeyError(f"unknown extra {extra!r}; extras are {sorted(EXTRAS)}")
    return tuple(m for m in EXTRAS[extra] if not _found(m))


def require(extra: str, what: str) -> None:
    """Raise ``MissingExtra`` naming ``what`` needs and the install command when ``extra``'s
    modules are not all installed."""
    absent = missing(extra)
    if absent:
        raise MissingExtra(
            f"{what} needs {' and '.join(absent)}, not installed: pip install 'visform[{extra}]'"
        )


def _found(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a broken or blocked install counts as missing
        return False
