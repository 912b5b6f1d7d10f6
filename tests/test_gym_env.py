"""The Gymnasium single-agent env and the registry entries (Gymnasium and PettingZoo)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pettingzoo
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import visform_env
import visform_env.scenario
from visform.safety.shield import GymSafetyShield, SafetyShield
from visform_env.gym_env import FormationGymEnv
from visform_env.registration import camel


def shielded(env, shield: bool):
    return GymSafetyShield(env) if shield else env


@pytest.mark.filterwarnings("ignore:.*is different from the unwrapped version")
@pytest.mark.parametrize("shield", [False, True])
def test_gymnasium_and_sb3_checkers_pass(shield):
    env = gymnasium.make("visform/PaperSingle-v0")
    check_env(env.unwrapped)
    # the wrapper itself, not only what it wraps: its spec rebuilds it (RecordConstructorArgs)
    check_env(shielded(gymnasium.make("visform/PaperSingle-v0"), shield))
    env = gymnasium.make("visform/Formation-v0", scenario="paper_single")
    sb3_check_env(shielded(env, shield))


def test_the_shield_wrapper_keeps_makes_wrappers_and_adds_its_infos():
    made = gymnasium.make("visform/PaperSingle-v0")
    inner = made.unwrapped.parallel_env
    env = GymSafetyShield(made, cbf_rate=1.0)
    assert made.unwrapped.parallel_env is inner  # the env it was given is left as it was
    assert not isinstance(inner, SafetyShield)
    assert env.shield.options.cbf_rate == 1.0
    assert "PassiveEnvChecker" in str(env) or "OrderEnforcing" in str(env)
    spec = env.spec.additional_wrappers[-1]
    assert spec.name == "GymSafetyShield" and spec.kwargs == {"cbf_rate": 1.0}
    assert gymnasium.make(env.spec).shield.options.cbf_rate == 1.0  # the spec rebuilds it
    _, info = env.reset(seed=0)
    assert info["qp_status"] == 0 and not info["shield_active"]
    acted = False
    for _ in range(40):  # spinning on the spot loses R1 without the shield (test_shield.py)
        _, _, _, _, info = env.step(np.array([0.0, 1.0], np.float32))
        acted |= info["shield_active"]
        assert info["visible"].all() and info["cost"] == 0
    assert acted


def test_generic_id_takes_a_scenario_file_and_overrides(tmp_path):
    src = visform_env.scenario.scenario_path("paper_single").read_text()
    path = tmp_path / "mine.toml"
    path.write_text(src)
    env = gymnasium.make("visform/Formation-v0", scenario=str(path), leader={"speed": 0.5})
    assert env.unwrapped.config.leader.speed == 0.5


def test_more_than_one_follower_is_refused_naming_the_scenario():
    with pytest.raises(ValueError, match=r"'paper_triangle' has 2 followers \(R2, R3\)"):
        gymnasium.make("visform/Formation-v0", scenario="paper_triangle")


def test_bad_shield_use_is_named():
    with pytest.raises(ValueError, match="unknown option"):
        GymSafetyShield(FormationGymEnv(), gama=1.0)
    with pytest.raises(ValueError, match="behind a shield already"):
        GymSafetyShield(GymSafetyShield(FormationGymEnv()))
    with pytest.raises(TypeError, match="Gymnasium env"):
        GymSafetyShield(gymnasium.make("CartPole-v1"))


@pytest.mark.parametrize("shield", [False, True])
def test_same_episode_as_the_pettingzoo_env(shield):
    gym_env = shielded(FormationGymEnv("paper_single", max_cycles=50), shield)
    pz = visform_env.parallel_env("paper_single", max_cycles=50)
    if shield:
        pz = SafetyShield(pz)
    obs_g, info_g = gym_env.reset(seed=3)
    obs_p, info_p = pz.reset(seed=3)
    np.testing.assert_array_equal(obs_g, obs_p["R2"])
    assert info_g.keys() == info_p["R2"].keys()
    rng = np.random.default_rng(0)
    done = False
    while not done:
        act = rng.uniform(-1, 1, 2).astype(np.float32)
        obs_g, rew_g, term_g, trunc_g, info_g = gym_env.step(act)
        obs_p, rew_p, term_p, trunc_p, info_p = pz.step({"R2": act})
        np.testing.assert_array_equal(obs_g, obs_p["R2"])
        assert (rew_g, term_g, trunc_g) == (rew_p["R2"], term_p["R2"], trunc_p["R2"])
        assert info_g["cost"] == info_p["R2"]["cost"]
        done = term_g or trunc_g
    assert trunc_g and not term_g


def test_gymnasium_env_branches_from_a_snapshot():
    env = GymSafetyShield(FormationGymEnv(noise={"pixel_std": 1.0}))
    env.reset(seed=0)
    snap = env.get_state()  # the shield's: the env's snapshot and the leader tracks
    acts = np.random.default_rng(1).uniform(-1, 1, (30, 2))
    first = [env.step(a) for a in acts]
    env.set_state(snap)
    again = [env.step(a) for a in acts]
    np.testing.assert_array_equal([s[0] for s in first], [s[0] for s in again])
    assert [s[4]["action_safe"].tolist() for s in first] == [
        s[4]["action_safe"].tolist() for s in again
    ]
    outer = gymnasium.wrappers.RecordEpisodeStatistics(env)  # through an outer wrapper
    assert type(outer.get_wrapper_attr("get_state")()).__name__ == "ShieldSnapshot"


@pytest.mark.parametrize("kind", ["parallel", "aec"])
def test_pettingzoo_registry(kind):
    for name in visform_env.list_scenarios():
        env = pettingzoo.make(kind, f"visform/{camel(name)}-v0")
        assert env.unwrapped.config.name == name
    env = pettingzoo.make(kind, "visform/Formation-v0", scenario="v5", max_cycles=7)
    assert env.unwrapped.config.name == "v5" and env.unwrapped.max_cycles == 7


def test_camel_case_ids():
    assert camel("paper_triangle") == "PaperTriangle" and camel("wedge10") == "Wedge10"
