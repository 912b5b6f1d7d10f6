"""Scripted, deterministic leader motion.

Each trajectory is a pure function of time: ``leader_state(cfg, t)`` returns the leader's world
position ``(..., 2)``, heading ``(...,)`` and world velocity ``(..., 2)`` for an array of times,
so every copy of a batched environment can sit at its own time. The leader is a unicycle moving
along the path; its followers treat it as holonomic (eq. 2).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from visform_env.config import LeaderConfig


def _circle(cfg: LeaderConfig, t: np.ndarray):
    sign = -1.0 if cfg.clockwise else 1.0
    ang = math.radians(cfg.start_angle_deg) + sign * cfg.speed / cfg.radius * t
    c, s = np.cos(ang), np.sin(ang)
    pos = np.stack((cfg.center[0] + cfg.radius * c, cfg.center[1] + cfg.radius * s), axis=-1)
    vel = sign * cfg.speed * np.stack((-s, c), axis=-1)
    return pos, ang + sign * math.pi / 2, vel


def _line(cfg: LeaderConfig, t: np.ndarray):
    hd = math.radians(cfg.heading_deg)
    direction = np.array([math.cos(hd), math.sin(hd)])
    pos = np.asarray(cfg.start) + cfg.speed * t[..., None] * direction
    vel = np.broadcast_to(cfg.speed * direction, pos.shape).copy()
    return pos, np.full(t.shape, hd), vel


@lru_cache(maxsize=32)
def _eight_rate(size: float, speed: float) -> float:
    """Parameter rate that gives the figure-eight the mean speed ``speed``."""
    p = np.linspace(0.0, 2 * math.pi, 4001)
    x, y = size * np.sin(p), 0.5 * size * np.sin(2 * p)
    perimeter = float(np.sum(np.hypot(np.diff(x), np.diff(y))))
    return 2 * math.pi * speed / perimeter


def _figure_eight(cfg: LeaderConfig, t: np.ndarray):
    """Lissajous figure-eight ``(A sin wt, A/2 sin 2wt)`` rotated by ``heading_deg``."""
    w = _eight_rate(cfg.size, cfg.speed)
    p = w * t
    A = cfg.size
    x, y = A * np.sin(p), 0.5 * A * np.sin(2 * p)
    vx, vy = A * w * np.cos(p), A * w * np.cos(2 * p)
    hd = math.radians(cfg.heading_deg)
    c, s = math.cos(hd), math.sin(hd)
    pos = np.stack((cfg.start[0] + c * x - s * y, cfg.start[1] + s * x + c * y), axis=-1)
    vel = np.stack((c * vx - s * vy, s * vx + c * vy), axis=-1)
    heading = np.arctan2(vel[..., 1], vel[..., 0])
    return pos, heading, vel


def _waypoints(cfg: LeaderConfig, t: np.ndarray):
    """Straight segments between ``waypoints`` at constant speed; loops back if ``loop``."""
    pts = np.asarray(cfg.waypoints, dtype=float)
    if cfg.loop:
        pts = np.vstack((pts, pts[:1]))
    seg = np.diff(pts, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate(([0.0], np.cumsum(length)))
    total = cum[-1]
    s = cfg.speed * t
    moving = np.ones(t.shape, bool)
    if cfg.loop:
        s = np.mod(s, total)
    else:
        moving = s < total
        s = np.minimum(s, total)
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    direction = seg[i] / length[i][..., None]
    pos = pts[i] + (s - cum[i])[..., None] * direction
    vel = np.where(moving[..., None], cfg.speed * direction, 0.0)
    return pos, np.arctan2(direction[..., 1], direction[..., 0]), vel


def _stationary(cfg: LeaderConfig, t: np.ndarray):
    pos = np.broadcast_to(np.asarray(cfg.start, dtype=float), t.shape + (2,)).copy()
    return pos, np.full(t.shape, math.radians(cfg.heading_deg)), np.zeros(t.shape + (2,))


_KINDS = {
    "circle": _circle,
    "line": _line,
    "figure_eight": _figure_eight,
    "waypoints": _waypoints,
    "stationary": _stationary,
}


def leader_state(cfg: LeaderConfig, t: np.ndarray | float) -> tuple[np.ndarray, ...]:
    """World position ``(..., 2)``, heading ``(...,)`` and velocity ``(..., 2)`` at times ``t``."""
    t = np.asarray(t, dtype=float)
    pos, heading, vel = _KINDS[cfg.trajectory](cfg, t)
    return pos, (heading + math.pi) % (2 * math.pi) - math.pi, vel
