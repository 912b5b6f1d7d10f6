"""Checks shared by the scenario schema's sections: ``ConfigError`` and the range tests.

Every section (``visform_env.config`` and the modules it draws sections from) validates its
fields with these, so every message has one shape: the field, what was expected, the value.
"""

from __future__ import annotations

import math
from typing import Any

from visform_env import formation as fm

#: Largest coordinate anywhere in a scenario (m): the leader's track, waypoints, initial poses,
#: formation points. Far beyond any robot formation; small enough that squared distances stay
#: exact to many digits (at 1e300 they overflowed: formation error inf).
MAX_COORDINATE = fm.MAX_COORDINATE
#: Largest angle in degrees a scenario may give (ten turns either way).
MAX_DEGREES = 3600.0


class ConfigError(ValueError):
    """A scenario value that is missing, of the wrong type or out of range."""


def fail(path: str, value: Any, expected: str) -> None:
    raise ConfigError(f"{path}: expected {expected}, got {value!r}")


def check(cond: bool, path: str, value: Any, expected: str) -> None:
    if not cond:
        fail(path, value, expected)


def is_finite(x: float) -> bool:
    """A finite real number (``True``/``False`` are not numbers here)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def bounded(
    value: Any,
    path: str,
    lo: float,
    hi: float,
    expected: str,
    unit: str = "",
    *,
    open_lo: bool = False,
    integer: bool = False,
) -> None:
    """``lo <= value <= hi`` (``lo < value`` with ``open_lo``), finite (an integer with
    ``integer``), or a ``ConfigError``: ``expected`` says the lower bound, the upper is added."""
    ok = (is_int(value) if integer else is_finite(value)) and (
        (lo < value if open_lo else lo <= value) and value <= hi
    )
    top = str(int(hi)) if integer else f"{hi:g}"
    check(ok, path, value, f"{expected} and at most {top}" + (f" {unit}" if unit else ""))


def is_point(p: Any, n: int = 2) -> bool:
    """``n`` finite numbers, the first two (x, y) within ``MAX_COORDINATE``; a third (a heading
    in degrees) within ``MAX_DEGREES``."""
    return (
        isinstance(p, (tuple, list))
        and len(p) == n
        and all(is_finite(c) for c in p)
        and all(abs(c) <= MAX_COORDINATE for c in p[:2])
        and all(abs(c) <= MAX_DEGREES for c in p[2:])
    )
