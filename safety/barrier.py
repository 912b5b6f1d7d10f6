"""The rows of the CBF-QP, eq. (13), on the pixel-space visibility barrier of eq. (12).

The barrier itself, ``h = 1 - (m / a)^k - (n / b)^k``, is a property of the image and lives in
``visform_env.image`` (the env reports it as ground truth); it is re-exported here. ``h``
depends on the state only through the pixel coordinates, so a follower evaluates it from its
own image; its gradient with respect to the relative position ``r = rel_body`` follows by the
chain rule through eq. (6).

With the relative kinematics ``r' = M(r) u + w`` (docs/design.md), eq. (13) reads

    grad_r h . M(r) u  >=  -alpha(h) - grad_r h . w        (L_f h = 0, L_G h = grad_r h . M(r))

``continuous_row`` builds that row with ``alpha(h) = gamma (h - margin)``. ``discrete_row``
builds the discrete-time condition ``h(r_{k+1}) >= eps + (1 - gamma dt)(h(r_k) - eps)`` on the
exact one-step prediction, linearised in ``u`` around a point ``u0`` (see ``safety.filter``).

Each relation is one scalar function compiled with numba (``*_point``); the array functions
apply it over any leading batch dimensions.
"""

from __future__ import annotations

import math

import numpy as np

from visform_env.camera import Intrinsics, pixel_jacobian_point, project_point
from visform_env.dynamics import flat_batch, predict_jacobian_terms, predict_terms, step_terms
from visform_env.image import (  # noqa: F401  (re-exported: the barrier's users import it here)
    BARRIER_FLOOR,
    barrier,
    barrier_point,
    describe_barrier,
    ipow,
    true_barrier,
    true_barrier_point,
    validate_k,
)
from visform_env.jit import njit

# --------------------------------------------------------------------------- scalar relations


@njit
def barrier_grad_pixel_point(m: float, n: float, a: float, b: float, k: int):
    """``dh/d(m, n)``."""
    return -k / a * ipow(m / a, k - 1), -k / b * ipow(n / b, k - 1)


@njit
def barrier_grad_point(
    x: float, y: float, a_m: float, a_n: float, hf: float, a: float, b: float, k: int
):
    """``(h, dh/dx, dh/dy)`` at ``r = (x, y)`` in F_i: eq. (12) through eq. (6). Behind the
    camera plane neither exists: ``(BARRIER_FLOOR, 0, 0)``."""
    m, n, in_front = project_point(x, y, a_m, a_n, hf)
    if not in_front:
        return BARRIER_FLOOR, 0.0, 0.0
    gm, gn = barrier_grad_pixel_point(m, n, a, b, k)
    dm_dx, dm_dy, dn_dx = pixel_jacobian_point(x, y, a_m, a_n, hf)
    return barrier_point(m, n, a, b, k), gm * dm_dx + gn * dn_dx, gm * dm_dy


@njit
def continuous_row_point(x, y, wx, wy, a_m, a_n, hf, a, b, k, gamma, margin):
    """eq. (13) with ``alpha(h) = gamma (h - margin)``: ``(A0, A1, b, h)`` of ``A u >= b``.

    ``A = L_G h = grad_r h . M(r)``, ``M = [[-1, y], [0, -x]]``; ``b = -alpha(h) - dh/dt`` with
    ``dh/dt = grad_r h . w``, the leader's contribution.
    """
    h, gx, gy = barrier_grad_point(x, y, a_m, a_n, hf, a, b, k)
    return -gx, gx * y - gy * x, -gamma * (h - margin) - (gx * wx + gy * wy), h


@njit
def discrete_target_point(h: float, gamma: float, dt: float, margin: float) -> float:
    """Lower bound on ``h(r_{k+1})``: ``max(0, eps + (1 - gamma dt)(h - eps))``, gamma dt capped
    at 1. From ``h >= 0`` the discrete condition alone keeps ``h(r_{k+1}) >= 0``; from a leader
    already outside (``h < -eps gamma dt / (1 - gamma dt)``: a relaxed step before, a leader
    reacquired beyond the border) it would let ``h`` stay negative on a step the QP solves,
    which the shield's promise (h >= 0 after every feasible step with a row, ``safety.filter``)
    forbids: the bound is then 0, and a step that cannot reach it is RELAXED (issue 17)."""
    lam = max(0.0, 1.0 - gamma * dt)
    return max(0.0, margin + lam * (h - margin))


@njit(inline="always")
def discrete_row_terms(x, y, wx, wy, v0, w0, target, a_m, a_n, hf, a, b, k, dt, P,
                       follower_leader_var, robust, T):  # fmt: skip
    """``discrete_row_point`` with the step's ``step_terms(v0, w0, dt)`` ``T`` precomputed and a
    bound ``sqrt(follower_leader_var)`` on an unpredictable displacement of the leader
    (``barrier_tightening``)."""
    nx, ny, j00, j01, j10, j11 = predict_jacobian_terms(x, y, wx, wy, dt, T)
    h, gx, gy = barrier_grad_point(nx, ny, a_m, a_n, hf, a, b, k)
    A0, A1 = gx * j00 + gy * j10, gx * j01 + gy * j11
    rhs = A0 * v0 + A1 * w0 - (h - target)
    if robust > 0.0 or follower_leader_var > 0.0:
        rhs += barrier_tightening(
            gx, gy, T.cos_phi, T.sin_phi, dt, P, robust, follower_leader_var
        )
    return A0, A1, rhs, h


@njit
def discrete_row_point(x, y, wx, wy, v0, w0, target, a_m, a_n, hf, a, b, k, dt, P, robust):
    """Discrete-time CBF row linearised at ``u0 = (v0, w0)``: ``(A0, A1, b, h_pred)``.

    ``g(u) = h(predict(r, w, u)) - target >= 0`` is linearised as ``g(u0) + dg/du (u - u0) >= 0``,
    i.e. ``A u >= b``, ``A = dg/du(u0)``, ``b = A u0 - g(u0)``; ``h_pred`` is ``h`` predicted for
    ``u0``. With the covariance ``P`` (4x4) of ``(r, w)`` and ``robust > 0`` the row is tightened
    by ``robust`` standard deviations of the predicted barrier, ``sqrt(g_h . Sigma_r+ . g_h)``:
    a robust CBF against the follower's own estimation error.
    """
    return discrete_row_terms(x, y, wx, wy, v0, w0, target, a_m, a_n, hf, a, b, k, dt, P, 0.0,
                              robust, step_terms(v0, w0, dt))  # fmt: skip


@njit(inline="always")
def barrier_tightening(gx, gy, c, s, dt, P, robust, follower_leader_var) -> float:
    """How much the discrete condition is tightened: ``sqrt(robust^2 g.Sigma_r+.g + V |g'|^2)``
    with ``V = follower_leader_var``.

    ``Sigma_r+ = F[:2] P F[:2]^T`` is the covariance of the predicted position from the
    covariance ``P`` (4x4) of ``(r, w)`` (``visform_env.dynamics.fill_transition``; ``c, s`` are
    the cosine and sine of the turn), ``g`` the barrier's gradient at the prediction and ``g'``
    that gradient in the frame before the turn. The first term is ``robust`` standard deviations
    of the predicted barrier (a robust CBF against the follower's own estimation error); the
    second, ``sqrt(V) |g'|``, bounds to first order what a displacement of the leader by up to
    ``sqrt(V)`` that no camera predicts can do to it (the shield's ``follower_leader_accel``:
    ``V = (1.5 a dt^2)^2``). With ``robust > 0`` it is ``robust`` standard deviations for the
    covariance ``P + (V / robust^2) diag(1, 1, 0, 0)``."""
    e, f = gx * c - gy * s, gx * s + gy * c  # g . F[:2] = (e, f, e dt, f dt)
    fx = (e, f, e * dt, f * dt)
    var = 0.0
    for i in range(4):
        for j in range(4):
            var += fx[i] * P[i, j] * fx[j]
    return math.sqrt(max(robust * robust * var + follower_leader_var * (e * e + f * f), 0.0))


@njit(inline="always")
def discrete_condition_terms(x, y, wx, wy, target, a_m, a_n, hf, a, b, k, dt, P,
                             follower_leader_var, robust, T):  # fmt: skip
    """The exact discrete-time condition for the step ``T`` (``step_terms``), not linearised:
    ``(h(r+) - target - robust sigma, h(r+))``."""
    nx, ny = predict_terms(x, y, wx, wy, dt, T)
    h, gx, gy = barrier_grad_point(nx, ny, a_m, a_n, hf, a, b, k)
    g = h - target
    if robust > 0.0 or follower_leader_var > 0.0:
        g -= barrier_tightening(
            gx, gy, T.cos_phi, T.sin_phi, dt, P, robust, follower_leader_var
        )
    return g, h


# --------------------------------------------------------------------------- array functions


@njit
def _grad_pixel_many(p, a, b, k, out):
    for i in range(p.shape[0]):
        out[i, 0], out[i, 1] = barrier_grad_pixel_point(p[i, 0], p[i, 1], a, b, k)


@njit
def _barrier_grad_many(r, cam, k, h, g):
    a_m, a_n, hf, a, b = cam.a_m, cam.a_n, cam.feature_height, cam.a, cam.b
    for i in range(r.shape[0]):
        h[i], g[i, 0], g[i, 1] = barrier_grad_point(r[i, 0], r[i, 1], a_m, a_n, hf, a, b, k)


@njit
def _continuous_many(r, w, cam, k, gamma, margin, A, rhs, h):
    a_m, a_n, hf, a, b = cam.a_m, cam.a_n, cam.feature_height, cam.a, cam.b
    for i in range(r.shape[0]):
        A[i, 0], A[i, 1], rhs[i], h[i] = continuous_row_point(
            r[i, 0], r[i, 1], w[i, 0], w[i, 1], a_m, a_n, hf, a, b, k, gamma, margin
        )


@njit
def _discrete_many(r, w, u0, tgt, cam, k, dt, P, robust, A, rhs, h):
    a_m, a_n, hf, a, b = cam.a_m, cam.a_n, cam.feature_height, cam.a, cam.b
    for i in range(r.shape[0]):
        A[i, 0], A[i, 1], rhs[i], h[i] = discrete_row_point(
            r[i, 0],
            r[i, 1],
            w[i, 0],
            w[i, 1],
            u0[i, 0],
            u0[i, 1],
            tgt[i],
            a_m,
            a_n,
            hf,
            a,
            b,
            k,
            dt,
            P[i],
            robust,
        )


def barrier_grad_pixel(pixel: np.ndarray, a: float, b: float, k: int) -> np.ndarray:
    """``dh/d(m, n)``, shape ``(..., 2)``."""
    (p,), lead = flat_batch(pixel, last=((2,),))
    out = np.empty_like(p)
    _grad_pixel_many(p, float(a), float(b), validate_k(k), out)
    return out.reshape(lead + (2,))


def barrier_and_grad(
    rel_body: np.ndarray, intr: Intrinsics, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """``h(r)`` and ``grad_r h``, ``(...,)`` and ``(..., 2)``, for ``x_F > 0``."""
    (r,), lead = flat_batch(rel_body, last=((2,),))
    h, g = np.empty(r.shape[0]), np.empty_like(r)
    _barrier_grad_many(r, intr.params, validate_k(k), h, g)
    return h.reshape(lead), g.reshape(lead + (2,))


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
    (r, w), lead = flat_batch(rel_body, vel_leader_body, last=((2,), (2,)))
    A, rhs, h = np.empty_like(r), np.empty(r.shape[0]), np.empty(r.shape[0])
    _continuous_many(r, w, intr.params, validate_k(k), float(gamma), float(margin), A, rhs, h)
    return A.reshape(lead + (2,)), rhs.reshape(lead), h.reshape(lead)


def discrete_target(h: np.ndarray, gamma: float, dt: float, margin: float) -> np.ndarray:
    """``discrete_target_point`` over arrays: ``max(0, eps + (1 - gamma dt)(h - eps))``."""
    lam = max(0.0, 1.0 - gamma * dt)
    return np.maximum(0.0, margin + lam * (np.asarray(h, dtype=np.float64) - margin))


def discrete_row(
    rel_body: np.ndarray,
    vel_leader_body: np.ndarray,
    u0: np.ndarray,
    target: np.ndarray,
    intr: Intrinsics,
    k: int,
    dt: float,
    cov: np.ndarray | None = None,
    robust: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete-time CBF row linearised at ``u0``; returns ``(A, b, h_pred)``.

    ``g(u) = h(predict_relative(r, w, u, dt)) - target >= 0`` is linearised as
    ``g(u0) + dg/du(u0) (u - u0) >= 0``, i.e. ``A u >= b`` with ``A = dg/du(u0)`` and
    ``b = A u0 - g(u0)``. ``h_pred`` is ``h`` at the prediction for ``u0``.

    With the covariance ``cov`` ``(..., 4, 4)`` of ``(r, w)`` the row is tightened by ``robust``
    standard deviations of the predicted barrier: a robust CBF against estimation error.
    """
    if cov is None:
        cov, robust = np.zeros((4, 4)), 0.0
    (r, w, u, tgt, P), lead = flat_batch(
        rel_body, vel_leader_body, u0, target, cov, last=((2,), (2,), (2,), (), (4, 4))
    )
    A, rhs, h = np.empty_like(r), np.empty(r.shape[0]), np.empty(r.shape[0])
    _discrete_many(
        r, w, u, tgt, intr.params, validate_k(k), float(dt), P, float(robust), A, rhs, h
    )
    return A.reshape(lead + (2,)), rhs.reshape(lead), h.reshape(lead)
