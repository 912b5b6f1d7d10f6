"""Unicycle kinematics, eq. (1), integrated exactly, and the relative kinematics in F_i.

For constant ``u = (v, omega)`` over ``dt`` the unicycle moves on a circular arc. With
``phi = omega dt`` its displacement, expressed in the body frame at the start of the step, is

    dx = v dt sin(phi) / phi,   dy = v dt (1 - cos(phi)) / phi,   dtheta = phi,

which is smooth at ``phi = 0`` (a straight line). Writing it through ``np.sinc`` keeps it exact and
free of cancellation for small ``phi``.

A leader treated as holonomic (eq. 2) with constant world velocity, seen from follower ``i``,
moves in F_i as ``d rel_body/dt = M(r) u + w`` (DESIGN.md). Over one step the exact map is
``r+ = R(-phi) (r + w dt - dp(u))`` with ``w`` in the frame at the start of the step; the
inverse of the same map estimates ``w`` from two frames and the follower's odometry (Sec. 3.2).

All functions are pure and broadcast over leading batch dimensions.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Wrap to [-pi, pi)."""
    w = (theta + np.pi) % (2 * np.pi) - np.pi
    # rounding can land exactly on +pi just below -pi; fold it back
    return np.where(w >= np.pi, w - 2 * np.pi, w)


def _sinc(phi: np.ndarray) -> np.ndarray:
    """sin(phi)/phi, exact at 0."""
    return np.sinc(phi / np.pi)


def _cosc(phi: np.ndarray) -> np.ndarray:
    """(1 - cos(phi))/phi = sin(phi/2) sinc(phi/2), without cancellation near 0."""
    half = 0.5 * phi
    return np.sin(half) * _sinc(half)


def unicycle_displacement(u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact displacement over ``dt`` for constant ``u = (v, omega)``, eq. (1).

    Returns ``(dp_body, dtheta)``: ``(..., 2)`` in the body frame at the start of the step, and
    ``(...,)``.
    """
    v, omega = u[..., 0], u[..., 1]
    phi = omega * dt
    s = v * dt
    return np.stack((s * _sinc(phi), s * _cosc(phi)), axis=-1), phi


def unicycle_step(pose: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """Pose after ``dt`` with constant ``u``, exact integration of eq. (1), heading wrapped."""
    dp_body, dtheta = unicycle_displacement(u, dt)
    theta = pose[..., 2]
    c, s = np.cos(theta), np.sin(theta)
    dx, dy = dp_body[..., 0], dp_body[..., 1]
    return np.stack(
        (
            pose[..., 0] + c * dx - s * dy,
            pose[..., 1] + s * dx + c * dy,
            wrap_angle(theta + dtheta),
        ),
        axis=-1,
    )


def relative_rate_matrix(rel_body: np.ndarray) -> np.ndarray:
    """``M(r)`` in ``d rel_body/dt = M(r) u + w``: ``[[-1, y], [0, -x]]``, ``(..., 2, 2)``."""
    x, y = rel_body[..., 0], rel_body[..., 1]
    M = np.zeros(rel_body.shape[:-1] + (2, 2))
    M[..., 0, 0] = -1.0
    M[..., 0, 1] = y
    M[..., 1, 1] = -x
    return M


def predict_relative(
    rel_body: np.ndarray, vel_leader_body: np.ndarray, u: np.ndarray, dt: float
) -> np.ndarray:
    """Leader position in F_i after one step: ``r+ = R(-phi) (r + w dt - dp(u))``.

    ``vel_leader_body`` is the leader's world velocity expressed in the current F_i; the leader is
    assumed to hold it over the step (eq. 2), the follower applies ``u`` exactly (eq. 1).
    """
    dp_body, phi = unicycle_displacement(u, dt)
    q = rel_body + vel_leader_body * dt - dp_body
    c, s = np.cos(phi), np.sin(phi)
    return np.stack((c * q[..., 0] + s * q[..., 1], -s * q[..., 0] + c * q[..., 1]), axis=-1)


def predict_relative_jacobian(
    rel_body: np.ndarray, vel_leader_body: np.ndarray, u: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """``predict_relative`` and its Jacobian in ``u``, ``(..., 2)`` and ``(..., 2, 2)``.

    ``J[..., :, 0] = d r+/dv``, ``J[..., :, 1] = d r+/domega``.
    """
    v, omega = u[..., 0], u[..., 1]
    phi = omega * dt
    sinc, cosc = _sinc(phi), _cosc(phi)
    dp = np.stack((v * dt * sinc, v * dt * cosc), axis=-1)
    # d sinc/dphi and d cosc/dphi: series near 0, where the closed forms cancel.
    small = np.abs(phi) < 1e-3
    p = np.where(small, 1.0, phi)
    phi2 = phi * phi
    dsinc = np.where(small, -phi / 3 + phi * phi2 / 30, (np.cos(p) - sinc) / p)
    dcosc = np.where(small, 0.5 - phi2 / 8 + phi2 * phi2 / 144, (np.sin(p) - cosc) / p)
    q = rel_body + vel_leader_body * dt - dp
    c, s = np.cos(phi), np.sin(phi)
    qx, qy = q[..., 0], q[..., 1]
    r_next = np.stack((c * qx + s * qy, -s * qx + c * qy), axis=-1)
    # dq/dv = -dt (sinc, cosc); dq/domega = -v dt^2 (dsinc, dcosc)
    dqv_x, dqv_y = -dt * sinc, -dt * cosc
    dqw_x, dqw_y = -v * dt * dt * dsinc, -v * dt * dt * dcosc
    J = np.empty(rel_body.shape[:-1] + (2, 2))
    J[..., 0, 0] = c * dqv_x + s * dqv_y
    J[..., 1, 0] = -s * dqv_x + c * dqv_y
    # d/domega of R(-phi) q: dt * (-s qx + c qy, -c qx - s qy) = dt * (r_next_y, -r_next_x)
    J[..., 0, 1] = c * dqw_x + s * dqw_y + dt * r_next[..., 1]
    J[..., 1, 1] = -s * dqw_x + c * dqw_y - dt * r_next[..., 0]
    return r_next, J


def leader_velocity_body(
    rel_prev: np.ndarray, rel_now: np.ndarray, u_prev: np.ndarray, dt: float
) -> np.ndarray:
    """Leader's world velocity in the current F_i from two frames and odometry (Sec. 3.2).

    The exact inverse of ``predict_relative``: the follower's own motion ``u_prev`` over the
    last step is removed, so a stationary leader gives zero whatever the follower did.
    """
    dp_body, phi = unicycle_displacement(u_prev, dt)
    c, s = np.cos(phi), np.sin(phi)
    x, y = rel_now[..., 0], rel_now[..., 1]
    # leader displacement over the step, in the previous frame
    disp = np.stack((c * x - s * y, s * x + c * y), axis=-1) + dp_body - rel_prev
    dx, dy = disp[..., 0], disp[..., 1]
    return np.stack((c * dx + s * dy, -s * dx + c * dy), axis=-1) / dt


def transition_matrix(u: np.ndarray, dt: float) -> np.ndarray:
    """Linear map of ``(rel_body, vel_body)`` over one step with input ``u`` (``(..., 4, 4)``):
    ``r+ = R(-phi)(r + w dt) - R(-phi) dp(u)``, ``w+ = R(-phi) w`` (``predict_relative``)."""
    phi = u[..., 1] * dt
    c, s = np.cos(phi), np.sin(phi)
    F = np.zeros(phi.shape + (4, 4))
    for off in (0, 2):
        F[..., off, off] = F[..., off + 1, off + 1] = c
        F[..., off, off + 1] = s
        F[..., off + 1, off] = -s
    F[..., :2, 2:] = F[..., :2, :2] * dt
    return F
