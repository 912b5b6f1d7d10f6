"""What the image says about visibility: the barrier of eq. (12).

    h = 1 - (m / a)^k - (n / b)^k,     k even,  a = m_max = -m_min,  b = n_max = -n_min.

``h >= 0`` keeps the feature point inside a superellipse inscribed in the image (k = 2 an
ellipse; larger k approaches the image rectangle). ``h`` is a function of the pixel coordinates
alone, so it belongs with the camera: the env reports it as ground truth (``core``), and the
safety layer (``visform.safety.barrier``) builds the CBF terms of eq. (13) on top of it.

Each relation is one scalar function compiled with numba (``*_point``); the array functions
apply it over any leading batch dimensions.
"""

from __future__ import annotations

import numpy as np

from visform_env.camera import Intrinsics, project_point
from visform_env.dynamics import flat_batch
from visform_env.jit import njit

#: Reported barrier values are floored here: h -> -inf as the leader nears the camera plane, and
#: eq. (6) has no meaning behind it (x_F <= 0), where the reported value is the floor. Evaluated
#: there regardless, eq. (6) flips the signs of m and n and eq. (12) comes out positive (up to
#: 0.999 for a leader straight behind on paper_single), calling a leader the camera cannot see
#: "well inside the image"; the floor counts it as the violation it is.
BARRIER_FLOOR = -100.0


def describe_barrier(h: float, digits: int = 4) -> str:
    """A reported barrier value for people: the floor named as such, not printed as if -100
    had been measured."""
    if h <= BARRIER_FLOOR:
        return f"{BARRIER_FLOOR:g} (floor: a leader behind the camera, or h below the floor)"
    return f"{h:.{digits}g}"


def validate_k(k: object) -> int:
    """k must be an even integer >= 2 (eq. 12 with odd k would not bound negative pixels)."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 2 or k % 2:
        raise ValueError(f"barrier k must be an even integer >= 2, got {k!r}")
    return int(k)


# --------------------------------------------------------------------------- scalar relations


@njit
def ipow(x: float, k: int) -> float:
    """``x ** k`` for an integer ``k >= 1`` by repeated squaring (exact for small k)."""
    result = 1.0
    base = x
    while k > 0:
        if k & 1:
            result *= base
        k >>= 1
        if k:
            base *= base
    return result


@njit
def barrier_point(m: float, n: float, a: float, b: float, k: int) -> float:
    """h of eq. (12) from centred pixel coordinates."""
    return 1.0 - ipow(m / a, k) - ipow(n / b, k)


@njit
def true_barrier_point(
    x: float, y: float, a_m: float, a_n: float, hf: float, a: float, b: float, k: int
) -> float:
    """eq. (12) as a perfect camera would give it, floored at ``BARRIER_FLOOR``; behind the
    camera, where eq. (6) has no meaning, the floor."""
    m, n, in_front = project_point(x, y, a_m, a_n, hf)
    if not in_front:
        return BARRIER_FLOOR
    # beyond |ratio| = (2 - floor)^(1/k), h is below the floor whatever the other term:
    # clipping there reaches the floor for every k and never overflows
    top = (2.0 - BARRIER_FLOOR) ** (1.0 / k)
    rm = min(max(m / a, -top), top)
    rn = min(max(n / b, -top), top)
    return max(1.0 - ipow(rm, k) - ipow(rn, k), BARRIER_FLOOR)


# --------------------------------------------------------------------------- array functions


@njit
def _barrier_many(p, a, b, k, out):
    for i in range(p.shape[0]):
        out[i] = barrier_point(p[i, 0], p[i, 1], a, b, k)


@njit
def _true_barrier_many(r, cam, k, out):
    for i in range(r.shape[0]):
        out[i] = true_barrier_point(r[i, 0], r[i, 1], cam.a_m, cam.a_n, cam.feature_height,
                                    cam.a, cam.b, k)  # fmt: skip


def barrier(pixel: np.ndarray, a: float, b: float, k: int) -> np.ndarray:
    """h of eq. (12) from centred pixel coordinates ``(..., 2)``."""
    (p,), lead = flat_batch(pixel, last=((2,),))
    out = np.empty(p.shape[0])
    _barrier_many(p, float(a), float(b), validate_k(k), out)
    return out.reshape(lead)


def true_barrier(rel_body: np.ndarray, intr: Intrinsics, k: int) -> np.ndarray:
    """The value of eq. (12) a perfect camera would give, floored at ``BARRIER_FLOOR``.

    Behind the camera (``x_F <= 0``) the projection does not exist and the floor is reported.
    """
    (r,), lead = flat_batch(rel_body, last=((2,),))
    out = np.empty(r.shape[0])
    _true_barrier_many(r, intr.params, validate_k(k), out)
    return out.reshape(lead)
