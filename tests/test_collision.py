"""The collision rows (visform.safety.collision): the row's gradient against finite differences of
the barrier along the exact unicycle motion, and the discrete-time guarantee on random pairs (both
followers meeting their reciprocal rows, or a follower against a leader at its speed bound)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from visform.safety.collision import (
    MAX_ROWS,
    CollisionRows,
    collision_rows,
    reference_points,
    step_turn_error,
)
from visform_env.dynamics import unicycle_step
from visform_env.scenario import load_scenario

SETTINGS = settings(max_examples=80, deadline=None, database=None)
V_MAX, OMEGA_MAX, L, DT, GAMMA, MARGIN = 1.5, 2.0, 0.1, 0.05, 2.0, 0.05
RADIUS = np.array([0.15, 0.2, 0.15])
LOOK = np.array([0.0, L, L])  # robot 0 the scripted leader


def _rows(poses, leader_vel=(0.0, 0.0), leader_step=0.0, sensing_range=10.0):
    err = np.array([0.0] + [step_turn_error(V_MAX, OMEGA_MAX, L, DT)] * 2)
    return collision_rows(poses[None], np.array([1, 2]), RADIUS, LOOK, margin=MARGIN,
                          sensing_range=sensing_range, cbf_rate=GAMMA, dt=DT, turn_error=err,
                          leader=0, leader_vel=np.array([leader_vel]),
                          leader_step=leader_step)  # fmt: skip


def _h(poses, i, j):
    p = reference_points(poses, LOOK)
    rho = RADIUS[i] + RADIUS[j] + LOOK[i] + LOOK[j] + MARGIN
    return float(np.sum((p[i] - p[j]) ** 2) - rho**2)


def _pose(x, y, th):
    return np.array([x, y, th])


coord = st.floats(-2.0, 2.0)
angle = st.floats(-math.pi, math.pi)
speed = st.floats(-V_MAX, V_MAX)
turn = st.floats(-OMEGA_MAX, OMEGA_MAX)


@SETTINGS
@given(coord, coord, angle, coord, coord, angle, speed, turn)
def test_row_is_the_barrier_derivative(x1, y1, t1, x2, y2, t2, v, w):
    """2 a . u is dh/dt along the exact motion of follower 1 (the others still): central
    finite differences over a short step."""
    poses = np.array([_pose(5.0, 5.0, 0.0), _pose(x1, y1, t1), _pose(x2, y2, t2)])
    A, _, active, h = _rows(poses)
    # follower 1's row for robot 2 (robot 2 is its nearest unless the leader is nearer)
    k = int(np.flatnonzero(np.argsort(np.hypot(*(poses[:, :2] - poses[1, :2]).T))[1:] == 2)[0])
    eps = 1e-5
    fwd, bwd = poses.copy(), poses.copy()
    fwd[1] = unicycle_step(poses[1], np.array([v, w]), eps)
    bwd[1] = unicycle_step(poses[1], np.array([v, w]), -eps)
    fd = (_h(fwd, 1, 2) - _h(bwd, 1, 2)) / (2 * eps)
    assert active[0, 0, k]
    assert h[0, 0, k] == pytest.approx(_h(poses, 1, 2), abs=1e-9)
    assert 2 * A[0, 0, k] @ np.array([v, w]) == pytest.approx(fd, rel=1e-5, abs=1e-6)


def _meets(A, b, u):
    return float(A @ u) >= b


@SETTINGS
@given(coord, coord, angle, coord, coord, angle, st.data())
def test_reciprocal_rows_keep_the_discrete_condition(x1, y1, t1, x2, y2, t2, data):
    """Two followers, each meeting its row for the other: h_{k+1} >= (1 - gamma dt) h_k."""
    poses = np.array([_pose(50.0, 50.0, 0.0), _pose(x1, y1, t1), _pose(x2, y2, t2)])
    h0 = _h(poses, 1, 2)
    A, b, active, _ = _rows(poses)
    us = []
    for f in range(2):
        u = np.array([data.draw(speed), data.draw(turn)])
        if not _meets(A[0, f, 0], b[0, f, 0], u):
            # the row's nearest point inside the box, if the draw missed it
            a = A[0, f, 0]
            u = u + max(0.0, b[0, f, 0] - a @ u) / max(a @ a, 1e-300) * a
        us.append(u)
    feasible = all(abs(u[0]) <= V_MAX and abs(u[1]) <= OMEGA_MAX for u in us)
    if not feasible or h0 < 0:
        return
    nxt = poses.copy()
    nxt[1] = unicycle_step(poses[1], us[0], DT)
    nxt[2] = unicycle_step(poses[2], us[1], DT)
    assert _h(nxt, 1, 2) >= (1 - GAMMA * DT) * h0 - 1e-9


@pytest.mark.slow
@SETTINGS
@given(coord, coord, angle, st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), angle,
       st.floats(0.0, 1.0), speed, turn)  # fmt: skip
def test_leader_row_holds_against_any_leader_move(x1, y1, t1, wx, wy, heading, frac, v, w):
    """A follower meeting its row for the leader keeps the condition whatever the leader does
    within its acceleration bound: it moves by its velocity now times dt, give or take
    accel dt^2 / 2."""
    accel = 1.0
    poses = np.array([_pose(0.0, 0.0, 0.0), _pose(x1, y1, t1), _pose(40.0, 40.0, 0.0)])
    h0 = _h(poses, 1, 0)
    A, b, _, _ = _rows(poses, leader_vel=(wx, wy), leader_step=0.5 * accel * DT**2,
                       sensing_range=20.0)  # fmt: skip
    a, rhs = A[0, 0, 0], b[0, 0, 0]
    u = np.array([v, w])
    if a @ u < rhs or h0 < 0:
        return
    nxt = poses.copy()
    nxt[1] = unicycle_step(poses[1], u, DT)
    off = frac * 0.5 * accel * DT**2 * np.array([math.cos(heading), math.sin(heading)])
    nxt[0, :2] += DT * np.array([wx, wy]) + off
    assert _h(nxt, 1, 0) >= (1 - GAMMA * DT) * h0 - 1e-9


def test_range_self_and_nearest():
    """No row for oneself, none beyond the sensing range, nearest first, at most MAX_ROWS."""
    poses = np.array([_pose(0.0, 0.0, 0.0), _pose(-1.0, 0.0, 0.0), _pose(-5.0, 0.0, 0.0)])
    _, _, active, h = _rows(poses, sensing_range=3.0)
    assert active.tolist() == [[[True, False], [False, False]]]
    assert h[0, 1].tolist() == [0.0, 0.0]
    cfg = load_scenario("dense10")
    rows = CollisionRows(cfg)
    line = np.zeros((2, 10, 3))
    line[..., 0] = 0.7 * np.arange(10)
    A, b, active = rows.rows(line, np.zeros((2, 2)))
    assert A.shape == (2, 9, MAX_ROWS, 2) and b.shape == active.shape == (2, 9, MAX_ROWS)
    # robots 0.7 m apart on a line: those within the 3 m range, at most MAX_ROWS of them
    idx = np.arange(10)
    within = (np.abs(idx[1:, None] - idx) * 0.7 <= cfg.collision.sensing_range).sum(1) - 1
    assert active.sum(-1).tolist() == [np.minimum(within, MAX_ROWS).tolist()] * 2


def test_shields_carry_the_rows_and_keep_bodies_apart():
    """A follower driven straight at another: without the rows they collide, behind the
    shield (its default extra rows, the batched and the PettingZoo wrapper alike) they do not,
    and the applied inputs meet every active row on feasible steps."""
    import visform_env as ve
    from visform.safety.qp import FEASIBLE_STATUSES
    from visform.safety.shield import BatchedSafetyShield, SafetyShield
    from visform_env.batched import BatchedFormationEnv
    from visform_env.bodies import pair_gaps

    sets = {"camera.occlusion": False, "leader.trajectory": "stationary",
            "leader.start": [0.0, 0.0], "leader.heading_deg": 0.0,
            "initial.poses": {"R2": [-1.5, 0.5, 0.0], "R3": [-2.5, -0.5, 45.0]},
            "formation.edges": [["R2", "R1", 1.5811], ["R3", "R1", 2.5495],
                                ["R3", "R2", 1.4142]],
            "episode.max_cycles": 40}  # fmt: skip
    cfg = load_scenario("paper_triangle", {**sets, "collision.enabled": True})
    assert SafetyShield(ve.parallel_env(cfg)).extra_rows is not None
    assert SafetyShield(ve.parallel_env("paper_triangle")).extra_rows is None
    # R2 stands still, R3 drives straight at it (action 0.67: v = 1 m/s)
    push = np.array([[[0.0, 0.0], [0.67, 0.0]]], np.float32)
    radius = cfg.bodies.arrays(("R1", "R2", "R3"))[0]
    for shielded in (False, True):
        env = BatchedFormationEnv(cfg, 1, autoreset=False)
        if shielded:
            env = BatchedSafetyShield(env, observe="ground_truth", recovery=False)
        env.reset(seed=0)
        least = np.inf
        for _ in range(40):
            if shielded:  # the rows this step's filter gets
                A, b, active = env.extra_rows(env.unwrapped)
            _, _, term, trunc, info = env.step(push)
            least = min(least, pair_gaps(env.state.poses[0], radius)[2])  # R2-R3
            if shielded:
                res = info["shield"]
                assert np.isin(res.status, FEASIBLE_STATUSES).all()
                met = np.einsum("bfkc,bfc->bfk", A, res.u_safe) >= b - 1e-9
                assert np.all(met | ~active)
            if (term | trunc).all():
                break
        if shielded:
            assert least >= cfg.collision.margin - 1e-9
        else:
            assert least < 0.0  # they do collide without the rows


@pytest.mark.slow
def test_relaxed_steps_keep_bodies_apart_in_a_dense_shape():
    """The stress grid's ``dense10_2`` (ten robots about 1 m apart) under the shipped triangle
    PPO policy: its neighbours' QPs relax (the leaders' rows cannot all hold) while two of them
    close in; softening the collision rows alike with the leaders' rows let their bodies overlap
    by 0.19 m from step 39. With the collision rows' priority in the relaxed QP
    (``visform.safety.filter_kernels.EXTRA_ROW_SCALE``) they stay apart."""
    from visform.baselines.rollout import episode_metrics, rollout
    from visform.safety.qp import QPStatus
    from visform.train.stress.run import plan_stress, policy_factory

    variant = next(v for v in plan_stress() if v.name == "dense10_2")
    cfg = load_scenario(variant.config(), {"episode.max_cycles": 60})
    rec = rollout(cfg, policy_factory("ppo_triangle"), [0], shield=True)
    n = int(rec.length[0])
    assert (rec.status[:n, 0] == QPStatus.RELAXED).sum() > 20  # the case: relaxed steps
    m = episode_metrics(rec, 0)
    assert m["collisions"] == 0 and m["min_separation"] > 0.0
