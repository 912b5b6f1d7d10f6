"""Collision rows: a barrier on the distance between robots, linear in each follower's input.

The unicycle's input ``u = (v, omega)`` does not move its position sideways, so a barrier on the
distance between two robots' centres has relative degree two in ``omega``. As the barrier
certificates of the multi-robot literature do, each follower ``i`` is represented by a point a
distance ``l`` (``collision.lookahead``) ahead of its axle,

    p_i = x_i + l (cos th_i, sin th_i),     dp_i/dt = R(th_i) diag(1, l) u_i,          (C1)

whose velocity the input sets fully. The scripted leader keeps its centre (``l = 0``: its
motion is bounded, not controlled). A disc of radius ``r_i + l_i`` about ``p_i`` holds body
``i``, so with ``rho_ij = r_i + r_j + l_i + l_j + margin`` and ``d = p_i - p_j``

    h_ij = ||d||^2 - rho_ij^2 >= 0                                                  (C2)

keeps the two bodies at least ``margin`` apart. Over one step of length ``dt`` the exact
change is ``h_{k+1} - h_k = 2 d . Dd + ||Dd||^2 >= 2 d . Dd`` (``Dd`` the change of ``d``), so the
discrete-time condition ``h_{k+1} >= (1 - gamma dt) h_k`` (``gamma = shield.cbf_rate``) holds
when ``2 d . Dd >= -gamma dt h_k``. With the input held over the step, the point moves by
``dt R(th_i) diag(1, l) u_i`` up to the turn of its velocity over the step,

    || Dp_i - dt R(th_i) diag(1, l) u_i || <= e_i,
    e_i = omega_max dt^2 / 2 * sqrt(v_max^2 + l^2 omega_max^2)

(the velocity of C1 has norm at most the root and turns at ``|omega| <= omega_max``). What
robot ``j`` does over the step is not known to ``i``:

- another follower runs the same filter, so the two share the condition (reciprocal split):
  each takes half, ``2 d . Dp_i >= -gamma dt h / 2``, and their sum is the condition;
- the scripted leader, whose velocity ``w`` now the range sensor gives (two successive
  positions), moves its centre by ``w dt`` up to ``Dj = leader_accel dt^2 / 2``
  (``[contract]``), which ``i`` takes on whole:
  ``2 d . Dp_i >= -gamma dt h + 2 dt d . w + 2 ||d|| Dj``.

Dividing by ``2 dt`` gives one row per robot in range, linear in ``u_i``:

    a . u_i >= b,   a = (d . e(th_i), l d . e_perp(th_i)),
    b = -gamma h s / 2 + ||d|| (e_i + Dj) / dt + d . w,                                      (C3)

with ``s = 1/2``, ``w = 0``, ``Dj = 0`` for a follower and ``s = 1`` for the leader.

``e(th) = (cos th, sin th)``, ``e_perp(th) = (-sin th, cos th)``. The guarantee: from
``h_ij >= 0`` at the start, a step on which both followers' QPs met their rows (the leader
within its contract) leaves ``h_ij >= (1 - gamma dt) h_ij >= 0`` (``gamma dt <= 1``). A QP that had
to soften its rows (``RELAXED``) voids it for that step, though it softens these rows last: the
filter weighs them ``EXTRA_ROW_SCALE^2`` times the leaders' view-keeping rows, so collisions are
prevented before view-keeping when both cannot hold (``visform.safety.filter``). So does a robot
beyond the ``sensing_range``: rows cover robots whose centres are within it, which the scenario
checks is more than a step's worth of closing speed beyond ``rho`` (``visform_env.config``), so no
robot enters range already inside its barrier. Positions come from a range sensor
(``collision.sensing = "ground_truth"``: the true positions of the robots in range).

``collision_rows`` evaluates C1 to C3 for every follower of B copies; the nearest
``MAX_ROWS`` robots in range give rows when more are. ``CollisionRows`` is the shields'
``extra_rows`` callable of a scenario with ``[collision]`` on (``visform.safety.shield``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from visform.safety.filter import MAX_EXTRA_ROWS
from visform_env.config import ScenarioConfig

#: Rows per follower at most: the filter's budget of extra rows.
MAX_ROWS = MAX_EXTRA_ROWS


def reference_points(poses: np.ndarray, lookahead: np.ndarray) -> np.ndarray:
    """C1: ``x + l (cos th, sin th)`` for poses ``(..., R, 3)`` and offsets ``(R,)``."""
    poses = np.asarray(poses, dtype=np.float64)
    th = poses[..., 2]
    return poses[..., :2] + lookahead[..., :, None] * np.stack((np.cos(th), np.sin(th)), -1)


def step_turn_error(v_max: float, omega_max: float, lookahead: float, dt: float) -> float:
    """``e_i`` of the module docstring: how far the point C1 can end up from its first-order
    prediction after a step with the input held."""
    return 0.5 * omega_max * dt * dt * math.hypot(v_max, lookahead * omega_max)


def collision_rows(
    poses: np.ndarray,
    followers: np.ndarray,
    radius: np.ndarray,
    lookahead: np.ndarray,
    *,
    margin: float,
    sensing_range: float,
    cbf_rate: float,
    dt: float,
    turn_error: np.ndarray,
    leader: int,
    leader_vel: np.ndarray,
    leader_step: float,
    max_rows: int = MAX_ROWS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """C3 for every follower of B copies, as ``a . u >= b`` on its physical input ``(v, omega)``.

    ``poses`` ``(B, R, 3)``; ``followers`` ``(F,)`` robot indices; ``radius``, ``lookahead``
    ``(R,)`` (the leader's offset 0); ``turn_error`` ``(R,)`` the ``e_i`` of each robot
    (``step_turn_error``); ``leader_vel`` ``(B, 2)`` the leader's world velocity now and
    ``leader_step`` how far it may end up from ``leader_vel dt`` after a step (m).
    Returns ``(A (B, F, K, 2), b (B, F, K), active (B, F, K), h (B, F, K))`` with
    ``K = min(R - 1, max_rows)``: a row per robot whose centre is within ``sensing_range``,
    nearest first; inactive rows are zeros.
    """
    poses = np.asarray(poses, dtype=np.float64)
    B, R = poses.shape[:2]
    followers = np.asarray(followers, dtype=np.intp)
    F, K = len(followers), min(R - 1, max_rows)
    p = reference_points(poses, lookahead)  # (B, R, 2)
    th = poses[:, followers, 2]  # (B, F)
    d = p[:, followers, None, :] - p[:, None, :, :]  # (B, F, R, 2)
    centre = poses[:, followers, None, :2] - poses[:, None, :, :2]
    dist_c = np.hypot(centre[..., 0], centre[..., 1])  # (B, F, R)
    in_range = dist_c <= sensing_range
    in_range[:, np.arange(F), followers] = False  # not oneself
    # the K nearest in range (all of them unless there are more than max_rows)
    key = np.where(in_range, dist_c, np.inf)
    order = np.argsort(key, axis=-1, kind="stable")[..., :K]  # (B, F, K)
    active = np.take_along_axis(in_range, order, -1)
    d = np.take_along_axis(d, order[..., None], -2)  # (B, F, K, 2)
    rho = (radius[followers, None] + lookahead[followers, None] + margin
           + (radius + lookahead)[order])  # fmt: skip
    norm = np.hypot(d[..., 0], d[..., 1])
    h = norm**2 - rho**2
    c, s = np.cos(th)[..., None], np.sin(th)[..., None]
    A = np.stack((d[..., 0] * c + d[..., 1] * s,
                  lookahead[followers, None] * (-d[..., 0] * s + d[..., 1] * c)), -1)  # fmt: skip
    is_leader = order == leader
    share = np.where(is_leader, 1.0, 0.5)
    other = np.where(is_leader, leader_step, 0.0)
    w = np.asarray(leader_vel, dtype=np.float64)[:, None, None, :]
    ahead = np.where(is_leader, d[..., 0] * w[..., 0] + d[..., 1] * w[..., 1], 0.0)
    b = -cbf_rate * h * share / 2.0 + norm * (turn_error[followers, None] + other) / dt + ahead
    A = np.where(active[..., None], A, 0.0)
    b = np.where(active, b, 0.0)
    return A, b, active, np.where(active, h, 0.0)


class CollisionRows:
    """A scenario's collision rows as the shields take them: ``rows(env)`` reads the robots'
    poses from the step's start state of the unwrapped env (its ``sim_state``) and returns
    ``(A, b, active)`` for the filter, shaped ``(F, K, ...)`` for the PettingZoo env (one copy)
    and ``(B, F, K, ...)`` for the batched one."""

    def __init__(self, config: ScenarioConfig):
        c, robot, f = config.collision, config.robot, config.formation_graph
        names = tuple(f.names)
        self.leader = f.leader
        self.followers = np.asarray(f.followers, dtype=np.intp)
        self.radius, _ = config.bodies.arrays(names)
        self.lookahead = np.full(len(names), c.lookahead)
        self.lookahead[self.leader] = 0.0  # the scripted leader keeps its centre
        self.dt = config.drive().dt
        v_max = max(robot.v_max, -robot.v_min)
        self.turn_error = np.array([step_turn_error(v_max, robot.omega_max, ahead, self.dt)
                                    for ahead in self.lookahead])  # fmt: skip
        self.turn_error[self.leader] = 0.0
        self.leader_step = 0.5 * config.resolved_contract.leader_accel * self.dt**2
        self.margin, self.sensing_range = c.margin, c.sensing_range
        self.cbf_rate = config.shield.cbf_rate

    def rows(self, poses: np.ndarray,
             leader_vel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """C3 for poses ``(B, R, 3)`` and the leader's velocity ``(B, 2)``: ``(A (B, F, K, 2),
        b (B, F, K), active (B, F, K))``."""
        A, b, active, _ = collision_rows(
            poses, self.followers, self.radius, self.lookahead, margin=self.margin,
            sensing_range=self.sensing_range, cbf_rate=self.cbf_rate, dt=self.dt,
            turn_error=self.turn_error, leader=self.leader, leader_vel=leader_vel,
            leader_step=self.leader_step,
        )  # fmt: skip
        return A, b, active

    def __call__(self, env: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        state = env.sim_state
        single = hasattr(env, "state_")  # FormationEnv: one copy, returned without its axis
        A, b, active = self.rows(state.poses, state.vel_world[:, self.leader])
        return (A[0], b[0], active[0]) if single else (A, b, active)


def with_collision_rows(config: ScenarioConfig, extra_rows: Any = None) -> Any:
    """The shields' ``extra_rows`` for ``config``: its ``CollisionRows`` when ``[collision]`` is
    on, followed by the caller's own ``extra_rows`` (if any), else the caller's alone."""
    if not config.collision.enabled:
        return extra_rows
    rows = CollisionRows(config)
    if extra_rows is None:
        return rows

    def both(env: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        (A, b, act), theirs = rows(env), extra_rows(env)
        if theirs is None:
            return A, b, act
        return (np.concatenate((A, np.asarray(theirs[0], float)), axis=-2),
                np.concatenate((b, np.asarray(theirs[1], float)), axis=-1),
                np.concatenate((act, np.asarray(theirs[2], bool)), axis=-1))  # fmt: skip

    return both
