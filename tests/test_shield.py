"""``SafetyShield``, the PettingZoo wrapper around the safety filter: API compliance, spaces,
the infos it adds, out-of-view reporting and its handling of bad options and actions."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo import ParallelEnv
from pettingzoo.utils import parallel_to_aec

import visform_env
from visform.baselines.nominal import NominalController
from visform.safety.qp import QPStatus
from visform.safety.shield import SafetyShield
from visform_env.config import ConfigError
from visform_env.scenario import load_scenario

INFO_KEYS = {
    "shield_active",
    "action_nominal",
    "action_safe",
    "shield_delta",
    "qp_status",
    "slack",
    "shield_rows",
    "leaders_out_of_view",
    "barrier_estimate",
    "barrier_predicted",
}


# --------------------------------------------------------------------------- API


@pytest.mark.parametrize("scenario", ["paper_single", "paper_triangle"])
def test_parallel_api_test(pz_test, scenario):
    pz_test.parallel_api_test(SafetyShield(visform_env.parallel_env(scenario)), num_cycles=100)


@pytest.mark.parametrize("scenario", ["paper_single", "paper_triangle"])
def test_aec_api_test_of_the_wrapped_env(pz_test, scenario):
    env = parallel_to_aec(SafetyShield(visform_env.parallel_env(scenario)))
    with warnings.catch_warnings():
        # api_test recommends names like "player_0"; the paper names robots R1..RN
        warnings.filterwarnings("ignore", message="We recommend agents", category=UserWarning)
        pz_test.api_test(env, num_cycles=50)


def test_keeps_the_env_spaces_and_agents():
    base = visform_env.parallel_env("paper_triangle")
    env = SafetyShield(base)
    assert env.unwrapped is base
    assert env.possible_agents == base.possible_agents
    for a in base.possible_agents:
        assert env.observation_space(a) is base.observation_space(a)
        assert env.action_space(a) is base.action_space(a)
    assert env.metadata == base.metadata
    obs, infos = env.reset(seed=0)
    assert env.agents == base.agents == ["R2", "R3"]
    for a in env.agents:
        assert env.observation_space(a).contains(obs[a])


def test_reset_is_seeded_and_infos_match_the_env():
    env = SafetyShield(visform_env.parallel_env("paper_single", noise={"pixel_std": 1.0}))
    runs = []
    for _ in range(2):
        obs, infos = env.reset(seed=3)
        assert set(infos["R2"]) >= {"barrier", "formation_error", "visible", "leaders", "pose"}
        pol = NominalController.for_env(env)
        traj = []
        for _ in range(20):
            obs, _, _, _, infos = env.step(pol.act(obs))
            traj.append(infos["R2"]["action_safe"])
        runs.append(np.array(traj))
    np.testing.assert_array_equal(runs[0], runs[1])


# --------------------------------------------------------------------------- infos


def test_infos_describe_the_correction():
    env = SafetyShield(visform_env.parallel_env("paper_triangle"))
    base = env.unwrapped
    obs, _ = env.reset(seed=0)
    pol = NominalController.for_env(env)
    rng = np.random.default_rng(0)
    seen_active = seen_idle = False
    for k in range(120):
        proposal = pol.act(obs)
        if k % 3 == 0:  # sometimes propose something reckless, beyond the action range too
            proposal = {a: rng.uniform(-1.5, 1.5, 2).astype(np.float32) for a in env.agents}
        barrier_before = {a: base.state_.barrier[0, base.agent_index[a]].copy() for a in env.agents}
        obs, _, _, _, infos = env.step(proposal)
        for a, info in infos.items():
            i = base.agent_index[a]
            assert INFO_KEYS <= set(info)
            n_leaders = len(info["leaders"])
            # the proposal, clipped to the action range, and what the env applied
            np.testing.assert_allclose(
                info["action_nominal"], np.clip(proposal[a], -1, 1), atol=1e-6
            )
            assert info["action_safe"].dtype == np.float32
            u_applied = base.state_.u_last[0, i]
            np.testing.assert_allclose(
                base.core.action_to_input(info["action_safe"].astype(np.float64)),
                u_applied,
                atol=1e-12,
            )
            # shield_delta = ||u* - u_hat|| in physical units (m/s, rad/s)
            u_hat = base.core.action_to_input(np.clip(proposal[a], -1, 1).astype(np.float64))
            assert info["shield_delta"] == pytest.approx(
                np.linalg.norm(u_applied - u_hat), abs=1e-5
            )
            assert info["qp_status"] in {int(s) for s in QPStatus}
            assert isinstance(info["qp_status"], int)
            assert info["shield_active"] == (
                info["shield_delta"] > 1e-9 or info["qp_status"] != QPStatus.OPTIMAL
            )
            assert info["slack"].shape == (n_leaders,) and np.all(info["slack"] >= 0)
            assert info["barrier_estimate"].shape == info["barrier_predicted"].shape == (n_leaders,)
            assert info["shield_rows"].dtype == info["leaders_out_of_view"].dtype == bool
            assert info["shield_rows"].shape == info["leaders_out_of_view"].shape == (n_leaders,)
            np.testing.assert_array_equal(info["shield_rows"], ~info["leaders_out_of_view"])
            # noise-free camera: every leader in view gives a row, with the true h as estimate
            slot_mask = base.core.slot_mask[i]
            assert info["shield_rows"].all()
            np.testing.assert_allclose(
                info["barrier_estimate"], barrier_before[a][slot_mask], atol=1e-4
            )
            # once the leader's velocity is known (second frame on), the one-step prediction
            # matches what happened up to the leaders' change of velocity over a step
            if k >= 1:
                np.testing.assert_allclose(info["barrier_predicted"], info["barrier"], atol=1e-2)
            seen_active |= info["shield_active"]
            seen_idle |= not info["shield_active"]
    assert seen_active and seen_idle


@pytest.mark.parametrize("recovery", [False, True])
def test_leader_out_of_view_gives_no_row_and_is_reported(recovery):
    """A camera that (almost) never detects R1, no coasting: the shield has no row for R1 and
    says so (``qp_status`` LOST, never a silent OPTIMAL); without recovery the proposal
    passes unchanged, with it R2 stops and turns left (no bearing seen yet) at the recovery
    rate."""
    env = SafetyShield(
        visform_env.parallel_env(
            "paper_single", noise={"dropout": 0.999}, estimator={"coast_frames": 0}
        ),
        recovery=recovery,
    )
    core = env.unwrapped.core
    rate = env.options.recovery_turn_rate
    recovering = core.input_to_action(np.array([0.0, rate])).astype(np.float32)
    obs, _ = env.reset(seed=0)
    assert obs["R2"][2] == 0  # not detected
    checked = 0
    for _ in range(20):
        proposal = {"R2": np.array([0.4, -0.6], dtype=np.float32)}
        was_seen = obs["R2"][2] > 0.5
        obs, _, _, _, infos = env.step(proposal)
        info = infos["R2"]
        if was_seen:
            continue
        checked += 1
        np.testing.assert_array_equal(info["shield_rows"], [False])
        np.testing.assert_array_equal(info["leaders_out_of_view"], [True])
        assert info["qp_status"] == QPStatus.LOST and info["shield_active"]
        assert info["leaders_lost"] == 1 and info["leaders_coasting"] == 0
        np.testing.assert_array_equal(info["slack"], [0.0])
        np.testing.assert_array_equal(info["barrier_estimate"], [0.0])
        if recovery:
            np.testing.assert_allclose(info["action_safe"], recovering, atol=1e-6)
            assert info["shield_delta"] > 0.0
        else:
            assert info["shield_delta"] == 0.0
            np.testing.assert_allclose(info["action_safe"], proposal["R2"], atol=1e-7)
    assert checked >= 15


def test_shield_holds_the_leader_against_a_spinning_proposal():
    """Spinning on the spot loses R1 within a second without the shield; with it, R1 stays in
    view and keeps its row throughout."""
    spin = {"R2": np.array([0.0, 1.0], dtype=np.float32)}
    bare = visform_env.parallel_env("paper_single")
    bare.reset(seed=0)
    lost_bare = 0
    for _ in range(40):
        _, _, _, _, infos = bare.step(spin)
        lost_bare += not infos["R2"]["visible"][0]
    assert lost_bare > 10

    env = SafetyShield(visform_env.parallel_env("paper_single"))
    env.reset(seed=0)
    for _ in range(40):
        _, _, _, _, infos = env.step(spin)
        info = infos["R2"]
        assert info["visible"][0] and info["barrier"][0] >= 0
        np.testing.assert_array_equal(info["shield_rows"], [True])
        np.testing.assert_array_equal(info["leaders_out_of_view"], [False])
        assert info["qp_status"] == QPStatus.OPTIMAL


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("options", "field"),
    [
        ({"cbf_rate": 0}, "cbf_rate"),
        ({"cbf_rate": -1.0}, "cbf_rate"),
        ({"cbf_rate": float("nan")}, "cbf_rate"),
        ({"margin": -0.1}, "margin"),
        ({"margin": 1.0}, "margin"),
        ({"condition": "sometimes"}, "condition"),
        ({"iterations": 0}, "iterations"),
        ({"observe": "telepathy"}, "observe"),
        ({"robust": -1.0}, "robust"),
        ({"slack_weight": 0.0}, "slack_weight"),
        ({"solver": "nope"}, "solver"),
        ({"solver": ""}, "solver"),
        ({"gamma_typo": 1.0}, "gamma_typo"),
    ],
)
def test_bad_options_raise_naming_the_field(options, field):
    with pytest.raises(ValueError, match=field):
        SafetyShield(visform_env.parallel_env("paper_single"), **options)


def test_unknown_option_lists_the_valid_ones():
    with pytest.raises(ValueError, match="unknown option") as exc:
        SafetyShield(visform_env.parallel_env("paper_single"), alpha=1.0)
    for name in ("cbf_rate", "margin", "condition", "solver", "observe"):
        assert name in str(exc.value)


def test_bad_shield_section_in_the_scenario_raises():
    with pytest.raises(ConfigError, match="shield.cbf_rate"):
        visform_env.parallel_env("paper_single", shield={"cbf_rate": 0.0})
    with pytest.raises(ConfigError, match="shield.margin"):
        load_scenario("paper_single", {"shield.margin": -0.1})


@pytest.mark.parametrize("k", [3, 5, 0, -2, 2.0, True])
def test_odd_or_bad_barrier_k_via_override_raises(k):
    with pytest.raises(ConfigError, match="barrier.k"):
        load_scenario("paper_single", {"barrier.k": k})
    with pytest.raises(ConfigError, match="barrier.k"):
        visform_env.parallel_env("paper_triangle", barrier={"k": k})


def test_wraps_only_visform_envs():
    class Other(ParallelEnv):
        possible_agents = ["a"]

        @property
        def unwrapped(self):
            return self

    with pytest.raises(TypeError, match="visform"):
        SafetyShield(Other())


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, np.inf], [-np.inf, 1.0]])
def test_non_finite_action_is_rejected_naming_the_agent(bad):
    env = SafetyShield(visform_env.parallel_env("paper_triangle"))
    env.reset(seed=0)
    actions = {"R2": np.zeros(2, np.float32), "R3": np.array(bad, dtype=np.float32)}
    with pytest.raises(ValueError, match="R3") as exc:
        env.step(actions)
    assert "finite" in str(exc.value)
    # nothing was applied
    assert env.unwrapped.state_.steps[0] == 0


def test_bad_action_shapes_and_agents_are_rejected():
    env = SafetyShield(visform_env.parallel_env("paper_triangle"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="R2"):
        env.step({"R2": np.zeros(3), "R3": np.zeros(2)})
    with pytest.raises(ValueError, match="R3"):
        env.step({"R2": np.zeros(2)})
    with pytest.raises(ValueError, match="R9"):
        env.step({"R2": np.zeros(2), "R3": np.zeros(2), "R9": np.zeros(2)})
    with pytest.raises(TypeError):
        env.step([np.zeros(2), np.zeros(2)])


def test_step_before_reset_and_after_the_end():
    env = SafetyShield(visform_env.parallel_env("paper_single", max_cycles=3))
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"R2": np.zeros(2)})
    env.reset(seed=0)
    for _ in range(3):
        _, _, terms, truncs, _ = env.step({"R2": np.zeros(2)})
    assert truncs["R2"] and not env.agents
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"R2": np.zeros(2)})
    env.reset(seed=0)
    assert env.agents == ["R2"]


def test_options_override_the_scenario_section():
    cfg = load_scenario("paper_single", shield={"cbf_rate": 3.0, "margin": 0.1})
    env = SafetyShield(visform_env.parallel_env(cfg), margin=0.02)
    assert env.options.cbf_rate == 3.0 and env.options.margin == 0.02
    assert env.filter.options is env.options
