"""The pixel-space visibility barrier, eq. (12), and the rows of the CBF-QP, eq. (13).

    h = 1 - (m / a)^k - (n / b)^k,     k even,  a = m_max = -m_min,  b = n_max = -n_min.

``h >= 0`` keeps the feature point inside a superellipse inscribed in the image (k = 2 an
ellipse; larger k approaches the image rectangle). ``h`` depends on the state only through the
pixel coordinates, so a follower evaluates it from its own image; its gradient with respect to
the relative position ``r = rel_body`` follows by the chain rule through eq. (6).

With the relative kinematics ``r' = M(r) u + w`` (DESIGN.md), eq. (13) reads

    grad_r h . M(r) u  >=  -alpha(h) - grad_r h . w        (L_f h = 0, L_G h = grad_r h . M(r))

``continuous_row`` builds that row with ``alpha(h) = gamma h``. ``discrete_row`` builds the
discrete-time condition ``h(r_{k+1}) >= eps + (1 - gamma dt)(h(r_k) - eps)`` on the exact
one-step prediction, linearised in ``u`` around a point ``u0`` (see ``safety.filter``).
All functions are pure and broadcast over leading batch dimensions.
"""

from __future__ import annotations

import numpy as np

from visform_env.camera import Intrinsics, pixel_jacobian, project
from visform_env.dynamics import (
    predict_relative_jacobian,
    relative_rate_matrix,
    transition_matrix,
)

#: Reported barrier values are floored here: h -> -inf as the leader nears the camera plane, and
#: eq. (6) has no meaning behind it, where the reported value is the floor.
BARRIER_FLOOR = -100.0


def ipow(x: np.ndarray, k: int) -> np.ndarray:
    """``x ** k`` for an integer ``k >= 1`` by repeated squaring: numpy's integer power on
    float arrays goes through ``pow`` and is several times slower."""
    result = None
    base = x
    while True:
        if k & 1:
            result = base if result is None else result * base
        k >>= 1
        if not k:
            return result
        base = base * base


def validate_k(k: object) -> int:
    """k must be an even integer >= 2 (eq. 12 with odd k would not bound negative pixels)."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 2 or k % 2:
        raise ValueError(f"barrier k must be an even integer >= 2, got {k!r}")
    return int(k)


def barrier(pixel: np.ndarray, a: float, b: float, k: int) -> np.ndarray:
    """h of eq. (12) from centred pixel coordinates ``(..., 2)``."""
    return 1.0 - ipow(pixel[..., 0] / a, k) - ipow(pixel[..., 1] / b, k)


def barrier_grad_pixel(pixel: np.ndarray, a: float, b: float, k: int) -> np.ndarray:
    """``dh/d(m, n)``, shape ``(..., 2)``."""
    return np.stack(
        (-k / a * ipow(pixel[..., 0] / a, k - 1), -k / b * ipow(pixel[..., 1] / b, k - 1)), axis=-1
    )


def barrier_and_grad(
    rel_body: np.ndarray, intr: Intrinsics, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """``h(r)`` and ``grad_r h``, ``(...,)`` and ``(..., 2)``, for ``x_F > 0``."""
    pixel, _ = project(rel_body, intr)
    g_pix = barrier_grad_pixel(pixel, intr.a, intr.b, k)
    J = pixel_jacobian(rel_body, intr)
    grad = np.stack(
        (g_pix[..., 0] * J[..., 0, 0] + g_pix[..., 1] * J[..., 1, 0], g_pix[..., 0] * J[..., 0, 1]),
        axis=-1,
    )
    return barrier(pixel, intr.a, intr.b, k), grad


def true_barrier(rel_body: np.ndarray, intr: Intrinsics, k: int) -> np.ndarray:
    """The value of eq. (12) a perfect camera would give, floored at ``BARRIER_FLOOR``.

    Behind the camera (``x_F <= 0``) the projection does not exist and the floor is reported.
    """
    pixel, in_front = project(rel_body, intr)
    # |ratio| above 10 already means h < -100 for every k >= 2; clipping avoids overflow.
    rm = np.clip(pixel[..., 0] / intr.a, -10.0, 10.0)
    rn = np.clip(pixel[..., 1] / intr.b, -10.0, 10.0)
    h = 1.0 - ipow(rm, k) - ipow(rn, k)
    return np.where(in_front, np.maximum(h, BARRIER_FLOOR), BARRIER_FLOOR)


def continuous_row(
    rel_body: np.ndarray,
    vel_leader_body: np.ndarray,
    intr: Intrinsics,
    k: int,
    gamma: float,
    margin: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row ``A u >= b`` of eq. (13) with ``alpha(h) = gamma (h - margin)``; returns ``(A, b, h)``.

    ``A = L_G h = grad_r h . M(r)`` ``(..., 2)``; ``b = -gamma (h - margin) - dh/dt`` with
    ``dh/dt = grad_r h . w`` the leader's contribution.
    """
    h, grad = barrier_and_grad(rel_body, intr, k)
    M = relative_rate_matrix(rel_body)
    A = np.einsum("...i,...ij->...j", grad, M)
    dh_dt = np.sum(grad * vel_leader_body, axis=-1)
    return A, -gamma * (h - margin) - dh_dt, h


def discrete_target(h: np.ndarray, gamma: float, dt: float, margin: float) -> np.ndarray:
    """Lower bound on ``h(r_{k+1})``: ``eps + (1 - gamma dt)(h - eps)``, gamma dt capped at 1."""
    lam = max(0.0, 1.0 - gamma * dt)
    return margin + lam * (h - margin)


def discrete_row(
    rel_body: np.ndarray,
    vel_leader_body: np.ndarray,
    u0: np.ndarray,
    target: np.ndarray,
    intr: Intrinsics,
    k: int,
    dt: float,
    cov: np.ndarray | None = None,
    kappa: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete-time CBF row linearised at ``u0``; returns ``(A, b, h_pred)``.

    ``g(u) = h(predict_relative(r, w, u, dt)) - target >= 0`` is linearised as
    ``g(u0) + dg/du(u0) (u - u0) >= 0``, i.e. ``A u >= b`` with ``A = dg/du(u0)`` and
    ``b = A u0 - g(u0)``. ``h_pred`` is ``h`` at the prediction for ``u0``.

    With the covariance ``cov`` ``(..., 4, 4)`` of ``(r, w)`` the row is tightened by ``kappa``
    standard deviations of the predicted barrier, ``sqrt(grad h+ . Sigma_r+ . grad h+)``: a
    robust CBF against the follower's own estimation error.
    """
    r_next, J = predict_relative_jacobian(rel_body, vel_leader_body, u0, dt)
    h_pred, grad = barrier_and_grad(r_next, intr, k)
    A = np.einsum("...i,...ij->...j", grad, J)
    b = np.sum(A * u0, axis=-1) - (h_pred - target)
    if cov is not None and kappa > 0:
        F = transition_matrix(u0, dt)[..., :2, :]
        sigma_r = F @ cov @ np.swapaxes(F, -1, -2)
        var_h = np.einsum("...i,...ij,...j->...", grad, sigma_r, grad)
        b = b + kappa * np.sqrt(np.maximum(var_h, 0.0))
    return A, b, h_pred
