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


@lru_cache(maxsize=32)
def _waypoint_table(waypoints: tuple, loop: bool) -> tuple[np.ndarray, np.ndarray]:
    """The path's corners (closed when ``loop``) and the arc length at each, built once per
    path rather than at every step (read-only: the cache shares them)."""
    pts = np.asarray(waypoints, dtype=np.float64)
    if loop:
        pts = np.vstack((pts, pts[:1]))
    cum = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))))
    pts.setflags(write=False)
    cum.setflags(write=False)
    return pts, cum


@njit
def _waypoints(t, pts, cum, speed, loop, pos, heading, vel):
    """Straight segments between ``pts`` at constant speed; ``cum`` the arc length at each."""
    nseg = pts.shape[0] - 1
    total = cum[nseg]
    for i in range(t.shape[0]):
        arc = speed * t[i]
        moving = True
        if loop:
            arc = arc % total
        elif arc >= total:
            arc, moving = total, False
        k = 0
        while k < nseg - 1 and cum[k + 1] <= arc:
            k += 1
        dx, dy = pts[k + 1, 0] - pts[k, 0], pts[k + 1, 1] - pts[k, 1]
        length = math.sqrt(dx * dx + dy * dy)
        ux, uy = dx / length, dy / length
        pos[i, 0] = pts[k, 0] + (arc - cum[k]) * ux
        pos[i, 1] = pts[k, 1] + (arc - cum[k]) * uy
        vel[i, 0], vel[i, 1] = (speed * ux, speed * uy) if moving else (0.0, 0.0)
        heading[i] = wrap(math.atan2(uy, ux))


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
        pts, cum = _waypoint_table(cfg.waypoints, cfg.loop)
        _waypoints(tf, pts, cum, cfg.speed, cfg.loop, pos, heading, vel)
    else:  # stationary
        pos[:] = cfg.start
        heading[:] = wrap(math.radians(cfg.heading_deg))
        vel[:] = 0.0
    return pos.reshape(shape + (2,)), heading.reshape(shape), vel.reshape(shape + (2,))
