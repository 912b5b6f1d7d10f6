"""The nominal controller, eq. (14) on the distance-based law of ref. [9], and the
NominalController policy that runs it from camera measurements only."""

from __future__ import annotations

import numpy as np
import pytest

import visform_env
from visform.baselines.nominal import NominalController, nominal_input
from visform_env.scenario import load_scenario

# --------------------------------------------------------------------------- eq. (14)


def test_one_leader_by_hand():
    # f = K (||r||^2 - d^2) r = 0.5 (10 - 7.84) (3, 1) = (3.24, 1.08); u = (f_x, f_y)
    r = np.array([[3.0, 1.0], [0.0, 0.0]])
    u = nominal_input(r, np.array([2.8, 0.0]), np.array([True, False]), 0.5)
    np.testing.assert_allclose(u, [3.24, 1.08], atol=1e-12)


def test_two_leaders_by_hand():
    r = np.array([[3.0, 1.0], [1.5, -1.0]])
    d = np.array([2.8, 2.1])
    # leader 2: 0.5 (3.25 - 4.41) (1.5, -1) = (-0.87, 0.58)
    u = nominal_input(r, d, np.array([True, True]), 0.5)
    np.testing.assert_allclose(u, [3.24 - 0.87, 1.08 + 0.58], atol=1e-12)
    # a gain scales it linearly
    np.testing.assert_allclose(nominal_input(r, d, np.array([True, True]), 1.5), 3 * u)


def test_empty_or_untracked_slots_are_ignored():
    r = np.array([[3.0, 1.0], [-45.0, 123.0]])
    u = nominal_input(r, np.array([2.8, 7.0]), np.array([True, False]), 0.5)
    np.testing.assert_allclose(u, [3.24, 1.08], atol=1e-12)
    # nothing tracked: stand still
    u0 = nominal_input(r * 0 + 1, np.array([2.8, 7.0]), np.array([False, False]), 0.5)
    np.testing.assert_array_equal(u0, [0.0, 0.0])


def test_masked_slot_holding_nan_does_not_leak():
    r = np.array([[3.0, 1.0], [np.nan, np.nan]])
    w = np.array([[0.2, -0.1], [np.nan, np.nan]])
    u = nominal_input(r, np.array([2.8, 2.1]), np.array([True, False]), 0.5, w)
    clean = nominal_input(
        np.nan_to_num(r), np.array([2.8, 2.1]), np.array([True, False]), 0.5, np.nan_to_num(w)
    )
    assert np.all(np.isfinite(u))
    np.testing.assert_allclose(u, clean, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 0.7, -1.2, 3.0])
def test_zero_input_at_the_desired_distance(angle):
    d = np.array([2.8, 2.1])
    r = np.stack(
        [
            d[0] * np.array([np.cos(angle), np.sin(angle)]),
            d[1] * np.array([np.cos(-angle), np.sin(-angle)]),
        ]
    )
    u = nominal_input(r, d, np.array([True, True]), 0.5)
    np.testing.assert_allclose(u, 0.0, atol=1e-12)
    # too far: drive towards the leader; too close: away from it
    far = nominal_input(np.array([[4.0, 0.0], [0, 0]]), d, np.array([True, False]), 0.5)
    near = nominal_input(np.array([[1.0, 0.0], [0, 0]]), d, np.array([True, False]), 0.5)
    assert far[0] > 0 > near[0]


def test_feedforward_adds_the_mean_cancelling_input():
    """Per leader the input with M(r) u_ff = -w (omega_ff = w_y / x, v_ff = w_x + y omega_ff),
    averaged over the tracked leaders."""
    r = np.array([[3.0, 1.0], [1.5, -1.0]])
    d = np.array([2.8, 2.1])
    w = np.array([[0.2, -0.1], [0.4, 0.3]])

    def ff(ri, wi):
        om = wi[1] / ri[0]
        return np.array([wi[0] + ri[1] * om, om])

    both = np.array([True, True])
    base = nominal_input(r, d, both, 0.5)
    expected = base + 0.5 * (ff(r[0], w[0]) + ff(r[1], w[1]))
    np.testing.assert_allclose(nominal_input(r, d, both, 0.5, w), expected, atol=1e-12)
    one = np.array([True, False])
    np.testing.assert_allclose(
        nominal_input(r, d, one, 0.5, w),
        nominal_input(r, d, one, 0.5) + ff(r[0], w[0]),
        atol=1e-12,
    )
    # no leader tracked: no feed-forward either (and no division by zero)
    none = np.array([False, False])
    np.testing.assert_array_equal(nominal_input(r, d, none, 0.5, w), [0.0, 0.0])


def test_nominal_input_broadcasts():
    rng = np.random.default_rng(0)
    r = rng.normal(size=(4, 3, 2, 2))
    d = rng.uniform(1, 3, size=(4, 3, 2))
    mask = rng.random((4, 3, 2)) < 0.7
    u = nominal_input(r, d, mask, 0.5)
    assert u.shape == (4, 3, 2)
    np.testing.assert_allclose(u[2, 1], nominal_input(r[2, 1], d[2, 1], mask[2, 1], 0.5))


# --------------------------------------------------------------------------- the policy


def test_controller_first_action_is_eq14_on_the_true_geometry():
    env = visform_env.parallel_env("paper_triangle")
    obs, _ = env.reset(seed=0)
    pol = NominalController.for_env(env)
    act = pol.act(obs)
    core, s = env.core, env.state_
    u = nominal_input(s.rel_body[0], core.slot_distance, core.slot_mask, env.config.controller.gain)
    expected = np.clip(core.input_to_action(u), -1, 1)
    for i, agent in enumerate(env.possible_agents):
        assert act[agent].dtype == np.float32 and act[agent].shape == (2,)
        np.testing.assert_allclose(act[agent], expected[i], atol=1e-4)


def _shifted(scenario: str, dx: float, dy: float):
    """The same scene translated by (dx, dy) in the world."""
    cfg = load_scenario(scenario)
    poses = {n: [p[0] + dx, p[1] + dy, p[2]] for n, p in cfg.initial.poses}
    cx, cy = cfg.leader.center
    return load_scenario(cfg, leader={"center": [cx + dx, cy + dy]}, initial={"poses": poses})


def test_controller_uses_only_observations():
    """Two worlds that differ by a translation give the followers the same images; the
    controller, which never sees a world pose, acts the same in both."""
    env_a = visform_env.parallel_env("paper_triangle")
    env_b = visform_env.parallel_env(_shifted("paper_triangle", 12.0, -7.0))
    obs_a, _ = env_a.reset(seed=0)
    obs_b, _ = env_b.reset(seed=0)
    assert not np.allclose(env_a.state_.poses, env_b.state_.poses)
    pol_a, pol_b = NominalController.for_env(env_a), NominalController.for_env(env_b)
    for _ in range(150):
        for a in env_a.agents:
            np.testing.assert_allclose(obs_a[a], obs_b[a], atol=1e-5)
        act_a, act_b = pol_a.act(obs_a), pol_b.act(obs_b)
        for a in env_a.agents:
            np.testing.assert_allclose(act_a[a], act_b[a], atol=1e-4)
        obs_a, *_ = env_a.step(act_a)
        obs_b, *_ = env_b.step(act_a)  # same actions: any difference would be the world's


def test_controller_ignores_env_state_after_reset():
    """Garbage in the env's world state, identical observations: identical actions."""
    env = visform_env.parallel_env("paper_single")
    obs, _ = env.reset(seed=0)
    ref = NominalController.for_env(env).act(obs)
    env.state_.poses[:] = np.nan
    env.state_.rel_body[:] = 1e9
    got = NominalController.for_env(env).act(obs)
    for a in ref:
        np.testing.assert_array_equal(ref[a], got[a])


def test_feedforward_option_changes_the_actions_on_a_moving_leader():
    env = visform_env.parallel_env("paper_single")
    obs, _ = env.reset(seed=0)
    plain = NominalController.for_env(env)
    ff = NominalController.for_env(env, feedforward=True)
    assert ff.feedforward and not plain.feedforward
    differs = False
    for _ in range(100):  # the first steps saturate both alike
        a, b = plain.act(obs), ff.act(obs)
        differs |= not np.allclose(a["R2"], b["R2"])
        obs, *_ = env.step(a)
    assert differs


def test_controller_config_defaults_and_bad_gain():
    cfg = load_scenario("paper_single", controller={"gain": 0.8, "feedforward": True})
    pol = NominalController(cfg, ["R2"])
    assert pol.gain == 0.8 and pol.feedforward is True
    with pytest.raises(ValueError, match="gain"):
        NominalController(cfg, ["R2"], gain=-1.0)
    with pytest.raises(ValueError, match="gain"):
        NominalController(cfg, ["R2"], gain=float("nan"))


def test_controller_reset_forgets_tracks():
    """After reset() the controller acts as a fresh one: with the Kalman tracker and the
    feed-forward its actions depend on the track, so stale tracks would show (with the default
    estimator the first actions saturate and could not tell)."""
    env = visform_env.parallel_env(
        "paper_single", overrides={"estimator.method": "kalman", "controller.feedforward": True}
    )
    pol = NominalController.for_env(env)

    def episode_start(n=20):
        obs, _ = env.reset(seed=0)
        acts = []
        for _ in range(n):
            act = pol.act(obs)
            acts.append(act["R2"])
            obs, *_ = env.step(act)
        return np.array(acts)

    first = episode_start()
    pol.reset()
    np.testing.assert_array_equal(episode_start(), first)


@pytest.mark.parametrize("angle", [0.3, -0.5])
def test_feedforward_holds_the_relative_position_at_the_desired_distance(angle):
    """At the desired distance f = 0; the feed-forward alone must cancel the leader's motion
    seen in F_i: r' = M(r) u + w = 0 (docs/design.md, relative kinematics)."""
    d = 2.8
    r = np.array([[d * np.cos(angle), d * np.sin(angle)], [0.0, 0.0]])
    w = np.array([[0.6, 0.5], [0.0, 0.0]])
    u = nominal_input(r, np.array([d, 0.0]), np.array([True, False]), 0.5, w)
    x, y = r[0]
    M = np.array([[-1.0, y], [0.0, -x]])
    np.testing.assert_allclose(M @ u + w[0], 0.0, atol=1e-9)


def test_feedforward_reduces_the_steady_state_error():
    from visform.baselines.rollout import episode_metrics, rollout

    errs = {}
    for ff in (False, True):
        cfg = load_scenario("paper_single", {"controller.feedforward": ff})
        rec = rollout(cfg, NominalController.for_env, [0], shield=True)
        errs[ff] = episode_metrics(rec)["final_formation_error"]
    assert errs[True] < 0.5 * errs[False]
