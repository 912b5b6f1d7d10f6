"""Line of sight: a barrier keeping each leader's line of sight clear of every other robot's body.

The geometry is ``visform_env.occlusion``'s. Follower ``i``'s camera sits at its position ``c``
(height ``z_c = bodies.camera_height``), the feature point of its leader ``j`` at ``f``
(height ``z_f = z_c + camera.feature_height``); robot ``k`` (neither ``i`` nor ``j``) is an
upright cylinder of radius ``r_k`` and height ``H_k`` at ``q``. The sight line ``P(s) = c +
s (f - c)`` is below the body's top for ``s < s_H = clip((H_k - z_c) / (z_f - z_c), 0, 1)``,
so body ``k`` hides the feature exactly when its disc meets the segment ``[c, e]``, ``e = c +
s_H (f - c)`` (the part of the sight line low enough to pass through it; ``s_H = 0``: a body
no taller than the camera hides nothing, ``s_H = 1``: the planar test). With the closest point
of that segment to ``q``,

    sigma = clip((q - c) . (e - c) / |e - c|^2, 0, 1),   d = q - c - sigma (e - c),
    h_ijk = |d| - (r_k + margin),                                                      (L1)

``h_ijk >= 0`` keeps body ``k`` at least ``margin`` off the sight line: not occluding (the
occlusion test counts a tangent line as clear). ``|d|`` is a signed-distance barrier in the
sense of arXiv 2411.01321 (distance to a convex set, Lipschitz, not differentiable where the
closest point switches between the segment's inside and its ends); its derivative, by
Danskin's theorem (the minimiser ``sigma`` is unique when ``e != c``), is with ``n = d / |d|``

    d|d|/dt = n . (dq/dt - (1 - sigma) dc/dt - sigma de/dt),                           (L2)
    de/dt = (1 - s_H) dc/dt + s_H df/dt,   dc/dt = v_i (cos th_i, sin th_i)

for the unicycle ``i`` (its camera is its position: ``omega_i`` does not move it), and likewise
for ``j`` and ``k`` when they are followers. L2 is linear in each party's ``v``; the filter is
discrete, so the rows come from a one-step bound instead (L3), which needs no smoothness.

One step (length ``dt``, inputs held). The closest point ``P* = c + sigma (e - c)`` of the
segment makes ``n . (q - P) >= |d|`` for every point ``P`` of the segment (the projection onto
a convex set: ``(q - P*) . (P - P*) <= 0``). After the step every point of the new segment is
``P' = (1 - s) c' + s e'``, so ``|q' - P'| >= n . (q' - P')`` and

    h' >= |d| + min_s n . (Dq - (1 - s) Dc - s De) - rho
        = h + n . Dq - max(n . Dc, n . De)          (D: the change over the step, rho = r_k + m)

(linear in ``s``: its extremes are the ends). So ``h' >= (1 - gamma dt) h`` holds when both

    n . (Dc - Dq) <= gamma dt h,     n . (De - Dq) <= gamma dt h                         (L3)

hold (near end and far end). Each is ``sum_p alpha_p n . Dx_p <= gamma dt h`` over the three
robots ``p`` in {i, j, k} with ``(alpha_i, alpha_j, alpha_k) = (1, 0, -1)`` (near end) and
``(1 - s_H, s_H, -1)`` (far end). A follower ``p`` with input ``(v, omega)`` held over the step
moves along an arc, ``Dx_p = v dt e(th_p) + eps_p`` with ``|eps_p| <= |v| omega_max dt^2 / 2``
(the arc against its tangent: ``|int_0^dt v (e(th + omega t) - e(th)) dt| <= |v| |omega|
dt^2 / 2``), so ``alpha_p n . Dx_p / dt <= alpha_p (n . e(th_p)) v + |alpha_p| kappa |v|`` with
``kappa = omega_max dt / 2``. A robot whose motion is *known* moves by ``Dx_p = w_p dt +
eps_p`` with ``w_p`` its world velocity now (``sim_state.vel_world``) and ``|eps_p| <= D_p``
(who, below); its part moves to the right-hand side,

    beta = gamma h - sum_known (alpha_p n . w_p + |alpha_p| D_p / dt),

and the followers among the three (``N`` of them with ``alpha_p != 0``) share the rest
equally, as the reciprocal collision rows share theirs (arXiv 2406.12802 composes its pairwise
line-of-sight certificates the same way, over the robots that can act): each follower ``p``
of the triple keeps ``alpha_p (n . e) v + |alpha_p| kappa |v| <= beta / N``, convex in ``v``
and, as ``|v| = max(v, -v)``, exactly the two rows, linear in its input,

    a_p . u_p >= -beta / N,   a_p = (-(alpha_p n . e(th_p) +- |alpha_p| kappa), 0).          (L4)

Standing still meets them whenever ``beta >= 0`` (no forced motion on the safe side).

Who acts. The scripted leader is known in any role, ``D = leader_accel dt^2 / 2``
(``[contract]``). A follower that is the triple's target leads the camera, so the shield holds
it in its rate box (``shield.follower_leader_accel = a_f > 0``; ``visform.safety.filter``):
the second difference of its position is at most ``a_f dt^2``, i.e. its step ends within
``D = a_f dt^2`` of its last step's ``w dt``, and it is known too. The camera and a follower
occluder act. Why not share with the target as well: in a first version every follower of the
triple took a share, and on dense10 (the paper's method, seeds 0, 1) a target whose follower's
sight line grazed a body froze (its share pinned ``v`` to 0 at ``h = 0``), with every robot
behind it: formation error 2.1 m RMS against 0.62 m without the barrier. With ``a_f = 0`` (the
rate box off) the target acts on its share.

The guarantee (one step): from any ``h``, a step on which every follower of the triple met its
rows (the leader within its contract) ends with ``h' >= (1 - gamma dt) h``, so ``h >= 0``
stays (``gamma dt <= 1``). A follower whose QP relaxed voids it for that step, as for the
collision rows. Triples with ``h >= activation`` give no rows: a step changes ``h`` by at most
the three robots' displacements, which the config check keeps below ``activation``, so no
triple enters ``h < 0`` unseen. Positions come from the simulator's state (ground truth, as the
collision rows' ``sensing = "ground_truth"``).

A follower's rows act on ``v`` alone, so all of them (every triple it belongs to, as camera,
target or occluder) reduce exactly to an interval ``v_lo <= v <= v_hi``: two rows ``(1, 0) . u
>= v_lo`` and ``(-1, 0) . u >= -v_hi``, each active only when the actuator box does not imply it
(``line_of_sight_rows``). A row with ``a_p = 0`` and ``b_p > 0`` (the follower cannot help:
it faces across the sight line's normal) cannot be met by any input; it is left out and
counted (``unmet``), its triple's guarantee resting on the others.

Conflicts. A follower in several triples (the camera of one, the occluder of another) can be
asked for ``v_lo > v_hi``: no input meets all its rows. Handed to the filter, that QP relaxes,
softening every row of the follower, its visibility and collision rows too. Instead the side
whose nearest triple has the smaller ``h`` is kept and the other dropped (counted in
``unmet``; those triples' guarantee is void for the step), so the rest of the QP stays
feasible. Measured (scripts/line_of_sight_grid.py, the paper's method, seeds 0-2, 10 s, at
``gamma = shield.cbf_rate = 2``):
with the empty interval handed on, dense10 lost 46 leader-steps to occlusion and wedge10 8;
with the nearer side kept, 0 and 5.

Within the QP box. The shield's box for a follower that leads another is its rate box around
its last input (``SafetyFilter.input_box``, which the shield hands over through ``attach``), not
the actuator box. A bound of the interval that box cannot reach (``v_lo`` above its top or
``v_hi`` below its bottom) is cut to the box's edge, the nearest speed the follower may take,
and its triples counted in ``unmet`` (their promise void for the step). Handed on, the QP
relaxes, and a relaxed QP softens the follower's visibility rows before any extra row (the
filter's order), so line of sight gives way before visibility. Measured
(scripts/line_of_sight_grid.py, seeds 0-2, 20 s, every QP box the actuator box against the
rate box where it applies): the paper's method's relaxed QP steps on dense10 578 -> 250 and
its RMS formation error +0.1% -> -7.0% against the barrier off; on wedge10 640 -> 234 and
+11.5% -> +4.6%; leader-steps lost to occlusion unchanged but for ppo_single on dense10
(60 -> 87 against 1,042 off).

Softening order. Listed after ``visibility`` in ``[barriers] priority`` the rows yield to the
leaders' (``visform.safety.barriers.protocol``): where the QP cannot meet them with the
visibility and collision rows, the bound is kept as far as those allow (strictly,
``qp_kernel.qp_point_yielding``) instead of the QP relaxing. Measured (docs/barriers.md, "Three
ways out"): the paper's method's relaxed QP steps fall to or near the barrier-off level on
wedge10 and dense10 with no leader-step lost to occlusion, but its final formation error moves
from 1.15 to 0.880 m on wedge10 (0.513 off) and from 2.41 to 4.29 m on dense10 (1.61 off):
what costs the formation is braking in front of sight lines it must cross, not relaxation.

Opt-in: ``[barriers.line_of_sight] enabled`` (``LineOfSightConfig``; docs/barriers.md says
why it is not on wherever ``camera.occlusion`` is: on ``crossing`` the swap the task needs
passes through an occluded layout, and a one-step barrier without a planner holds it there;
the occlusions the paper's method drives through last 6-51 frames, longer than the tracker
coasts, so exempting the coastable ones would exempt almost none).
The property tests (tests/test_line_of_sight.py) check L2 against finite differences and L3's
one-step guarantee on random triples stepped with the exact unicycle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from visform.safety.barriers.protocol import BarrierSpec, Rows, register
from visform_env.checks import bounded, check
from visform_env.config import ConfigError, ScenarioConfig

#: Below this |a| (s) a row has no authority over v (L4's a_p = 0).
NO_AUTHORITY = 1e-9
#: Below this distance (m) a body's centre is on the sight line: no normal, no row.
ON_LINE = 1e-12


@dataclass(frozen=True)
class LineOfSightConfig:
    """``[barriers.line_of_sight]``:

    - ``enabled``: off unless set (opt-in). On the benchmark's seeds 0-2 it moves the paper's
      method's final formation error on ``crossing`` from 0.133 to 4.20 m (a deadlock: the
      swap the task needs passes a body through a sight line), on ``wedge10`` from 0.513 to
      1.15 m and on ``dense10`` from 1.65 to 2.41 m, where a leader left the image on 0.08%
      of the steps (relaxed QPs, out of the contract) against none with it off
      (``docs/barriers.md``, ``scripts/line_of_sight_diagnose.py``).
    - ``margin`` (m) kept between a body and the sight line. The occlusion test is exact, so
      the margin covers rounding only, as 0.01 m does many times over; on dense10 in formation
      a sight line passed 7 mm off a body (seed 0 at 40 s), so a wider margin pulls such
      formations out of shape.
    - ``cbf_rate`` (1/s): the rate ``gamma`` of L3, at most ``1 / episode.dt`` (unset: that
      bound, ``gamma dt = 1``, where L3 asks only ``h' >= 0``: the least restrictive rate that
      keeps the promise; on dense10 over 40 s, the paper's method, seeds 0-2, the formation's
      RMS error was 0.625 m with it, 0.617 m without the barrier, and 1.40 m at
      ``shield.cbf_rate`` = 2).
    - ``activation`` (m): triples whose ``h`` is below it give rows."""

    enabled: bool = False
    margin: float = 0.01
    cbf_rate: float | None = None
    activation: float = 1.0

    def __post_init__(self) -> None:
        check(isinstance(self.enabled, bool),
              "barriers.line_of_sight.enabled", self.enabled, "true or false")  # fmt: skip
        bounded(self.margin, "barriers.line_of_sight.margin", 0, 100, "a distance >= 0 (m)", "m")
        if self.cbf_rate is not None:
            bounded(self.cbf_rate, "barriers.line_of_sight.cbf_rate", 0, 1000,
                    "a rate > 0 (1/s)", "1/s", open_lo=True)  # fmt: skip
        bounded(self.activation, "barriers.line_of_sight.activation", 0, 1000,
                "a distance > 0 (m)", "m", open_lo=True)  # fmt: skip


def sight_geometry(poses: np.ndarray, followers: np.ndarray, slot_leaders: np.ndarray,
                   radius: np.ndarray, height: np.ndarray, camera_height: float,
                   feature_height: float, margin: float) -> tuple[np.ndarray, ...]:  # fmt: skip
    """L1 for every copy, follower, leader slot and robot ``k``: ``(h, n, s_H)`` with ``h``
    ``(B, F, 2, R)``, ``n`` ``(B, F, 2, R, 2)`` the unit normal from the segment to ``q``
    (zeros where undefined) and ``s_H`` ``(R,)``. ``poses`` ``(B, R, 3)``; entries for
    ``k`` in {i, j} are computed but meaningless (``valid_triples`` masks them)."""
    pos = np.asarray(poses, dtype=np.float64)[..., :2]
    s_h = np.clip((np.asarray(height, float) - camera_height) / feature_height, 0.0, 1.0)
    c = pos[:, followers][:, :, None, None, :]  # (B, F, 1, 1, 2)
    f = pos[:, slot_leaders][:, :, :, None, :]  # (B, F, 2, 1, 2)
    g = (f - c) * s_h[:, None]  # e - c, (B, F, 2, R, 2)
    w = pos[:, None, None, :, :] - c  # q - c
    gg = np.einsum("...i,...i->...", g, g)
    sigma = np.clip(np.einsum("...i,...i->...", w, g) / np.where(gg > 0, gg, 1.0), 0.0, 1.0)
    d = w - sigma[..., None] * g
    dist = np.hypot(d[..., 0], d[..., 1])
    n = d / np.where(dist > ON_LINE, dist, 1.0)[..., None]
    n = np.where((dist > ON_LINE)[..., None], n, 0.0)
    return dist - (np.asarray(radius, float) + margin), n, s_h


def valid_triples(followers: np.ndarray, slot_leaders: np.ndarray, slot_mask: np.ndarray,
                  s_h: np.ndarray, n_robots: int) -> np.ndarray:  # fmt: skip
    """``(F, 2, R)``: a real slot, ``k`` neither the camera nor the leader, tall enough to
    hide something (``s_H > 0``)."""
    k = np.arange(n_robots)
    return (slot_mask[:, :, None] & (k != followers[:, None, None])
            & (k != slot_leaders[:, :, None]) & (s_h > 0.0))  # fmt: skip


def line_of_sight_rows(
    poses: np.ndarray,
    vel_world: np.ndarray,
    followers: np.ndarray,
    slot_leaders: np.ndarray,
    slot_mask: np.ndarray,
    radius: np.ndarray,
    height: np.ndarray,
    *,
    camera_height: float,
    feature_height: float,
    margin: float,
    cbf_rate: float,
    dt: float,
    omega_max: float,
    known_target: np.ndarray,
    known_occluder: np.ndarray,
    activation: float,
    lower: np.ndarray,
    upper: np.ndarray,
    v_box: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """L4 for every follower of B copies, reduced to its ``v`` interval: ``(A (B, F, 2, 2),
    b (B, F, 2), active (B, F, 2), unmet (B, F))``. Row 0 is ``v >= v_lo``, row 1 ``v <=
    v_hi``; each active only where some triple bounds ``v`` that way more tightly than the
    box ``lower <= u <= upper`` does. ``poses`` ``(B, R, 3)``, ``vel_world`` ``(B, R, 2)``;
    ``omega_max`` (rad/s) the followers' turn-rate bound; ``known_target``, ``known_occluder``
    ``(R,)``: for a robot whose motion in that role is taken as known, how far (m) its step
    may end from ``vel_world dt`` (the scripted leader's ``leader_accel dt^2 / 2``), NaN for
    one that acts on its share; ``unmet``: rows the follower could not meet with any ``v``.
    ``v_box`` ``(B, F, 2)``: each follower's speed range in this step's QP box (the rate box
    of one that leads another, ``SafetyFilter.input_box``; None: the actuator box); a bound
    beyond it is cut to its edge (module docstring, "Within the QP box")."""
    poses = np.asarray(poses, dtype=np.float64)
    B, R = poses.shape[:2]
    F = len(followers)
    h, n, s_h = sight_geometry(poses, followers, slot_leaders, radius, height, camera_height,
                               feature_height, margin)  # fmt: skip
    live = (valid_triples(followers, slot_leaders, slot_mask, s_h, R)[None]
            & (h < activation) & n.any(-1))  # fmt: skip
    follower_of = np.full(R, -1, dtype=np.intp)  # robot -> follower index, -1: the leader
    follower_of[followers] = np.arange(F)
    heading = np.stack((np.cos(poses[..., 2]), np.sin(poses[..., 2])), -1)  # (B, R, 2)
    robots = (  # camera, target, occluder: each role's robot index, broadcast to (F, 2, R)
        np.broadcast_to(followers[:, None, None], (F, 2, R)),
        np.broadcast_to(slot_leaders[:, :, None], (F, 2, R)),
        np.broadcast_to(np.arange(R), (F, 2, R)),
    )
    known = [np.full((F, 2, R), np.nan), np.asarray(known_target, float)[robots[1]],
             np.asarray(known_occluder, float)[robots[2]]]  # fmt: skip
    vel = np.asarray(vel_world, dtype=np.float64)
    lo = np.full((B, F), -np.inf)
    hi = np.full((B, F), np.inf)
    unmet = np.zeros((B, F), dtype=np.int64)
    h_lo = np.full((B, F), np.inf)  # the least h among the triples bounding v from below
    h_hi = np.full((B, F), np.inf)  # ... and from above
    bidx = np.broadcast_to(np.arange(B)[:, None, None, None], (B, F, 2, R))
    kappa = 0.5 * omega_max * dt
    for alphas in ((1.0, 0.0, -1.0), (1.0 - s_h, s_h, -1.0)):  # L3's near end, far end
        alphas = [np.broadcast_to(a, (F, 2, R)) for a in alphas]
        acting = [np.isnan(kn) & (a != 0.0) for a, kn in zip(alphas, known, strict=True)]
        count = sum(a.astype(np.int64) for a in acting)  # N of L4
        beta = cbf_rate * h
        for a, kn, robot in zip(alphas, known, robots, strict=True):
            if np.isfinite(kn).any():  # a known motion's part, on the right-hand side
                n_dot_w = np.einsum("bfsri,bfsri->bfsr", n, vel[:, robot])
                beta = beta - np.where(np.isfinite(kn), a * n_dot_w + np.abs(a) * kn / dt, 0.0)
        share = beta / np.maximum(count, 1)
        for a, robot, act in zip(alphas, robots, acting, strict=True):
            mask = live & act
            if not mask.any():
                continue
            n_dot_e = np.einsum("bfsri,bfsri->bfsr", n, heading[:, robot])
            who = np.broadcast_to(follower_of[robot], (B, F, 2, R))
            for sign in (1.0, -1.0):  # the two rows of L4: |v| = max(v, -v)
                coef = -(a * n_dot_e + sign * np.abs(a) * kappa)
                up = mask & (coef > NO_AUTHORITY)
                down = mask & (coef < -NO_AUTHORITY)
                none = mask & ~up & ~down & (share < 0.0)
                np.maximum.at(lo, (bidx[up], who[up]), -share[up] / coef[up])
                np.minimum.at(hi, (bidx[down], who[down]), -share[down] / coef[down])
                np.minimum.at(h_lo, (bidx[up], who[up]), h[up])
                np.minimum.at(h_hi, (bidx[down], who[down]), h[down])
                np.add.at(unmet, (bidx[none], who[none]), 1)
    A = np.zeros((B, F, 2, 2))
    A[..., 0, 0], A[..., 1, 0] = 1.0, -1.0
    # no v meets both sides: keep the side of the nearer triple, so the QP stays feasible for
    # the follower's other barriers (module docstring, "Conflicts")
    conflict = lo > hi
    unmet += conflict
    lo = np.where(conflict & (h_hi < h_lo), -np.inf, lo)
    hi = np.where(conflict & (h_lo <= h_hi), np.inf, hi)
    if v_box is None:
        box_lo, box_hi = np.full((B, F), lower[0]), np.full((B, F), upper[0])
    else:
        box_lo, box_hi = v_box[..., 0], v_box[..., 1]
    # a bound the QP box cannot meet is cut to the box's edge, the nearest speed it allows:
    # handed on, it would relax the QP and soften the follower's visibility rows with it
    beyond = (lo > box_hi) | (hi < box_lo)
    unmet += beyond
    lo, hi = np.minimum(lo, box_hi), np.maximum(hi, box_lo)
    active = np.stack((lo > box_lo, hi < box_hi), -1)
    b = np.where(active, np.stack((lo, -hi), -1), 0.0)
    A = np.where(active[..., None], A, 0.0)
    return A, b, active, unmet


class LineOfSightBarrier:
    """L4 as the shields take it: ``rows(env)`` from the unwrapped env's ``sim_state``, with
    the copy axis; ``unmet`` ``(B, F)``: the last call's rows no input could meet."""

    name = "line_of_sight"

    def __init__(self, config: ScenarioConfig, table: LineOfSightConfig):
        f, robot = config.formation_graph, config.robot
        names = tuple(f.names)
        self.leader = f.leader
        self.followers = np.asarray(f.followers, dtype=np.intp)
        self.slot_mask = np.asarray(f.slot_mask, dtype=bool)
        self.slot_leaders = np.where(self.slot_mask, f.slot_leaders, f.leader).astype(np.intp)
        self.radius, self.height = config.bodies.arrays(names)
        self.camera_height = config.bodies.camera_height
        self.feature_height = config.camera.feature_height
        drive = config.drive()
        self.dt, self.lower, self.upper = drive.dt, drive.lower, drive.upper
        v_max = max(robot.v_max, -robot.v_min)
        self.omega_max = robot.omega_max
        contract = config.resolved_contract
        self.leader_step = 0.5 * contract.leader_accel * self.dt**2
        # whose motion is taken as known (module docstring, "Who acts"): the scripted leader
        # in any role; a follower as a target when the rate box bounds it
        self.known_target = np.full(len(names), np.nan)
        self.known_occluder = np.full(len(names), np.nan)
        self.known_target[self.leader] = self.known_occluder[self.leader] = self.leader_step
        a_f = config.resolved_contract.follower_leader_accel  # as set, or the delay's default
        if a_f > 0:
            self.known_target[self.followers] = a_f * self.dt**2
        self.margin, self.activation = table.margin, table.activation
        self.cbf_rate = 1.0 / self.dt if table.cbf_rate is None else table.cbf_rate
        if self.cbf_rate * self.dt > 1.0:
            raise ConfigError(
                f"barriers.line_of_sight.cbf_rate: expected at most 1 / episode.dt = "
                f"{1 / self.dt:g} (1/s; gamma dt <= 1 keeps h >= 0), got {self.cbf_rate!r}"
            )
        # a step changes h by at most the three robots' displacements (module docstring)
        reach = self.dt * (2.0 * v_max + max(v_max, contract.leader_speed)) + self.leader_step
        if self.activation <= reach:
            raise ConfigError(
                f"barriers.line_of_sight.activation: expected more than {reach:.3g} m (how far "
                f"three robots move in a step: a triple must give rows before it can reach "
                f"h < 0), got {self.activation!r}"
            )
        self.unmet: np.ndarray | None = None
        self.source: Any = None  # the shield's filter (``attach``): this step's QP boxes

    def attach(self, source: Any) -> None:
        """Cut the rows to ``source.input_box`` (the shield's ``SafetyFilter``: this step's
        QP box, the rate box of a follower that leads another) instead of the actuator box."""
        self.source = source

    def values(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """L1's ``h`` ``(B, F, 2, R)`` for poses ``(B, R, 3)`` and where it is defined
        ``(F, 2, R)``: the discrete one-step check reads it before and after a step."""
        h, _, s_h = sight_geometry(poses, self.followers, self.slot_leaders, self.radius,
                                   self.height, self.camera_height, self.feature_height,
                                   self.margin)  # fmt: skip
        valid = valid_triples(self.followers, self.slot_leaders, self.slot_mask, s_h,
                              len(self.radius))  # fmt: skip
        return h, valid

    def v_box(self, B: int) -> np.ndarray | None:
        """``(B, F, 2)``: each follower's speed range in this step's QP box, or None (no filter
        attached: the actuator box)."""
        if self.source is None:
            return None
        box = np.asarray(self.source.input_box).reshape(B, len(self.followers), 4)
        return box[..., [0, 2]]

    def rows(self, env: Any) -> Rows:
        state = env.sim_state
        A, b, active, self.unmet = line_of_sight_rows(
            state.poses, state.vel_world, self.followers, self.slot_leaders, self.slot_mask,
            self.radius, self.height, camera_height=self.camera_height,
            feature_height=self.feature_height, margin=self.margin, cbf_rate=self.cbf_rate,
            dt=self.dt, omega_max=self.omega_max, known_target=self.known_target,
            known_occluder=self.known_occluder, activation=self.activation, lower=self.lower,
            upper=self.upper, v_box=self.v_box(state.poses.shape[0]),
        )  # fmt: skip
        return A, b, active


def build(config: ScenarioConfig, table: LineOfSightConfig) -> LineOfSightBarrier | None:
    """On where ``table.enabled`` (opt-in: ``LineOfSightConfig``)."""
    return LineOfSightBarrier(config, table) if table.enabled else None


SPEC = register(BarrierSpec(
    name="line_of_sight",
    build=build,
    section=LineOfSightConfig,
    summary="keeps each leader's line of sight clear of the other robots' bodies",
))  # fmt: skip
