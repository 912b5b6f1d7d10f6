"""The shield's promise where issue 17's benchmark broke it, replayed, and on a seeded grid.

Two follower-steps of ``docs/benchmark`` (``dense10``, 10 seeds per cell) had a leader leave the
image on a step reported feasible and within the contract. ``tests/data`` holds, for each, the
proposed and the applied normalised actions of every follower up to that step, as recorded
behind the shield before the fix (``ppo_single`` seed 5 step 40, ``ppo_triangle`` seed 8 step
183; follower index 6 both times). The replay applies the recorded inputs to the seeded env
while the filter sees every frame (so its tracks are those of the recorded run), then lets the
filter decide the failing step from the recorded proposals.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from visform.baselines.registry import resolve_policy
from visform.baselines.rollout import contract_violations, rollout
from visform.safety.barrier import (
    barrier_point,
    discrete_condition_terms,
    discrete_target_point,
    displacement_drop,
)
from visform.safety.filter_kernels import (
    following_leaders_many,
    rate_box_point,
    second_difference_point,
    unseen_displacement,
)
from visform.safety.qp import FEASIBLE_STATUSES, QPStatus
from visform.safety.shield import BatchedSafetyShield
from visform_env.batched import BatchedFormationEnv
from visform_env.contract import steady_turn_accel
from visform_env.dynamics import predict_terms, step_terms, unicycle_step_point
from visform_env.jit import njit
from visform_env.scenario import load_scenario

DATA = Path(__file__).parent / "data"


def replay(name: str, seed: int):
    """The recorded run up to its last step, that step decided by the filter: ``(result,
    true barrier after it (F, 2), shield)``."""
    data = np.load(DATA / name)
    proposed, applied = data["proposed"], data["applied"]
    env = BatchedSafetyShield(BatchedFormationEnv(load_scenario("dense10"), 1, autoreset=False))
    base = env.unwrapped
    obs, _ = env.reset(seed=[seed])
    for k in range(len(proposed) - 1):
        env.filter.filter(obs, proposed[k][None], extra=env.extra_rows(base))
        obs, *_ = base.step(applied[k][None])
    res = env.filter.filter(obs, proposed[-1][None], extra=env.extra_rows(base))
    base.step(res.action)
    return res, base.state.barrier[0], env


def kept_promise(res, h_after, f: int) -> bool:
    """Not (feasible, within the contract, and a leader with a row out of the safe set)."""
    feasible = res.status[0, f] in FEASIBLE_STATUSES and not res.assumption_violated[0, f]
    return not (feasible and np.any(res.rows[0, f] & (h_after[f] < 0.0)))


def test_following_leader_reversal_is_boxed_by_its_own_shield():
    # the leader of slot 1 (robot 6, follower 5) was proposed to reverse from 1.14 to -1.5 m/s
    # in one step (53 m/s^2 against shield.follower_leader_accel = 10) and left the image of
    # follower 6, whose QP was feasible: before issue 17, OPTIMAL and within the contract with
    # h = -0.03; after it, flagged out of contract. Since issue 23 the shield enforces the
    # bound on follower 5 itself (its rate box): its applied input keeps the second difference
    # within a dt^2, and follower 6's promise holds
    res, h, env = replay("dense10_ppo_single_seed5.npz", 5)
    cfg, flt = env.unwrapped.config, env.filter
    a, dt = cfg.resolved_contract.follower_leader_accel, cfg.drive().dt
    data = np.load(DATA / "dense10_ppo_single_seed5.npz")
    last = flt.model.action_to_input(data["applied"][-2][5].astype(np.float64))
    proposed = flt.model.action_to_input(data["proposed"][-1][5].astype(np.float64))
    assert second_difference_point(*proposed, *last, dt) > 4 * a * dt**2  # the reversal
    applied = res.u_safe[0, 5]
    assert second_difference_point(*applied, *last, dt) <= a * dt**2
    assert kept_promise(res, h, 6)
    assert not res.assumption_violated[0, 6]


def test_coasting_after_a_relaxed_step_does_not_claim_the_promise():
    # a relaxed step left follower 6's first leader out of the image (h = -0.30); the next step
    # coasts its row on an unseen leader: before the fix, COASTING (feasible) with h = -0.07
    # after, since the discrete condition from h < 0 only asks h to recover at rate gamma
    res, h, env = replay("dense10_ppo_triangle_seed8.npz", 8)
    assert res.barrier_est[0, 6, 0] < -0.2  # the shield knew its leader was outside
    assert kept_promise(res, h, 6)
    if h[6, 0] < 0.0:
        assert res.status[0, 6] == QPStatus.RELAXED


def test_second_difference_matches_the_integrated_unicycle():
    rng = np.random.default_rng(3)
    for _ in range(200):
        v0, w0, v1, w1 = rng.uniform(-1.5, 1.5), rng.uniform(-2, 2), rng.uniform(-1.5, 1.5), \
            rng.uniform(-2, 2)
        dt, th = rng.uniform(0.01, 0.1), rng.uniform(-math.pi, math.pi)
        p0 = np.array([rng.normal(), rng.normal(), th])
        p1 = np.array(unicycle_step_point(*p0, v0, w0, dt))
        p2 = np.array(unicycle_step_point(*p1, v1, w1, dt))
        want = np.hypot(*(p2[:2] - 2 * p1[:2] + p0[:2]))
        assert second_difference_point(v1, w1, v0, w0, dt) == pytest.approx(want, abs=1e-12)


@pytest.mark.parametrize("scenario", ["dense10", "wedge10"])
def test_guarantee_on_a_small_seeded_grid(scenario):
    # seeds the benchmark does not use; the wide grid is scripts/guarantee_grid.py
    cfg = load_scenario(scenario, {"episode.max_cycles": 150})
    rec = rollout(cfg, resolve_policy("random", True, 0)[0], [101, 102, 103], shield=True)
    assert sum(int(contract_violations(rec, b).sum()) for b in range(3)) == 0


def run_triangle(r2_action):
    """paper_triangle behind the shield, R2 proposed ``r2_action(k)``, R3 idle: R3's flags,
    its row to R2 with a known velocity, and R2's true second differences (m), per step."""
    cfg = load_scenario("paper_triangle", {"episode.max_cycles": 120})
    f = cfg.formation_graph
    r2 = f.followers[0]
    slot = int(np.flatnonzero(f.slot_leaders[1] == r2)[0])
    env = BatchedSafetyShield(BatchedFormationEnv(cfg, 1, autoreset=False))
    base = env.unwrapped
    obs, _ = env.reset(seed=0)
    pos, flagged, row = [base.state.poses[0, r2, :2].copy()], [], []
    for k in range(120):
        action = np.zeros((1, 2, 2))
        action[0, 0] = r2_action(k)
        res = env.filter.filter(obs, action)  # (no collision rows in paper_triangle)
        obs, *_ = base.step(res.action)
        pos.append(base.state.poses[0, r2, :2].copy())
        flagged.append(bool(res.assumption_violated[0, 1]))
        row.append(bool(res.rows[0, 1, slot] and res.velocity_valid[0, 1, slot]))
    p = np.array(pos)
    second = np.r_[np.nan, np.hypot(*(p[2:] - 2 * p[1:-1] + p[:-2]).T)]  # at steps 1..
    bound = cfg.resolved_contract.follower_leader_accel * cfg.drive().dt**2
    return np.array(flagged), np.array(row), second, bound


def test_following_leader_check_flags_its_jumps_and_no_smooth_motion():
    # the check behind the rate box (a backstop: with the box it cannot fire unless the box's
    # derivation is wrong): a following leader's input that jumps flags the follower behind it,
    # for the frames its prediction spans (delay + velocity age), and a smooth one does not
    dt, a = 0.05, 10.0
    lead = np.array([[-1, -1], [0, -1]], np.intp)  # follower 1's slot 0 is follower 0
    accel = np.full((2, 2), a)
    rows = vvalid = np.ones((2, 2), bool)
    vel_age = np.zeros((2, 2))
    for u0, expect in (((-0.8, 0.0), True), ((0.75, 0.0), False)):
        u, u_last = np.array([u0, [0.0, 0.0]]), np.array([[0.8, 0.0], [0.0, 0.0]])
        brk, violated = np.full((2, 2), np.inf), np.zeros(2, bool)
        following_leaders_many(u, u_last, lead, 2, accel, dt, 1.0, vel_age, rows, vvalid, brk,
                                violated)  # fmt: skip
        assert violated[1] == expect and not violated[0]
        # one frame later, still within the delay's span: flagged again; two later: not
        violated[:] = False
        following_leaders_many(u_last * 0 + u, u, lead, 2, accel, dt, 1.0, vel_age, rows,
                                vvalid, brk, violated)  # fmt: skip
        assert violated[1] == expect
        violated[:] = False
        following_leaders_many(u, u, lead, 2, accel, dt, 1.0, vel_age, rows, vvalid, brk,
                                violated)  # fmt: skip
        assert not violated[1]
    # R2 proposed to reverse every 10 steps (2.4 m/s in one step) through its shield: its rate
    # box keeps every step within the bound (issue 23), and nothing is flagged
    flagged, row, second, bound = run_triangle(lambda k: (0.8 if (k // 10) % 2 else -0.8, 0.0))
    assert np.nanmax(second) <= bound * (1 + 1e-6) and not flagged.any()
    # R2 at a constant input: no flag at all (the innovation check agrees)
    flagged, row, second, bound = run_triangle(lambda k: (0.3, 0.1))
    assert row[20:].all() and not flagged[20:].any()
    assert np.nanmax(second[20:]) < bound


def test_rate_box_implies_the_following_leaders_bound():
    # rate_box_point's derivation, brute force: every input in the box around any last input
    # (turning hard, reversing, at the limits) keeps the second difference within a dt^2, for
    # bounds from just above the steady turn's need to far above it, dt 0.02-0.1
    rng = np.random.default_rng(23)
    worst = 0.0
    for _ in range(20_000):
        dt = rng.uniform(0.02, 0.1)
        vmax, wmax = rng.uniform(0.3, 2.0), rng.uniform(0.5, 3.0)
        need = steady_turn_accel(vmax, wmax, dt)
        a = need * rng.uniform(1.01, 5.0)
        vp, wp = rng.uniform(-vmax, vmax), rng.uniform(-wmax, wmax)
        lo_v, lo_w, hi_v, hi_w = rate_box_point(vp, wp, -vmax, -wmax, vmax, wmax, a, dt)
        assert lo_v <= vp <= hi_v and lo_w <= wp <= hi_w  # never empty: the last input is in
        # the derivation's own condition on the half-widths (clipping only narrows them)
        dv, dw = max(vp - lo_v, hi_v - vp), max(wp - lo_w, hi_w - wp)
        d0 = second_difference_point(vp, wp, vp, wp, dt)
        assert dt * dv + (abs(vp) + dv) * dt * dt * dw / 2 <= a * dt * dt - d0 + 1e-15
        # the box's corners and random points inside
        c = rng.uniform(size=2) if rng.uniform() < 0.5 else rng.integers(0, 2, 2).astype(float)
        v, w = lo_v + c[0] * (hi_v - lo_v), lo_w + c[1] * (hi_w - lo_w)
        worst = max(worst, second_difference_point(v, w, vp, wp, dt) / (a * dt * dt))
    assert worst <= 1.0
    assert worst > 0.5  # the box is not needlessly small
    # at the limits, turning hard, with a bound just above the steady turn's: the box's corners
    # (what the steady turn d0 leaves of the budget is nearly nothing there)
    for vmax, wmax, dt in ((1.5, 2.0, 0.05), (1.0, 3.0, 0.1)):
        a = 1.01 * steady_turn_accel(vmax, wmax, dt)
        for vp, wp in ((vmax, wmax), (-vmax, wmax), (vmax, -wmax)):
            lo_v, lo_w, hi_v, hi_w = rate_box_point(vp, wp, -vmax, -wmax, vmax, wmax, a, dt)
            for v in (lo_v, hi_v):
                for w in (lo_w, hi_w):
                    assert second_difference_point(v, w, vp, wp, dt) <= a * dt * dt


def test_rate_box_is_the_larger_of_its_two_derived_boxes():
    """rate_box_point is as large as its derivation allows, not merely sound: unclipped, its
    half-widths spend the whole budget ``B = a dt^2 (1 - RATE_BOX_ROOM) - d0`` of
    ``dt dv + (|v_p| + dv) dt^2 dw / 2 <= B``, with the even split's ``dv = B / (2 dt)`` or,
    when it allows more speed, the whole turn-rate range (mutmut's survivors: smaller boxes,
    sound but needlessly conservative)."""
    from visform.safety.filter_kernels import RATE_BOX_ROOM

    rng = np.random.default_rng(7)
    branches = [0, 0]
    for _ in range(5000):
        dt = rng.uniform(0.02, 0.1)
        vmax, wmax = rng.uniform(0.3, 2.0), rng.uniform(0.5, 3.0)
        a = steady_turn_accel(vmax, wmax, dt) * rng.uniform(1.01, 5.0)
        # a speed box that clips nothing, so that the speed's half-widths stay whole
        vp, wp = rng.uniform(-1.0, 1.0) * vmax, rng.uniform(-0.2, 0.2) * wmax
        big = 1e6
        lo_v, lo_w, hi_v, hi_w = rate_box_point(vp, wp, -big, -wmax, big, wmax, a, dt)
        dv = hi_v - vp
        assert vp - lo_v == pytest.approx(dv, rel=1e-12)
        B = a * dt * dt * (1 - RATE_BOX_ROOM) - second_difference_point(vp, wp, vp, wp, dt)
        W = 2 * wmax
        even = B / (2 * dt)
        free = (B - abs(vp) * dt * dt * W / 2) / (dt + dt * dt * W / 2)
        assert dv == pytest.approx(max(even, free), rel=1e-12)
        branches[free >= even] += 1
        if free >= even:  # the whole turn range: clipped to the actuator box
            assert (lo_w, hi_w) == (-wmax, wmax)
        else:
            dw = B / ((abs(vp) + dv) * dt * dt)
            assert hi_w == pytest.approx(min(wmax, wp + dw), rel=1e-12)
            assert lo_w == pytest.approx(max(-wmax, wp - dw), rel=1e-12)
    assert min(branches) > 300  # both derived boxes are exercised (478 and 4522 here)


def test_steady_turn_accel_is_the_held_inputs_second_difference():
    for v, w, dt in ((1.5, 2.0, 0.05), (-0.7, -1.3, 0.1), (1.0, 1e-12, 0.05), (0.0, 2.0, 0.05)):
        assert steady_turn_accel(v, w, dt) * dt**2 == pytest.approx(
            second_difference_point(v, w, v, w, dt), rel=1e-9, abs=1e-15)


@njit
def _brute_force_tightening(seed, n_accept, a_m, a_n, hf, a, b, k, dt, gamma, margin, max_j,
                            max_w):  # fmt: skip
    """One-step cases near the image border and at close range that the tightened discrete
    condition accepts (robust 0: the displacement's part), each leader then displaced by the
    contract's whole ``e`` in 64 directions around the prediction (the least ``h`` over the
    disc lies on its edge, ``barrier.disc_barrier_floor``): ``(accepted, sampled, failures,
    least h)``. Half the cases take the shield's target, from the robust barrier now (``h``
    less its drop over the disc of the unseen displacement one frame earlier, ``filter_kernels.
    _setup_one``), half the target from ``h`` itself: the promise holds for any target >= 0."""
    np.random.seed(seed)
    P = np.zeros((4, 4))
    accepted = sampled = failures = 0
    least = np.inf
    while accepted < n_accept:
        sampled += 1
        rm = np.random.uniform(-1.0, 1.0)
        rn = np.random.uniform(-1.0, -0.3)  # -1: the image's bottom edge, the closest range
        x = a_n * hf / (-rn * b)
        y = -rm * a * x / a_m
        h = barrier_point(-a_m * y / x, -a_n * hf / x, a, b, k)
        if h < 0.0:
            continue
        j = float(np.random.randint(1, max_j + 1))
        w_age = float(np.random.randint(0, max_w + 1))
        known = np.random.uniform(0.0, 1.0) < 0.8
        acc = 10.0 if np.random.uniform(0.0, 1.0) < 0.5 else 1.0  # following / scripted leader
        e = unseen_displacement(j, w_age, known, acc, 1.5, dt)
        if np.random.uniform(0.0, 1.0) < 0.5:
            e_now = unseen_displacement(j - 1.0, w_age, known, acc, 1.5, dt)
            h = h - displacement_drop(h, x, y, e_now, a_m, a_n, hf, a, b, k)
        target = discrete_target_point(h, gamma, dt, margin)
        wx, wy = np.random.uniform(-1.5, 1.5), np.random.uniform(-1.5, 1.5)
        v, om = np.random.uniform(-1.5, 1.5), np.random.uniform(-2.0, 2.0)
        T = step_terms(v, om, dt)
        g, _ = discrete_condition_terms(x, y, wx, wy, target, a_m, a_n, hf, a, b, k, dt, P, e,
                                        0.0, T)  # fmt: skip
        if not g >= 0.0:
            continue
        accepted += 1
        nx, ny = predict_terms(x, y, wx, wy, dt, T)
        for q in range(64):
            t = 2.0 * np.pi * q / 64.0
            px, py = nx + e * np.cos(t), ny + e * np.sin(t)
            hq = barrier_point(-a_m * py / px, -a_n * hf / px, a, b, k) if px > 0 else -np.inf
            least = min(least, hq)
            if hq < 0.0:
                failures += 1
                break
    return accepted, sampled, failures, least


@pytest.mark.slow
def test_tightening_is_a_bound_on_100000_accepted_border_steps():
    # issue 23: the first-order tightening 1.5 e |grad h| let 33-58 of ~390,000 such steps end
    # with h < 0 (j up to 10, velocity estimates 10 frames old, following leaders). j up to
    # 1 + max delay (4) + missed frames (5); velocity estimates up to 10 frames old
    cfg = load_scenario("paper_single")
    i = cfg.camera.intrinsics()
    opt = cfg.shield
    accepted, sampled, failures, least = _brute_force_tightening(
        23, 100_000, i.a_m, i.a_n, i.feature_height, i.a, i.b, cfg.barrier.k, cfg.drive().dt,
        opt.cbf_rate, opt.margin, 10, 10)  # fmt: skip
    assert accepted == 100_000 and sampled > accepted
    assert failures == 0 and least >= 0.0


def test_issue_23_example_state_is_no_longer_accepted_or_stays_inside():
    # r = (0.4709, 0.2756), leader velocity estimate (0.934, 0.118), follower input
    # (-1.417, 0.072), e = 0.1375: the first-order check accepted (g = +0.0157) and the allowed
    # displacement gave h = -0.173
    cfg = load_scenario("paper_single")
    i = cfg.camera.intrinsics()
    cam = (i.a_m, i.a_n, i.feature_height, i.a, i.b)
    k, dt = cfg.barrier.k, cfg.drive().dt
    x, y, wx, wy, v, om, e = 0.4709, 0.2756, 0.934, 0.118, -1.417, 0.072, 0.1375
    h = barrier_point(-i.a_m * y / x, -i.a_n * i.feature_height / x, i.a, i.b, k)
    target = discrete_target_point(h, cfg.shield.cbf_rate, dt, cfg.shield.margin)
    T = step_terms(v, om, dt)
    g, _ = discrete_condition_terms(x, y, wx, wy, target, *cam, k, dt, np.zeros((4, 4)), e, 0.0,
                                    T)  # fmt: skip
    nx, ny = predict_terms(x, y, wx, wy, dt, T)
    t = np.linspace(0, 2 * np.pi, 721)
    px, py = nx + e * np.cos(t), ny + e * np.sin(t)
    least = np.min(1 - (i.a_m * py / px / i.a) ** k - (i.a_n * i.feature_height / px / i.b) ** k)
    assert least < 0.0  # the allowed displacement does leave the image
    assert g < 0.0  # so the bound rejects the step
