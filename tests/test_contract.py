"""The shield's contract (issue 11): its assumptions as validated fields, leaders bounded,
lost tracks reported and recovered, innovations beyond the contract flagged, the stress grid."""

from __future__ import annotations

import math

import numpy as np
import pytest

import visform_env
from visform.baselines.nominal import NominalController
from visform.baselines.rollout import contract_violations, episode_metrics, rollout
from visform.safety.filter import SafetyFilter
from visform.safety.qp import QPStatus
from visform.safety.shield import SafetyShield
from visform_env.config import ConfigError, LeaderConfig
from visform_env.contract import station_keeping_accel
from visform_env.scenario import load_scenario
from visform_env.trajectories import leader_state, trajectory_bounds

# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("sets", "field"),
    [
        ({"contract.leader_accel": -1.0}, "contract.leader_accel"),
        ({"contract.leader_speed": math.inf}, "contract.leader_speed"),
        # dropped (issue 23: no bound read it): an old file setting it is refused naming it
        ({"contract.leader_turn_rate": 1.0}, "contract.leader_turn_rate: dropped"),
        ({"contract.pixel_std": -0.5}, "contract.pixel_std"),
        ({"contract.delay_frames": -1}, "contract.delay_frames"),
        ({"contract.missed_frames": 2.5}, "contract.missed_frames"),
        ({"contract.focal_scale_min": 0.0}, "contract.focal_scale_min"),
        ({"contract.focal_scale_min": 1.1, "contract.focal_scale_max": 0.9},
         "contract.focal_scale_min"),
        ({"contract.max_dt": 0.0}, "contract.max_dt"),
        # inconsistent with the scenario it belongs to
        ({"leader.speed": 1.6}, "contract.leader_speed"),
        ({"leader.speed": 1.5, "leader.radius": 1.0}, "contract.leader_accel"),
        ({"noise.pixel_std": 1.0, "contract.pixel_std": 0.5}, "contract.pixel_std"),
        ({"noise.delay_frames": 2, "contract.delay_frames": 1}, "contract.delay_frames"),
        ({"contract.missed_frames": 6}, "contract.missed_frames"),
        ({"noise.focal_scale": 0.8, "contract.focal_scale_min": 0.9}, "contract.focal_scale_min"),
        ({"episode.dt": 0.2}, "contract.max_dt"),
        ({"leader.trajectory": "waypoints", "leader.waypoints": [[0, 0], [5, 0], [5, 5]]},
         "contract.leader_accel"),  # sharp corners: an unbounded acceleration
        # a following leaders' bound the shield cannot enforce (issue 23): below the steady
        # turn at the robots' limits (3.0 m/s^2) plus twice the leader's acceleration (2.0)
        ({"shield.follower_leader_accel": 4.9}, "shield.follower_leader_accel"),
        ({"contract.leader_accel": 3.6, "shield.follower_leader_accel": 10.0},
         "shield.follower_leader_accel"),
        ({"robot.v_max": 5.0, "shield.follower_leader_accel": 10.0},
         "shield.follower_leader_accel"),
    ],  # fmt: skip
)
def test_bad_contract_fails_naming_the_field_before_any_step(sets, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_scenario("paper_triangle", sets)


def test_unenforceable_following_bound_names_every_field_it_depends_on():
    """A following leaders' bound below what keeping station needs (issue 23, "Bad input"):
    refused before any step, the message naming the bound and the fields that set the floor
    (the robots' speed and turn limits, the leader's acceleration) with their values."""
    with pytest.raises(ConfigError) as err:
        load_scenario("paper_triangle", {"shield.follower_leader_accel": 4.9})
    msg = str(err.value)
    for name in ("shield.follower_leader_accel", "robot.v_max/v_min = 1.5/-1.5",
                 "robot.omega_max = 2.0", "contract.leader_accel = 1.0", ">= 4.998"):  # fmt: skip
        assert name in msg, (name, msg)


def test_unset_following_bound_is_the_delays_default_and_always_enforceable():
    """``shield.follower_leader_accel`` unset (issue 23): 10 m/s^2 without delay, scaled by
    ``2 / (j0 (j0 + 1))``, ``j0 = 1 + delay``, so that a following leader's unseen displacement
    over the shortest horizon stays that of 10 m/s^2 at one frame, never below station
    keeping's floor; the contract's, the filter's and the rate box's bound; a set one kept."""
    from visform.safety.filter import SafetyFilter
    from visform_env.contract import (
        FOLLOWER_LEADER_ACCEL,
        default_follower_leader_accel,
        follower_leader_bound,
        station_keeping_accel,
    )

    cfg = load_scenario("paper_triangle")
    assert cfg.shield.follower_leader_accel is None
    need = station_keeping_accel(cfg)
    assert cfg.resolved_contract.follower_leader_accel == FOLLOWER_LEADER_ACCEL == 10.0
    for d, want in ((1, max(need, 10.0 / 3)), (2, max(need, 10.0 / 6)), (4, need)):
        c = load_scenario("paper_triangle", {"noise.delay_frames": d})
        assert c.resolved_contract.follower_leader_accel == want == default_follower_leader_accel(
            c, d)  # fmt: skip
        assert SafetyFilter(c, (1, 2)).follower_leader_accel == want
    # the contract's own delay decides, not the simulated one
    c = load_scenario("paper_triangle", {"contract.delay_frames": 2})
    assert c.resolved_contract.follower_leader_accel == need
    # where the robots or the leader need more, the floor: never a bound the shield refuses
    hard = load_scenario("paper_triangle", {"contract.leader_accel": 3.6, "robot.v_max": 2.0})
    assert hard.resolved_contract.follower_leader_accel == station_keeping_accel(hard) > 10.0
    # a set bound is kept, by the contract and by a filter given other options
    c = load_scenario("paper_triangle", {"noise.delay_frames": 4,
                                         "shield.follower_leader_accel": 10.0})  # fmt: skip
    assert c.resolved_contract.follower_leader_accel == 10.0
    assert follower_leader_bound(cfg, load_scenario(cfg, {"shield.follower_leader_accel": 7.0})
                                 .shield) == 7.0  # fmt: skip
    assert follower_leader_bound(cfg, load_scenario(cfg, {"shield.follower_leader_accel": 0.0})
                                 .shield) == 0.0  # fmt: skip


def test_default_contract_covers_every_bundled_scenario():
    for name in visform_env.list_scenarios():
        c = load_scenario(name).resolved_contract
        speed, accel, _ = trajectory_bounds(load_scenario(name).leader)
        assert speed <= c.leader_speed and accel <= c.leader_accel
    # a stated bound the scenario's own camera stays within is kept
    c = load_scenario("paper_triangle", {"noise.pixel_std": 0.5, "contract.pixel_std": 1.0,
                                         "noise.delay_frames": 1}).resolved_contract  # fmt: skip
    assert (c.pixel_std, c.delay_frames, c.missed_frames) == (1.0, 1, 5)


# --------------------------------------------------------------------------- trajectories

ROUNDED = LeaderConfig(trajectory="waypoints", speed=0.8, turn_rate=1.2,
                       waypoints=((0.0, 0.0), (6.0, 0.0), (6.0, 5.0), (0.0, 5.0)))  # fmt: skip


@pytest.mark.parametrize("loop", [True, False])
def test_rounded_waypoints_keep_speed_and_acceleration_bounded(loop):
    cfg = LeaderConfig(**{**ROUNDED.__dict__, "loop": loop})
    dt = 1e-3
    t = np.arange(0.0, 60.0, dt)
    pos, heading, vel = leader_state(cfg, t)
    speed, accel, turn = trajectory_bounds(cfg)
    assert speed == 0.8 and accel == pytest.approx(0.8 * 1.2) and turn == 1.2
    assert np.max(np.hypot(*np.diff(pos, axis=0).T)) <= 0.8 * dt * (1 + 1e-9)  # continuous
    a = np.hypot(*(np.diff(vel, axis=0) / dt).T)
    assert a.max() <= accel * 1.01
    # the velocity is the time derivative of the position, corners included
    np.testing.assert_allclose(np.diff(pos, axis=0) / dt, 0.5 * (vel[1:] + vel[:-1]), atol=2e-3)
    if not loop:  # brakes to a stop at the last point, and stays there
        np.testing.assert_allclose(pos[-1], [0.0, 5.0], atol=1e-9)
        np.testing.assert_array_equal(vel[-1], 0.0)


def test_corner_arcs_that_do_not_fit_fail_naming_turn_rate():
    with pytest.raises(ConfigError, match=r"leader\.turn_rate"):
        LeaderConfig(**{**ROUNDED.__dict__, "turn_rate": 0.05})


def test_figure_eight_bounds_match_finite_differences():
    cfg = load_scenario("random_triangle").leader
    speed, accel, turn = trajectory_bounds(cfg)
    dt = 1e-3
    _, heading, vel = leader_state(cfg, np.arange(0.0, 100.0, dt))
    assert np.hypot(*vel.T).max() == pytest.approx(speed, rel=1e-4)
    assert np.hypot(*(np.diff(vel, axis=0) / dt).T).max() == pytest.approx(accel, rel=1e-3)
    dh = np.abs(np.angle(np.exp(1j * np.diff(heading)))) / dt
    assert dh.max() == pytest.approx(turn, rel=1e-3)


# --------------------------------------------------------------------------- issue 11's cases


def _nominal(cfg, seeds):
    return rollout(cfg, NominalController.for_env, seeds, shield=True)


def _min_h_with_rows(rec, b):
    n = int(rec.length[b])
    h = rec.barrier[1 : n + 1, b]
    return float(h[rec.rows[:n, b]].min())


def test_fast_leader_keeps_h_nonnegative():
    """Issue 11, case 1: R1 at 1.5 m/s; the two-frame estimate's lag on the turning leader is
    inside the bound on its acceleration (min true h was -0.0015 at step 0.3 s)."""
    rec = _nominal(load_scenario("paper_triangle", {"leader.speed": 1.5}), [0])
    assert contract_violations(rec, 0).sum() == 0
    assert rec.barrier[:, 0][:, rec.slot_mask].min() > 0.05


def test_dropout_half_is_never_silent_and_recovers():
    """Issue 11, case 2: half the frames dropped. Rows coast on dead reckoning, a leader missed
    for longer than the contract covers is LOST (never a silent OPTIMAL), the follower turns
    back to it and reacquires it; no feasible step within the contract loses a leader."""
    rec = _nominal(load_scenario("paper_triangle", {"noise.dropout": 0.5}), [0, 2, 3])
    for b in range(3):
        m = episode_metrics(rec, b)
        assert m["contract_violations"] == 0 and m["coasting_steps"] > 100
        assert m["min_barrier"] > 0.0  # R1 was lost from view in 5 of 6 seeds before
        lost = rec.lost[: m["steps"], b]
        assert np.all(rec.status[: m["steps"], b][lost.any(-1)] != QPStatus.OPTIMAL)
        assert m["max_time_to_reacquire"] < 1.0


def test_combined_faults_keep_rows_safe():
    """Issue 11, case 3: 1 px noise with rounding, 20% dropout, 2 frames delay, focal 0.9;
    seed 1 reached h = -18.5 before; the delay now widens the unseen displacement."""
    cfg = load_scenario("paper_triangle", {"noise.pixel_std": 1.0, "noise.round_pixels": True,
                                           "noise.dropout": 0.2, "noise.delay_frames": 2,
                                           "noise.focal_scale": 0.9})  # fmt: skip
    rec = _nominal(cfg, [1])
    assert contract_violations(rec, 0).sum() == 0
    assert _min_h_with_rows(rec, 0) > 0.0


# --------------------------------------------------------------------------- statuses


def test_shield_infos_carry_the_counts_from_reset_on():
    env = SafetyShield(visform_env.parallel_env("paper_triangle", noise={"dropout": 0.5}))
    _, infos = env.reset(seed=0)
    keys = ("leaders_coasting", "leaders_lost", "assumption_violated")
    for info in infos.values():
        assert all(info[k] == 0 for k in keys)
    policy = NominalController.for_env(env)
    obs, infos = env.reset(seed=0)
    seen = {"coasting": 0}
    for _ in range(100):
        obs, _, _, _, infos = env.step(policy.act(obs))
        for info in infos.values():
            assert all(isinstance(info[k], int) for k in keys)
            if info["leaders_coasting"]:
                assert info["qp_status"] in (QPStatus.COASTING, QPStatus.LOST, QPStatus.RELAXED)
                seen["coasting"] += 1
    assert seen["coasting"] > 10


def test_lost_timeout_still_terminates_behind_the_recovering_shield():
    """A camera that never detects R1 (so the recovery never finds it) and a leader running
    off sideways: R1 leaves the true view and the episode ends ``lost_timeout`` later."""
    env = SafetyShield(visform_env.parallel_env(
        "paper_single", noise={"dropout": 0.999}, estimator={"coast_frames": 0},
        episode={"lost_timeout": 0.5},
        leader={"trajectory": "line", "start": [3.0, 0.0], "heading_deg": 90.0, "speed": 1.5},
    ), recovery_turn_rate=0.1)  # fmt: skip
    obs, _ = env.reset(seed=0)
    steps, out_of_view = 0, 0
    while env.agents:
        obs, _, terms, truncs, infos = env.step({"R2": np.zeros(2, np.float32)})
        steps += 1
        out_of_view = 0 if infos["R2"]["visible"][0] else out_of_view + 1
        assert infos["R2"]["qp_status"] == QPStatus.LOST
    assert terms["R2"] and not truncs["R2"]
    assert out_of_view == pytest.approx(0.5 / 0.05, abs=1)


def test_recovery_turns_towards_the_last_bearing():
    """R2 sees R1, then no longer detects it (no coasting): the shield stops it and turns it
    towards R1's last bearing, at most at the recovery rate."""
    cfg = load_scenario("paper_single", {"estimator.coast_frames": 0, "contract.missed_frames": 0})
    filt = SafetyFilter(cfg, (1, 1))
    env = visform_env.parallel_env(cfg)
    obs, _ = env.reset(seed=0)
    o = np.stack([obs["R2"]])[None]
    res = filt.filter(o, np.zeros((1, 1, 2)))
    assert res.status[0, 0] == QPStatus.OPTIMAL
    rel = env.unwrapped.core.ground_truth(env.unwrapped.state_)[0][0, 0, 0]
    bearing = math.atan2(rel[1], rel[0])  # R1 where R2 last saw it (it did not move)
    assert abs(bearing) > 0.05
    o_lost = o.copy()
    o_lost[..., 2] = 0.0  # R1 not detected
    res = filt.filter(o_lost, np.zeros((1, 1, 2)))
    assert res.status[0, 0] == QPStatus.LOST and res.u_safe[0, 0, 0] == 0.0
    assert np.sign(res.u_safe[0, 0, 1]) == np.sign(bearing)
    assert abs(res.u_safe[0, 0, 1]) <= cfg.shield.recovery_turn_rate


def test_a_pending_bearing_worked_out_early_gives_the_same_bits():
    """A detection leaves its leader's bearing pending until a step needs it
    (``filter_kernels._bearing_of``); ``contract_state()`` (a snapshot) works every pending one
    out first. Two shields fed the same frames and actions, one of them snapshotted every step,
    give the same inputs bit for bit, through thousands of recoveries from lost leaders
    (heavy dropout: the recovery turn reads the bearing)."""
    from visform.safety.shield import with_shield
    from visform_env.batched import BatchedFormationEnv

    envs = [with_shield(BatchedFormationEnv("paper_triangle", 64,
                                            overrides={"noise.dropout": 0.9}), True)
            for _ in range(2)]  # fmt: skip
    for env in envs:
        env.reset(seed=4)
    rng = np.random.default_rng(0)
    lost = pending = 0
    for _ in range(60):
        action = rng.uniform(-1, 1, (64, 2, 2))
        a, b = (env.step(action)[-1]["shield"] for env in envs)
        pending += int(np.isfinite(envs[1].filter._sighting[..., 0]).sum())
        envs[1].filter.contract_state()
        assert np.isnan(envs[1].filter._sighting[..., 0]).all()  # x: NaN, none pending
        lost += int(a.lost.sum())
        for field in ("u_safe", "action", "status", "barrier_pred"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert lost > 1000 and pending > 1000


def test_innovation_beyond_the_contract_is_flagged():
    """A leader that jumps 20 px between frames (far beyond what 1 m/s^2 allows) is flagged; the
    clean paper run never is."""
    rec = _nominal(load_scenario("paper_triangle"), [0])
    assert not rec.assumption_violated.any()
    cfg = load_scenario("paper_single")
    filt = SafetyFilter(cfg, (1, 1))
    env = visform_env.parallel_env(cfg)
    obs, _ = env.reset(seed=0)
    o = np.stack([obs["R2"]])[None].astype(np.float64)
    for _ in range(3):
        res = filt.filter(o, np.zeros((1, 1, 2)))
    assert not res.assumption_violated[0, 0]
    o[0, 0, 0] += 20.0 / cfg.camera.intrinsics().a  # m/a: 20 px to the side
    res = filt.filter(o, np.zeros((1, 1, 2)))
    assert res.assumption_violated[0, 0] and res.innovation[0, 0, 0] == pytest.approx(20, rel=0.05)


# --------------------------------------------------------------------------- stress


@pytest.mark.slow
def test_stress_quick_reports_no_violation(tmp_path):
    """``visform stress --quick``: issue 11's cases and a baseline behind the shield."""
    import csv

    from typer.testing import CliRunner

    from visform.cli import app
    from visform.train.stress.report import totals
    from visform.train.stress.run import COLUMNS

    res = CliRunner().invoke(app, ["stress", "--quick", "--out", str(tmp_path),
                                   "--policies", "nominal", "--policies", "random"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "violations 0" in res.output
    with open(tmp_path / "stress.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == list(COLUMNS) and len(rows) == 8
    t = totals(rows)
    assert t["violations"] == 0 and t["follower_steps"] == 8 * 120
    assert t["lost_steps"] > 0 and t["coasting_steps"] > 0  # the grid did reach those states
    md = (tmp_path / "stress.md").read_text()
    assert "visform stress --quick" in md and "**0**" in md


def test_stress_totals_count_collisions_without_rows_apart():
    """The grid's headline promises no collision only where collision rows are on: a chase
    policy on a variant without them collides (no promise), and is counted apart."""

    from visform.train.stress.report import stress_markdown, totals
    from visform.train.stress.run import COLUMNS

    base = {k: "0" for k in COLUMNS}
    base.update(variant="v", scenario="s", policy="p", seeds="1", follower_steps="10",
                steps_in_contract="10", max_time_to_reacquire="0", min_barrier="0.5",
                final_formation_error="0.1", min_separation="0.4", exceeds="", overrides="")
    rows = [{**base, "sensing": "ground_truth"},
            {**base, "sensing": "off", "collisions": "7", "min_separation": "-0.02"}]
    t = totals(rows)
    assert (t["collisions"], t["collisions_guarded"]) == (7, 0)
    assert t["min_separation_guarded"] == 0.4 and t["min_separation"] == -0.02
    md = stress_markdown(rows, "cmd")
    assert "the shield's promise): **0**" in md and "(no promise): 7" in md


@pytest.mark.slow
def test_every_variant_of_the_full_grid_starts():
    """Each variant of ``visform stress`` builds within its contract and resets (its followers
    see their leaders at the start), so the full grid runs to the end."""
    from visform.train.stress.run import plan_stress
    from visform_env.core import FormationCore

    variants = plan_stress()
    assert len(variants) >= 90
    names = {v.name for v in variants}
    assert {"fov30", "fov70", "speed1.5", "dropout0.5", "delay4", "focal0.8", "focal1.2",
            "dt0.02", "dt0.1", "combined", "waypoints1.5", "stationary0.6"} <= names  # fmt: skip
    assert any(n.startswith("shape10") for n in names) and any("border_close" in n for n in names)
    for v in variants:
        cfg = v.config()
        core = FormationCore(cfg)
        core.reset(core.new_state(2), [np.random.default_rng(0), np.random.default_rng(1)])


def test_a_stress_variant_takes_a_set_following_bound():
    """``visform stress --set shield.follower_leader_accel=...`` reaches the variant's
    contract (the loose pass that reads the leader's bounds keeps its own off) and is still
    refused below station keeping, naming the field."""
    from visform.train.stress.run import Variant

    sets = (("noise.delay_frames", 4), ("shield.follower_leader_accel", 10.0))
    assert Variant("x", "paper_triangle", sets).config().resolved_contract.follower_leader_accel \
        == 10.0  # fmt: skip
    assert Variant("x", "paper_triangle", sets[:1]).config().resolved_contract \
        .follower_leader_accel == station_keeping_accel(load_scenario("paper_triangle"))
    with pytest.raises(ConfigError, match=r"shield\.follower_leader_accel"):
        Variant("x", "paper_triangle", (("shield.follower_leader_accel", 4.9),)).config()


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["exact", "clarabel"])
def test_the_lazy_bearing_is_the_per_step_update(solver):
    """What ``contract_state()`` reports as each leader's bearing is the per-step recurrence
    the filter used to run (``atan2`` of the estimate on a step with the leader's row, turned
    by ``-omega dt`` and wrapped on every step), computed here in Python from the estimates,
    rows and inputs of each step: through episode resets, a partial ``reset(mask)`` and a
    snapshot restored mid-run, on the exact and the qpsolvers paths."""
    from visform.safety.shield import with_shield
    from visform_env.batched import BatchedFormationEnv

    B = 6 if solver == "exact" else 3
    env = with_shield(BatchedFormationEnv("paper_triangle", B, overrides={
        "noise.dropout": 0.8, "shield.solver": solver, "episode.duration": 2.0}), True)  # fmt: skip
    filt, dt = env.filter, env.env.unwrapped.config.episode.dt
    env.reset(seed=2)
    n = B * 2
    eager = np.zeros((n, 2))
    rng = np.random.default_rng(5)
    checked = 0
    for t in range(60):
        *_, terminated, truncated, info = env.step(rng.uniform(-1, 1, (B, 2, 2)))
        res = info["shield"]
        rel, rows = filt._track[0], res.rows.reshape(n, 2)
        omega = res.u_safe.reshape(n, 2)[:, 1]
        for i in range(n):
            for s in range(2):
                b = math.atan2(rel[i, s, 1], rel[i, s, 0]) if rows[i, s] else eager[i, s]
                b = b - omega[i] * dt
                eager[i, s] = math.atan2(math.sin(b), math.cos(b))
        eager[np.repeat(terminated | truncated, 2)] = 0.0  # autoreset: the filter resets too
        if t == 20:
            filt.reset(np.arange(B) % 2 == 0)
            eager[np.repeat(np.arange(B) % 2 == 0, 2)] = 0.0
        if t == 35:
            filt.set_contract_state(filt.contract_state())
        if t % 7 != 6:  # between checks the detections' bearings stay pending
            continue
        state = filt.contract_state()
        known = state["_bearing_known"]
        np.testing.assert_array_equal(state["_bearing"][known], eager[known], err_msg=f"step {t}")
        checked += int(known.sum())
    assert checked > 50
