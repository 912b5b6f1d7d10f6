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
robot enters range already inside its barrier. With ``collision.sensing = "ground_truth"`` (the
ideal-sensor ablation) the rows read the true positions of the robots in range and the
scripted leader's true velocity.

**From a range sensor** (``collision.sensing = "range"``, ``visform_env.range_sensor``). The
follower knows only its scans and its own motion (odometry: its own pose change between
scans, exactly, as the tracker also assumes). It keeps each robot's last measured centre
``m_j`` (in the frame its odometry carries, ``RangeTracks``), so ``d_hat = p_i - m_j`` stands for
``d = p_i - p_j`` up to

    ||d - d_hat|| <= eps_ij = eps(r_hat) + age_j dt V_j + l_j,                           (C4)

``eps(r_hat)`` the sensor's bound S1 at the measured range, ``age_j`` steps since the scan
that measured it and ``V_j`` robot ``j``'s speed bound (``contract.leader_speed`` for the scripted
leader, ``max(v_max, -v_min)`` for a follower: how far its centre moved since), and ``l_j``
because a range sensor sees ``j``'s centre, not its heading, so not the point C1 ahead of it.
C3 must then hold for every ``d`` within ``eps`` of ``d_hat``. Each term of it bounded over that
disc, with ``S_i = sqrt(v_max^2 + l^2 omega_max^2)`` the largest speed of ``p_i``:

- ``d . Dp_i / dt >= d_hat . Dp_i / dt - eps S_i`` (Cauchy-Schwarz);
- ``h(d) >= h_lo = max(||d_hat|| - eps, 0)^2 - rho^2`` (the triangle inequality), and h enters C3
  with a negative weight, so ``h_lo`` is the worst case;
- ``||d|| <= ||d_hat|| + eps``;
- the scripted leader's ``sup d . w``: its velocity ``w`` is not read from the simulator. When
  the follower tracks it (a slot of its own holds the scripted leader, with a velocity
  estimate), the tracker gives ``w_hat`` (``visform.safety.estimation.LeaderTracker``: the
  shield's tracker, as its ``[estimator]`` configures it, run on the same observations) with
  ``||w - w_hat|| <= eps_w = k sigma_w + leader_accel dt (1/2 + age + delay)``
  (``k = collision.leader_velocity_sigmas``, ``sigma_w`` the square root of the largest
  eigenvalue of the tracker's velocity covariance; the lag is the two-frame difference's,
  ``docs/contract.md``): ``d . w <= d_hat . w_hat + eps ||w_hat|| + (||d_hat|| + eps) eps_w``.
  Whatever the tracker says, ``||w|| <= V_leader`` (the contract) gives
  ``d . w <= (||d_hat|| + eps) V_leader``; the row takes the smaller of the two (the worst case
  alone when the leader is not tracked).

So the row from a range sensor is C3 at ``d_hat`` with ``h_lo`` for ``h`` and

    b = -gamma h_lo s / 2 + (||d_hat|| + eps)(e_i + Dj) / dt + W + eps S_i,               (C5)

``W`` the leader's bound above (0 for a follower). The sensor's error is the margin: ``h_lo >= 0``
is ``||d_hat|| >= rho + eps``, the barrier's radius grown by C4, and the last term is what the
unknown part of ``d`` can take off the follower's own closing speed. With ``eps = 0`` C5 is C3
(the ground-truth rows, bit for bit). The guarantee of C3 holds on the true ``h`` whenever every
measurement was within its stated bound (by construction of the sensor), the tracker's
velocity error within ``eps_w`` (an assumption at ``k`` sigmas: ``docs/contract.md``) and every
robot in range detected within ``collision.max_missed + 1`` scans (a robot missed longer is
forgotten; the sensing-range check gives that many scans of closing speed,
``visform_env.config_bodies.check_bodies``).

**Another follower** (``collision.neighbours``). ``"reciprocal"`` (the default): it runs the same
shield and takes its half (``s = 1/2``). If its QP relaxed (or it is not shielded) the pair's
guarantee is void for that step: the two QPs are solved at once, so the follower cannot know,
and it does not assume the worst. ``"worst_case"``: every other follower is taken as moving its
point C1 anywhere within its largest speed ``S_j`` (``s = 1``, ``W = (||d_hat|| + eps) S_j``):
robust to a relaxed or unshielded neighbour, at the price of rows a follower's sideways
authority ``l omega_max`` often cannot meet (more relaxed steps).

``collision_rows`` evaluates C1 to C3 for every follower of B copies, ``sensed_rows`` C4 and
C5; the nearest ``MAX_ROWS`` robots in range give rows when more are. ``CollisionRows`` is the
shields' ``extra_rows`` callable of a scenario with ``[collision]`` on
(``visform.safety.shield``).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
from typing import Any

import numpy as np

from visform.safety.estimation import Track
from visform.safety.filter import MAX_EXTRA_ROWS
from visform_env.batched import BatchedFormationEnv
from visform_env.config import ScenarioConfig
from visform_env.range_sensor import RangeSensor, scan, to_world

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
    is_leader = order == leader
    w = np.asarray(leader_vel, dtype=np.float64)[:, None, None, :]
    ahead = np.where(is_leader, d[..., 0] * w[..., 0] + d[..., 1] * w[..., 1], 0.0)
    return pair_rows(
        d, th, order, active, followers, radius, lookahead, margin=margin, cbf_rate=cbf_rate,
        dt=dt, turn_error=turn_error, leader=leader, leader_step=leader_step, ahead=ahead,
    )  # fmt: skip


def pair_rows(
    d: np.ndarray,
    th: np.ndarray,
    order: np.ndarray,
    active: np.ndarray,
    followers: np.ndarray,
    radius: np.ndarray,
    lookahead: np.ndarray,
    *,
    margin: float,
    cbf_rate: float,
    dt: float,
    turn_error: np.ndarray,
    leader: int,
    leader_step: float,
    ahead: np.ndarray,
    eps: np.ndarray | float = 0.0,
    point_speed: np.ndarray | float = 0.0,
    shared: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """C3 (``eps = 0``) or C5 for offsets ``d`` ``(B, F, K, 2)`` (true or estimated ``p_i - p_j``)
    to the robots ``order`` ``(B, F, K)`` of followers with headings ``th`` ``(B, F)``;
    ``ahead`` the bound on the other robot's ``d . w`` (W), ``eps`` C4, ``point_speed`` ``S_i``
    ``(F,)``, ``shared`` where the other robot takes half (default: every follower but the
    scripted leader). Returns ``(A, b, active, h)`` (the estimate ``h_lo`` with ``eps``)."""
    rho = (radius[followers, None] + lookahead[followers, None] + margin
           + (radius + lookahead)[order])  # fmt: skip
    norm = np.hypot(d[..., 0], d[..., 1])
    h = np.maximum(norm - eps, 0.0) ** 2 - rho**2
    c, s = np.cos(th)[..., None], np.sin(th)[..., None]
    A = np.stack((d[..., 0] * c + d[..., 1] * s,
                  lookahead[followers, None] * (-d[..., 0] * s + d[..., 1] * c)), -1)  # fmt: skip
    is_leader = order == leader
    share = np.where(is_leader if shared is None else ~shared, 1.0, 0.5)
    other = np.where(is_leader, leader_step, 0.0)
    b = (-cbf_rate * h * share / 2.0 + (norm + eps) * (turn_error[followers, None] + other) / dt
         + ahead + eps * point_speed)  # fmt: skip
    A = np.where(active[..., None], A, 0.0)
    b = np.where(active, b, 0.0)
    return A, b, active, np.where(active, h, 0.0)


def leader_bound(d_hat: np.ndarray, eps: np.ndarray, w_hat: np.ndarray, eps_w: np.ndarray,
                 known: np.ndarray, speed: float) -> np.ndarray:  # fmt: skip
    """``W`` of C5: the bound on ``d . w`` over ``||d - d_hat|| <= eps`` for a robot moving at
    most at ``speed`` and, where ``known``, within ``eps_w`` of the velocity ``w_hat`` (world
    frame, ``(..., 2)``); the smaller of the two bounds where both hold."""
    norm = np.hypot(d_hat[..., 0], d_hat[..., 1])
    worst = (norm + eps) * speed
    est = (d_hat[..., 0] * w_hat[..., 0] + d_hat[..., 1] * w_hat[..., 1]
           + eps * np.hypot(w_hat[..., 0], w_hat[..., 1]) + (norm + eps) * eps_w)  # fmt: skip
    return np.where(known, np.minimum(worst, est), worst)


class RangeTracks:
    """What each follower holds of the others from its range scans, for B copies: the last
    measured centre of every robot (world frame: the follower's odometry carries it), the
    sensor's bound S1 at that scan, and the steps since it (inf: never measured, or missed on
    more than ``max_missed`` scans in a row and forgotten). ``update`` scans when the copy's
    step count is a multiple of the period; a copy at step 0 (a reset) starts afresh, and its
    first scan has no dropout (every robot in range seen: one already close at the start has
    no earlier scan to hold, and the sensing-range check covers only robots entering range)."""

    def __init__(self, sensor: RangeSensor, followers: np.ndarray, max_missed: int,
                 seed: int = 0):  # fmt: skip
        self.sensor, self.followers, self.max_missed = sensor, followers, max_missed
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.centre: np.ndarray | None = None  # (B, F, R, 2)
        self.eps = self.age = self.missed = None  # (B, F, R)

    def update(self, poses: np.ndarray, steps: np.ndarray, entropy: bytes = b"") -> None:
        """Fold in this step's scan (of the copies due to scan) at ``poses`` ``(B, R, 3)``;
        ``entropy`` seeds the scans' noise, with ``seed``, when every copy starts afresh."""
        B, R = poses.shape[:2]
        F = len(self.followers)
        fresh = np.asarray(steps) == 0
        if self.centre is None or self.centre.shape[0] != B:
            self.centre = np.zeros((B, F, R, 2))
            self.eps, self.age = np.zeros((B, F, R)), np.full((B, F, R), np.inf)
            self.missed = np.zeros((B, F, R), dtype=np.int64)
            fresh = np.ones(B, dtype=bool)
        if fresh.all():  # a whole reset: the scans' noise starts again, from the episode's start
            digest = hashlib.blake2b(entropy, digest_size=16).digest()
            self.rng = np.random.default_rng([self.seed, *np.frombuffer(digest, np.uint32)])
        self.age[fresh], self.missed[fresh] = np.inf, 0
        self.age += 1.0
        due = np.asarray(steps) % self.sensor.period == 0
        if not due.any():
            return
        r, beta, seen = scan(poses, self.followers, self.sensor, self.rng)
        if fresh.any() and self.sensor.dropout > 0.0:
            # an episode's first scan sees every robot in range: a robot already close at the
            # start has no history to hold (the robots may scan as long as they like before
            # they move), and the sensing-range check only covers robots entering range later
            r0, b0, s0 = scan(poses, self.followers, dataclasses.replace(self.sensor, dropout=0.0),
                              self.rng)  # fmt: skip
            at = fresh[:, None, None]
            r, beta, seen = np.where(at, r0, r), np.where(at, b0, beta), np.where(at, s0, seen)
        seen &= due[:, None, None]
        self.centre = np.where(seen[..., None], to_world(poses, self.followers, r, beta),
                               self.centre)  # fmt: skip
        self.eps = np.where(seen, self.sensor.error_bound(r), self.eps)
        self.age[seen] = 0.0
        missed = due[:, None, None] & ~seen
        self.missed = np.where(seen, 0, self.missed + missed)
        self.age[self.missed > self.max_missed] = np.inf


class CollisionRows:
    """A scenario's collision rows as the shields take them: ``rows(env)`` reads the robots'
    poses from the step's start state of the unwrapped env (its ``sim_state``) and returns
    ``(A, b, active)`` for the filter, shaped ``(F, K, ...)`` for the PettingZoo env (one copy)
    and ``(B, F, K, ...)`` for the batched one. With ``collision.sensing = "range"`` the rows
    read only the follower's own pose (odometry), its range scans (``RangeTracks``) and its
    tracker's estimate of the scripted leader (C4, C5): the shield's own tracker, read through
    ``SafetyFilter.track_estimates`` once the shield has attached its filter (``attach``; the
    rows are asked for inside the filter's call, after the frame entered its tracks). They keep
    the scans across steps (one scan a state, however many calls), so one instance serves one
    env; ``get_state``/``set_state`` (in the shields' snapshot) carry them, so a restored shield
    continues bit for bit."""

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
        self.sensing, self.config = c.sensing, config
        if c.sensing == "range":
            self._range_setup(config, v_max)

    def _range_setup(self, config: ScenarioConfig, v_max: float) -> None:
        c, robot, f = config.collision, config.robot, config.formation_graph
        self.tracks = RangeTracks(c.sensor(self.dt), self.followers, c.max_missed)
        self.source: Any = None  # the shield's filter (``attach``): its leader tracks
        contract = config.resolved_contract
        self.leader_speed = contract.leader_speed
        # V_j of C4: how fast each robot's centre may move
        self.centre_speed = np.full(len(f.names), v_max)
        self.centre_speed[self.leader] = self.leader_speed
        self.point_speed = np.hypot(v_max, self.lookahead * robot.omega_max)  # S_i
        # the slot (0, 1) of each follower that holds the scripted leader, -1 if none
        slots, mask = np.asarray(f.slot_leaders), np.asarray(f.slot_mask)
        hit = (slots == self.leader) & mask
        self.leader_slot = np.where(hit.any(1), hit.argmax(1), -1)
        self.vel_sigmas = c.leader_velocity_sigmas
        self.lag = contract.leader_accel * self.dt
        self.delay = config.noise.delay_frames
        self.worst_case = c.neighbours == "worst_case"
        self._scanned: bytes | None = None  # the state the last scan was of (``__call__``)

    def attach(self, source: Any) -> None:
        """Read the scripted leader's velocity from ``source.track_estimates()`` (the shield's
        ``SafetyFilter``; ``BarrierSet.attach``) instead of keeping a tracker of its own."""
        self.source = source

    def get_state(self) -> dict | None:
        """The range scans held (a copy), or None with ground-truth sensing (no state)."""
        if self.sensing != "range":
            return None
        return copy.deepcopy({"tracks": self.tracks.__dict__, "scanned": self._scanned})

    def set_state(self, state: dict) -> None:
        state = copy.deepcopy(state)
        self.tracks.__dict__.update(state["tracks"])
        self._scanned = state["scanned"]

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

    def sensed_rows(self, poses: np.ndarray, track: Track, new_scan: bool = True,
                    steps: np.ndarray | None = None, entropy: bytes = b"",
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """C4, C5 for B copies from the range scans of ``poses`` ``(B, R, 3)`` (the follower's
        own row is all it reads of the truth: odometry) and the shield's leader tracks ``track``
        (batch ``(B, F)``); ``new_scan``: fold in this step's scan first (``RangeTracks.update``, at
        the copies' step counts ``steps`` ``(B,)``; ``entropy`` seeds its noise at a reset).
        Returns ``(A, b, active, h_lo)`` shaped as ``collision_rows``'."""
        poses = np.asarray(poses, dtype=np.float64)
        K = min(poses.shape[1] - 1, MAX_ROWS)
        if new_scan:
            self.tracks.update(poses, steps, entropy)
        w_hat, eps_w, known = self.leader_velocity(track, poses)
        t = self.tracks
        p = reference_points(poses, self.lookahead)[:, self.followers]  # own point: odometry
        d = p[:, :, None, :] - t.centre  # (B, F, R, 2), to the measured centres
        held = np.isfinite(t.age)
        eps = t.eps + t.age * self.dt * self.centre_speed + self.lookahead  # C4
        eps = np.where(held, eps, 0.0)
        norm = np.hypot(d[..., 0], d[..., 1])
        key = np.where(held, norm - eps, np.inf)
        order = np.argsort(key, axis=-1, kind="stable")[..., :K]
        active = np.take_along_axis(held, order, -1)
        d = np.take_along_axis(d, order[..., None], -2)
        eps = np.take_along_axis(eps, order, -1)
        is_leader = order == self.leader
        speed = self.point_speed[order]  # worst case: the point C1 of robot j moves at S_j
        ahead = np.where(
            is_leader,
            leader_bound(d, eps, w_hat[:, :, None, :], eps_w[:, :, None], known[:, :, None],
                         self.leader_speed),
            (np.hypot(d[..., 0], d[..., 1]) + eps) * speed if self.worst_case else 0.0,
        )  # fmt: skip
        return pair_rows(
            d, poses[:, self.followers, 2], order, active, self.followers, self.radius,
            self.lookahead, margin=self.margin, cbf_rate=self.cbf_rate, dt=self.dt,
            turn_error=self.turn_error, leader=self.leader, leader_step=self.leader_step,
            ahead=ahead, eps=eps, point_speed=self.point_speed[self.followers, None],
            shared=None if not self.worst_case else np.zeros(order.shape, dtype=bool),
        )  # fmt: skip

    def leader_velocity(
        self, track: Track, poses: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tracker's estimate (``track``, batch ``(B, F)``) of the scripted leader's world
        velocity for every follower that tracks it ``(B, F, 2)``, its error bound ``eps_w``
        ``(B, F)`` and where it holds."""
        F = len(self.followers)
        slot = np.maximum(self.leader_slot, 0)
        f = np.arange(F)
        vel = track.vel_body[:, f, slot]  # (B, F, 2), in F_i now
        cov = track.cov[:, f, slot, 2:, 2:]  # (B, F, 2, 2)
        sigma = np.sqrt(np.maximum(np.linalg.eigvalsh(cov)[..., -1], 0.0))
        age = track.age[:, f, slot]
        known = ((self.leader_slot >= 0) & track.vel_valid[:, f, slot] & track.tracked[:, f, slot]
                 & np.isfinite(age))  # fmt: skip
        eps_w = self.vel_sigmas * sigma + self.lag * (0.5 + np.where(known, age, 0.0)
                                                      + self.delay)  # fmt: skip
        th = poses[:, self.followers, 2]  # the body frame turned to the world's (odometry)
        c, s = np.cos(th), np.sin(th)
        w = np.stack((c * vel[..., 0] - s * vel[..., 1], s * vel[..., 0] + c * vel[..., 1]), -1)
        return w, eps_w, known

    def __call__(self, env: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        state = env.sim_state
        single = not isinstance(env, BatchedFormationEnv)  # one copy: returned without its axis
        if self.sensing == "range":
            if self.source is None:
                raise RuntimeError(
                    "collision.sensing = 'range': the rows read the scripted leader's velocity "
                    "from the shield's tracker; build them through a shield (SafetyShield, "
                    "BatchedSafetyShield) or call attach(filter) first"
                )
            key = state.steps.tobytes() + state.poses.tobytes()
            new_scan = key != self._scanned  # one scan a state, however many calls
            self._scanned = key
            # the scans' noise follows the episode's seed through its start (poses, frame)
            entropy = state.poses.tobytes() + state.pixel_hist.tobytes()
            A, b, active, _ = self.sensed_rows(state.poses, self.source.track_estimates(),
                                               new_scan, state.steps, entropy)  # fmt: skip
        else:
            A, b, active = self.rows(state.poses, state.vel_world[:, self.leader])
        return (A[0], b[0], active[0]) if single else (A, b, active)
