"""Scripted, deterministic leader motion.

Each trajectory is a pure function of time: ``leader_state(cfg, t)`` returns the leader's world
position ``(..., 2)``, heading ``(...,)`` and world velocity ``(..., 2)`` for an array of times,
so every copy of a batched environment can sit at its own time. The leader is a unicycle moving
along the path; its followers treat it as holonomic (eq. 2). Each kind is one compiled loop.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from visform_env.dynamics import wrap
from visform_env.jit import njit

if TYPE_CHECKING:  # the schema imports this module to place the leader: no import back
    from visform_env.config import LeaderConfig


@njit
def _circle(t, cx, cy, radius, speed, start, sign, pos, heading, vel):
    for i in range(t.shape[0]):
        ang = start + sign * speed / radius * t[i]
        c, s = math.cos(ang), math.sin(ang)
        pos[i, 0], pos[i, 1] = cx + radius * c, cy + radius * s
        vel[i, 0], vel[i, 1] = -sign * speed * s, sign * speed * c
        heading[i] = wrap(ang + sign * math.pi / 2)


@njit
def _line(t, x0, y0, hd, speed, pos, heading, vel):
    c, s = math.cos(hd), math.sin(hd)
    for i in range(t.shape[0]):
        pos[i, 0], pos[i, 1] = x0 + speed * t[i] * c, y0 + speed * t[i] * s
        vel[i, 0], vel[i, 1] = speed * c, speed * s
        heading[i] = wrap(hd)


@lru_cache(maxsize=32)
def _eight_rate(size: float, speed: float) -> float:
    """Parameter rate that gives the figure-eight the mean speed ``speed``."""
    p = np.linspace(0.0, 2 * math.pi, 4001)
    x, y = size * np.sin(p), 0.5 * size * np.sin(2 * p)
    perimeter = float(np.sum(np.hypot(np.diff(x), np.diff(y))))
    return 2 * math.pi * speed / perimeter


@njit
def _figure_eight(t, x0, y0, hd, size, rate, pos, heading, vel):
    """Lissajous figure-eight ``(A sin wt, A/2 sin 2wt)`` rotated by ``hd``."""
    c, s = math.cos(hd), math.sin(hd)
    for i in range(t.shape[0]):
        p = rate * t[i]
        x, y = size * math.sin(p), 0.5 * size * math.sin(2 * p)
        vx, vy = size * rate * math.cos(p), size * rate * math.cos(2 * p)
        pos[i, 0], pos[i, 1] = x0 + c * x - s * y, y0 + s * x + c * y
        vel[i, 0], vel[i, 1] = c * vx - s * vy, s * vx + c * vy
        heading[i] = wrap(math.atan2(vel[i, 1], vel[i, 0]))


#: Piece kinds of a waypoint path: a straight stretch, an arc (a rounded corner).
_LINE, _ARC = 0, 1


@lru_cache(maxsize=32)
def waypoint_pieces(waypoints: tuple, loop: bool, radius: float) -> np.ndarray:
    """The waypoint path as pieces ``(kind, arc length at start, length, x0, y0, heading0,
    curvature)``, one row each: straight stretches between corners rounded by arcs of
    ``radius`` (speed / turn rate), tangent to both stretches. A loop starts where the
    rounding of its first corner ends. Built once per path (read-only: the cache shares it).
    Raises ``ValueError`` naming ``leader.turn_rate`` when a stretch is too short for its
    corners' arcs."""
    pts = np.asarray(waypoints, dtype=np.float64)
    if loop:
        pts = np.vstack((pts, pts[:1]))
    d = np.diff(pts, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    head = np.arctan2(d[:, 1], d[:, 0])
    nseg = len(length)
    # corner c sits between segment c - 1 and segment c (with wrap-around on a loop)
    corners = range(nseg) if loop else range(1, nseg)
    turn, cut = np.zeros(nseg), np.zeros(nseg)  # turn angle and tangent distance per corner
    for c in corners:
        phi = float(wrap(head[c] - head[c - 1]))
        if radius > 0.0 and abs(phi) > math.pi - 1e-9:
            raise ValueError(f"leader.waypoints: a U-turn at {pts[c].tolist()} cannot be rounded")
        turn[c], cut[c] = phi, radius * math.tan(0.5 * abs(phi))
    rows = []
    for k in range(nseg):
        start_cut = cut[k]
        end_cut = cut[(k + 1) % nseg] if (loop or k + 1 < nseg) else 0.0
        straight = length[k] - start_cut - end_cut
        if straight < -1e-12:
            raise ValueError(
                f"leader.turn_rate: expected a rate whose corner arcs (radius speed / turn_rate "
                f"= {radius:.3g} m) fit the waypoint stretch {pts[k].tolist()} -> "
                f"{pts[k + 1].tolist()}, got too slow a rate"
            )
        u = np.array([math.cos(head[k]), math.sin(head[k])])
        p0 = pts[k] + start_cut * u
        rows.append((_LINE, 0.0, max(straight, 0.0), *p0, head[k], 0.0))
        c = (k + 1) % nseg
        if (loop or k + 1 < nseg) and turn[c] != 0.0 and radius > 0.0:
            rows.append((_ARC, 0.0, radius * abs(turn[c]), *(p0 + max(straight, 0.0) * u),
                         head[k], math.copysign(1.0 / radius, turn[c])))  # fmt: skip
    table = np.array(rows, dtype=np.float64)
    table[1:, 1] = np.cumsum(table[:-1, 2])
    table.setflags(write=False)
    return table


@njit
def _piece_point(table, k, sigma):
    """Position and heading ``sigma`` into piece ``k``."""
    x0, y0, h0, kappa = table[k, 3], table[k, 4], table[k, 5], table[k, 6]
    if table[k, 0] == _ARC:
        h = h0 + kappa * sigma
        dx, dy = (math.sin(h) - math.sin(h0)) / kappa, -(math.cos(h) - math.cos(h0)) / kappa
        return x0 + dx, y0 + dy, h
    return x0 + sigma * math.cos(h0), y0 + sigma * math.sin(h0), h0


@njit
def _waypoints(t, table, speed, brake, loop, pos, heading, vel):
    """Along the pieces at constant speed; without ``loop`` braking at ``brake`` (m/s^2; inf:
    at once) to a stop at the end."""
    npc = table.shape[0]
    total = table[npc - 1, 1] + table[npc - 1, 2]
    sharp = not math.isfinite(brake)
    # where braking starts, in time
    t_brake = (total - (0.0 if sharp else 0.5 * speed * speed / brake)) / max(speed, 1e-300)
    for i in range(t.shape[0]):
        arc, v = speed * t[i], speed
        if loop:
            arc = arc % total
        elif t[i] >= t_brake and sharp:
            arc, v = total, 0.0
        elif t[i] >= t_brake:
            tau = min(t[i] - t_brake, speed / brake)
            v = speed - brake * tau
            arc = min(speed * t_brake + speed * tau - 0.5 * brake * tau * tau, total)
        k = 0
        while k < npc - 1 and table[k + 1, 1] <= arc:
            k += 1
        x, y, h = _piece_point(table, k, arc - table[k, 1])
        pos[i, 0], pos[i, 1] = x, y
        vel[i, 0], vel[i, 1] = v * math.cos(h), v * math.sin(h)
        heading[i] = wrap(h)


def trajectory_bounds(cfg: LeaderConfig) -> tuple[float, float, float]:
    """The leader's largest speed (m/s), acceleration (m/s^2, centripetal included) and heading
    rate (rad/s) along its whole path: what ``[contract]`` must cover."""
    v = cfg.speed
    kind = cfg.trajectory
    if kind == "circle":
        return v, v * v / cfg.radius, v / cfg.radius
    if kind in ("line", "stationary"):
        return (v if kind == "line" else 0.0), 0.0, 0.0
    if kind == "waypoints":
        if v == 0.0:
            return 0.0, 0.0, 0.0
        # sharp corners (turn_rate inf) turn in no time: an unbounded acceleration
        return v, v * cfg.turn_rate, cfg.turn_rate
    # figure-eight (A sin p, A/2 sin 2p), p = rate t: sampled densely over one period
    rate = _eight_rate(cfg.size, v)
    p = np.linspace(0.0, 2 * math.pi, 20001)
    a = cfg.size
    dx, dy = a * rate * np.cos(p), a * rate * np.cos(2 * p)
    ddx, ddy = -a * rate**2 * np.sin(p), -2 * a * rate**2 * np.sin(2 * p)
    speed = np.hypot(dx, dy)
    turn = np.abs(dx * ddy - dy * ddx) / np.maximum(speed, 1e-12) ** 2
    return float(speed.max()), float(np.hypot(ddx, ddy).max()), float(turn.max())


def leader_state(cfg: LeaderConfig, t: np.ndarray | float) -> tuple[np.ndarray, ...]:
    """World position ``(..., 2)``, heading ``(...,)`` and velocity ``(..., 2)`` at times ``t``."""
    t = np.asarray(t, dtype=np.float64)
    shape = t.shape
    tf = np.ascontiguousarray(t.reshape(-1))
    n = tf.shape[0]
    pos, heading, vel = np.empty((n, 2)), np.empty(n), np.empty((n, 2))
    kind = cfg.trajectory
    if kind == "circle":
        _circle(tf, *cfg.center, cfg.radius, cfg.speed, math.radians(cfg.start_angle_deg),
                -1.0 if cfg.clockwise else 1.0, pos, heading, vel)  # fmt: skip
    elif kind == "line":
        _line(tf, *cfg.start, math.radians(cfg.heading_deg), cfg.speed, pos, heading, vel)
    elif kind == "figure_eight":
        rate = _eight_rate(cfg.size, cfg.speed)
        _figure_eight(tf, *cfg.start, math.radians(cfg.heading_deg), cfg.size, rate, pos,
                      heading, vel)  # fmt: skip
    elif kind == "waypoints":
        table = waypoint_pieces(cfg.waypoints, cfg.loop, cfg.speed / cfg.turn_rate)
        brake = cfg.speed * cfg.turn_rate
        _waypoints(tf, table, cfg.speed, brake, cfg.loop, pos, heading, vel)
    else:  # stationary
        pos[:] = cfg.start
        heading[:] = wrap(math.radians(cfg.heading_deg))
        vel[:] = 0.0
    return pos.reshape(shape + (2,)), heading.reshape(shape), vel.reshape(shape + (2,))
