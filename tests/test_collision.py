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


# ----------------------------------------------------------------------------- range sensing


def _sensed_pair(poses, m, eps, leader, w_hat=(0.0, 0.0), eps_w=0.0, known=False, speed=1.0,
                 accel=1.0):  # fmt: skip
    """C5 of follower 1 for robot ``leader`` (0) or follower 2, measured at ``m`` within
    ``eps``; the leader within ``eps_w`` of ``w_hat`` (``known``) and at most at ``speed``."""
    from visform.safety.collision import leader_bound, pair_rows

    err = np.array([0.0] + [step_turn_error(V_MAX, OMEGA_MAX, L, DT)] * 2)
    p = reference_points(poses, LOOK)[1]
    d = (p - np.asarray(m))[None, None, None]
    e = np.array([[[eps]]])
    order = np.array([[[leader]]])
    w = np.array(w_hat, float)[None, None, None]
    ahead = (leader_bound(d, e, w, np.array([[[eps_w]]]), np.array([[[known]]]), speed)
             if leader == 0 else np.zeros((1, 1, 1)))  # fmt: skip
    S = math.hypot(V_MAX, L * OMEGA_MAX)
    A, b, _, h = pair_rows(d, poses[None, [1], 2], order, np.ones((1, 1, 1), bool), np.array([1]),
                           RADIUS, LOOK, margin=MARGIN, cbf_rate=GAMMA, dt=DT, turn_error=err,
                           leader=0, leader_step=0.5 * accel * DT**2, ahead=ahead, eps=e,
                           point_speed=np.array([[S]]))  # fmt: skip
    return A[0, 0, 0], b[0, 0, 0], h[0, 0, 0]


unit = st.floats(0.0, 1.0)


@pytest.mark.parametrize("known", [False, True])
@SETTINGS
@given(coord, coord, angle, unit, angle, st.floats(0.0, 0.3), angle, unit, angle, unit, angle,
       speed, turn)  # fmt: skip
def test_sensed_leader_row_holds_for_every_error_within_its_bound(
    known, x1, y1, t1, fm, am, eps, aw, fw, av, fa, aa, v, w
):
    """C5 against the scripted leader: whatever the measurement error within eps, the leader's
    velocity within the speed bound (and within eps_w of the estimate, when known) and its
    acceleration, a follower input meeting the row keeps h_{k+1} >= (1 - gamma dt) h_k on the
    TRUE h."""
    speed_bound, eps_w, accel = 1.0, 0.2, 1.0
    poses = np.array([_pose(0.0, 0.0, 0.0), _pose(x1, y1, t1), _pose(40.0, 40.0, 0.0)])
    m = poses[0, :2] + fm * eps * np.array([math.cos(am), math.sin(am)])  # measured centre
    w_true = fw * speed_bound * np.array([math.cos(aw), math.sin(aw)])
    w_hat = w_true + av * eps_w * np.array([math.cos(fa), math.sin(fa)]) if known else (0, 0)
    A, b, _ = _sensed_pair(poses, m, eps, 0, w_hat, eps_w, known, speed_bound, accel)
    u = np.array([v, w])
    h0 = _h(poses, 1, 0)
    if A @ u < b or h0 < 0:
        return
    # the leader's move: its velocity times dt, give or take accel dt^2 / 2, within its speed
    move = DT * w_true + aa / math.pi * 0.5 * accel * DT**2 * np.array([math.cos(aa), math.sin(aa)])
    if np.hypot(*move) > speed_bound * DT:
        move *= speed_bound * DT / np.hypot(*move)
    nxt = poses.copy()
    nxt[1] = unicycle_step(poses[1], u, DT)
    nxt[0, :2] += move
    assert _h(nxt, 1, 0) >= (1 - GAMMA * DT) * h0 - 1e-9


@SETTINGS
@given(coord, coord, angle, coord, coord, angle, unit, angle, unit, angle, st.floats(0.0, 0.3),
       st.data())  # fmt: skip
def test_sensed_reciprocal_rows_keep_the_discrete_condition(x1, y1, t1, x2, y2, t2, f1, a1, f2,
                                                            a2, eps, data):  # fmt: skip
    """Two followers, each meeting C5 for the other's measured centre (each within eps plus the
    lookahead of the true point C1 ahead of it): the TRUE h_{k+1} >= (1 - gamma dt) h_k."""
    poses = np.array([_pose(50.0, 50.0, 0.0), _pose(x1, y1, t1), _pose(x2, y2, t2)])
    h0 = _h(poses, 1, 2)
    if h0 < 0:
        return
    us = []
    for me, other, f, a in ((1, 2, f1, a1), (2, 1, f2, a2)):
        m = poses[other, :2] + f * eps * np.array([math.cos(a), math.sin(a)])
        swapped = poses.copy()
        swapped[[1, 2]] = poses[[me, other]]
        A, b, _ = _sensed_pair(swapped, m, eps + L, 2)
        u = np.array([data.draw(speed), data.draw(turn)])
        if A @ u < b:
            u = u + max(0.0, b - A @ u) / max(A @ A, 1e-300) * A
        us.append(u)
    if not all(abs(u[0]) <= V_MAX and abs(u[1]) <= OMEGA_MAX for u in us):
        return
    nxt = poses.copy()
    nxt[1] = unicycle_step(poses[1], us[0], DT)
    nxt[2] = unicycle_step(poses[2], us[1], DT)
    assert _h(nxt, 1, 2) >= (1 - GAMMA * DT) * h0 - 1e-9


@SETTINGS
@given(coord, coord, angle, coord, coord, speed, turn)
def test_sensed_row_is_the_estimated_barrier_derivative(x1, y1, t1, mx, my, v, w):
    """2 a . u is the time derivative of ||p_1 - m||^2 along follower 1's exact motion for a
    fixed measured centre m: central finite differences."""
    poses = np.array([_pose(0.0, 0.0, 0.0), _pose(x1, y1, t1), _pose(40.0, 40.0, 0.0)])
    m = np.array([mx, my])
    A, _, _ = _sensed_pair(poses, m, 0.05, 0)

    def sq(p):
        return float(np.sum((reference_points(p, LOOK)[1] - m) ** 2))

    step = 1e-5
    fwd, bwd = poses.copy(), poses.copy()
    fwd[1] = unicycle_step(poses[1], np.array([v, w]), step)
    bwd[1] = unicycle_step(poses[1], np.array([v, w]), -step)
    fd = (sq(fwd) - sq(bwd)) / (2 * step)
    assert 2 * A @ np.array([v, w]) == pytest.approx(fd, rel=1e-5, abs=1e-6)


def test_single_and_batched_shields_agree_with_range_sensing():
    """The PettingZoo shield and the batched one (one copy) with collision.sensing = "range"
    and pixel noise: the same applied actions and the same rows, step for step."""
    import visform_env as ve
    from visform.safety.shield import BatchedSafetyShield, SafetyShield
    from visform_env.batched import BatchedFormationEnv

    cfg = load_scenario("v5", {"collision.sensing": "range", "noise.pixel_std": 1.0,
                               "collision.dropout": 0.2, "episode.max_cycles": 60})  # fmt: skip
    single = SafetyShield(ve.parallel_env(cfg))
    batched = BatchedSafetyShield(BatchedFormationEnv(cfg, 1, autoreset=False))
    obs_s, _ = single.reset(seed=3)
    obs_b, _ = batched.reset(seed=[3])
    agents = single.unwrapped.possible_agents
    rng = np.random.default_rng(0)
    for _ in range(60):
        act = rng.uniform(-1, 1, (1, len(agents), 2)).astype(np.float32)
        obs_s, *_, infos = single.step({a: act[0, i] for i, a in enumerate(agents)})
        obs_b, *_, info = batched.step(act)
        safe_s = np.stack([infos[a]["action_safe"] for a in agents])
        np.testing.assert_array_equal(safe_s, info["shield"].action[0])
        if not single.unwrapped.agents:
            break


@SETTINGS
@given(coord, coord, angle, coord, coord, angle, unit, angle, st.floats(0.0, 0.3), speed, turn,
       speed, turn)  # fmt: skip
def test_worst_case_row_holds_whatever_the_other_follower_does(x1, y1, t1, x2, y2, t2, f, a, eps,
                                                               v, w, v2, w2):  # fmt: skip
    """``neighbours = "worst_case"``: follower 1 meeting its row keeps the TRUE condition whatever
    follower 2 does within its input box (shielded or not, relaxed or not)."""
    from visform.safety.collision import leader_bound, pair_rows

    poses = np.array([_pose(50.0, 50.0, 0.0), _pose(x1, y1, t1), _pose(x2, y2, t2)])
    h0 = _h(poses, 1, 2)
    m = poses[2, :2] + f * eps * np.array([math.cos(a), math.sin(a)])
    e = np.array([[[eps + L]]])
    d = (reference_points(poses, LOOK)[1] - m)[None, None, None]
    S = math.hypot(V_MAX, L * OMEGA_MAX)
    ahead = leader_bound(d, e, np.zeros((1, 1, 1, 2)), e * 0, np.zeros((1, 1, 1), bool), S)
    err = np.array([0.0] + [step_turn_error(V_MAX, OMEGA_MAX, L, DT)] * 2)
    A, b, _, _ = pair_rows(d, poses[None, [1], 2], np.array([[[2]]]), np.ones((1, 1, 1), bool),
                           np.array([1]), RADIUS, LOOK, margin=MARGIN, cbf_rate=GAMMA, dt=DT,
                           turn_error=err, leader=0, leader_step=0.0, ahead=ahead, eps=e,
                           point_speed=np.array([[S]]),
                           shared=np.zeros((1, 1, 1), bool))  # fmt: skip
    u = np.array([v, w])
    if A[0, 0, 0] @ u < b[0, 0, 0] or h0 < 0:
        return
    nxt = poses.copy()
    nxt[1] = unicycle_step(poses[1], u, DT)
    nxt[2] = unicycle_step(poses[2], np.array([v2, w2]), DT)
    assert _h(nxt, 1, 2) >= (1 - GAMMA * DT) * h0 - 1e-9


def test_range_tracks_hold_age_and_forget():
    """Held measurements: age 0 on a scan, one more each step between scans (period 2), and a
    robot missed on more than max_missed scans in a row forgotten (age inf)."""
    from visform.safety.collision import RangeTracks
    from visform_env.range_sensor import RangeSensor

    poses = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    sensor = RangeSensor(sensing_range=3.0, range_std=0.0, bearing_std=0.0, bound=3.0,
                         dropout=0.0, period=2)  # fmt: skip
    t = RangeTracks(sensor, np.array([1, 2]), max_missed=1)
    t.update(poses, np.array([0]))
    assert t.age[0, 0, 0] == 0.0 and t.age[0, 0, 2] == 0.0 and np.isinf(t.age[0, 0, 1])
    np.testing.assert_allclose(t.centre[0, 0, 2], [0.0, 1.0], atol=1e-12)
    t.update(poses, np.array([1]))
    assert t.age[0, 0, 0] == 1.0
    far = poses.copy()
    far[0, 2, :2] = [10.0, 10.0]  # robot 2 leaves range: missed on the next scans
    t.update(far, np.array([2]))
    assert t.age[0, 0, 2] == 2.0 and t.age[0, 0, 0] == 0.0  # one miss: held, two steps old
    t.update(far, np.array([3]))
    t.update(far, np.array([4]))  # the second miss in a row: forgotten
    assert np.isinf(t.age[0, 0, 2]) and t.age[0, 0, 0] == 0.0
    t.update(poses, np.array([0]))  # a reset: afresh
    assert t.age[0, 0, 2] == 0.0


def test_range_rows_scan_once_a_step():
    """Asking for the rows twice on one state (a caller inspecting them before the shield's
    step) returns the same rows and does not age the held scans."""
    from visform.safety.shield import BatchedSafetyShield
    from visform_env.batched import BatchedFormationEnv

    cfg = load_scenario("v5", {"collision.sensing": "range", "collision.range_std": 0.05,
                               "collision.scan_rate": 10.0})  # a scan every other step
    env = BatchedSafetyShield(BatchedFormationEnv(cfg, 2, autoreset=False))
    env.reset(seed=[0, 1])
    rows = env.extra_rows["collision"].collision_rows  # the barrier set's collision instance
    first = rows(env.unwrapped)
    age = rows.tracks.age.copy()
    again = rows(env.unwrapped)
    for x, y in zip(first, again, strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(rows.tracks.age, age)
    env.step(np.zeros((2, env.unwrapped.n_followers, 2), np.float32))
    rows(env.unwrapped)
    held = np.isfinite(age)
    assert held.any() and (rows.tracks.age[held] == 1.0).all()  # one step older, no scan


@pytest.mark.parametrize("batched", [False, True])
def test_range_sensing_shield_snapshot_continues_identically(batched):
    """collision.sensing = "range" with dropout, a scan every other step and pixel noise: a
    shield restored from its get_state() snapshot replays the same applied actions and the same
    held scans as the run that went on (the scans are in the snapshot, the scripted leader's
    velocity comes from the shield's own tracker, which the snapshot holds)."""
    import visform_env as ve
    from visform.safety.shield import BatchedSafetyShield, SafetyShield
    from visform_env.batched import BatchedFormationEnv

    cfg = load_scenario("v5", {"collision.sensing": "range", "noise.pixel_std": 1.0,
                               "collision.dropout": 0.2, "collision.scan_rate": 10.0,
                               "episode.max_cycles": 80})  # fmt: skip
    if batched:
        env = BatchedSafetyShield(BatchedFormationEnv(cfg, 2, autoreset=False))
        env.reset(seed=[4, 5])
        agents = env.unwrapped.possible_agents

        def step(act):
            return env.step(act)[-1]["shield"].action.copy()
    else:
        env = SafetyShield(ve.parallel_env(cfg))
        env.reset(seed=4)
        agents = env.unwrapped.possible_agents

        def step(act):
            infos = env.step({a: act[0, i] for i, a in enumerate(agents)})[-1]
            return np.stack([infos[a]["action_safe"] for a in agents])

    rng = np.random.default_rng(1)
    acts = rng.uniform(-1, 1, (60, 2, len(agents), 2)).astype(np.float32)
    for k in range(25):
        step(acts[k])
    snap = env.get_state()
    tracks = env.extra_rows["collision"].collision_rows.tracks
    assert np.isfinite(tracks.age).any()  # scans are held: the snapshot has something to keep
    first = [step(acts[k]) for k in range(25, 60)]
    held = (tracks.centre.copy(), tracks.age.copy())
    env.set_state(snap)
    again = [step(acts[k]) for k in range(25, 60)]
    for x, y in zip(first, again, strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(tracks.centre, held[0])
    np.testing.assert_array_equal(tracks.age, held[1])


def test_range_rows_need_the_shields_tracker():
    """Range-sensed rows read the shield's tracker: outside a shield, unattached, they say so."""
    import visform_env as ve
    from visform.safety.collision import CollisionRows

    cfg = load_scenario("v5", {"collision.sensing": "range"})
    env = ve.parallel_env(cfg)
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match="shield's tracker"):
        CollisionRows(cfg)(env.unwrapped)


def test_first_scan_of_an_episode_sees_every_robot_in_range():
    """With dropout the first scan after a reset still sees every robot in range (a robot close
    at the start has no earlier scan to hold); later scans miss some."""
    from visform.safety.collision import RangeTracks
    from visform_env.range_sensor import RangeSensor

    rng = np.random.default_rng(0)
    poses = np.concatenate((rng.uniform(-1, 1, (8, 6, 2)), rng.uniform(-3, 3, (8, 6, 1))), -1)
    sensor = RangeSensor(sensing_range=5.0, range_std=0.01, bearing_std=0.01, bound=3.0,
                         dropout=0.9, period=1)  # fmt: skip
    t = RangeTracks(sensor, np.arange(1, 6), max_missed=2)
    t.update(poses, np.zeros(8, int), b"seed")
    own = np.arange(1, 6)
    others = np.ones((8, 5, 6), bool)
    others[:, np.arange(5), own] = False
    assert (t.age[others] == 0.0).all()
    t.update(poses, np.ones(8, int))
    assert (t.age[others] == 1.0).any()  # missed on the second scan, held a step older
