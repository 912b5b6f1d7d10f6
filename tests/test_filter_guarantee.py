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

from baselines.registry import resolve_policy
from baselines.rollout import contract_violations, rollout
from safety.filter_kernels import second_difference_point
from safety.qp import FEASIBLE_STATUSES, QPStatus
from safety.shield import BatchedSafetyShield
from visform_env.batched import BatchedFormationEnv
from visform_env.dynamics import unicycle_step_point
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


def test_following_leader_reversal_is_out_of_contract():
    # the leader of slot 1 (robot 6, follower 5) reverses from 1.14 to -1.5 m/s in one step
    # (53 m/s^2 against shield.follower_leader_accel = 10) and leaves the image of follower 6,
    # whose QP is feasible: before the fix, status OPTIMAL, within the contract, h = -0.03
    res, h, env = replay("dense10_ppo_single_seed5.npz", 5)
    assert h[6, 1] < 0.0 and res.rows[0, 6, 1]  # the situation is the recorded one
    assert res.status[0, 6] == QPStatus.OPTIMAL
    assert res.assumption_violated[0, 6]  # the leader broke the contract on this very step
    assert kept_promise(res, h, 6)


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
    """paper_triangle behind the shield, R2 driven by ``r2_action(k)``, R3 idle: R3's flags,
    its row to R2 with a known velocity, and R2's true second differences (m), per step."""
    cfg = load_scenario("paper_triangle", {"episode.max_cycles": 120})
    f = cfg.formation_graph
    r2 = f.followers[0]
    slot = int(np.flatnonzero(f.slot_leaders[1] == r2)[0])
    env = BatchedSafetyShield(BatchedFormationEnv(cfg, 1, autoreset=False))
    env.reset(seed=0)
    pos, flagged, row = [env.unwrapped.state.poses[0, r2, :2].copy()], [], []
    for k in range(120):
        action = np.zeros((1, 2, 2))
        action[0, 0] = r2_action(k)
        *_, info = env.step(action)
        res = info["shield"]
        pos.append(env.unwrapped.state.poses[0, r2, :2].copy())
        flagged.append(bool(res.assumption_violated[0, 1]))
        row.append(bool(res.rows[0, 1, slot] and res.velocity_valid[0, 1, slot]))
    p = np.array(pos)
    second = np.r_[np.nan, np.hypot(*(p[2:] - 2 * p[1:-1] + p[:-2]).T)]  # at steps 1..
    bound = cfg.shield.follower_leader_accel * cfg.episode.dt**2
    return np.array(flagged), np.array(row), second, bound


def test_following_leader_check_flags_its_jumps_and_no_smooth_motion():
    # R2 reverses every 10 steps (2.4 m/s in one step): R3's step is flagged wherever R2's true
    # second difference exceeds the contract's bound while R3 has a row to it
    flagged, row, second, bound = run_triangle(lambda k: (0.8 if (k // 10) % 2 else -0.8, 0.0))
    jumps = (second > 1.01 * bound) & row
    assert jumps.sum() >= 5
    assert flagged[jumps].all()
    # R2 at a constant input: no flag at all (the innovation check agrees)
    flagged, row, second, bound = run_triangle(lambda k: (0.3, 0.1))
    assert row[20:].all() and not flagged[20:].any()
    assert np.nanmax(second[20:]) < bound
