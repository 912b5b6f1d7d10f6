"""The Safety-Gymnasium step (``visform_env.cost_api``): the cost as the step's third value,
equal to ``info["cost"]``, bare and behind the shield, single-agent and parallel."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import visform_env
from visform.safety.shield import GymSafetyShield, SafetyShield
from visform_env.cost_api import SafetyGymnasiumStep, SafetyParallelStep


@pytest.mark.parametrize("shield", [False, True])
def test_gymnasium_step_returns_the_cost_third(shield):
    env = gymnasium.make("visform/PaperSingle-v0", max_cycles=60)
    env = SafetyGymnasiumStep(GymSafetyShield(env) if shield else env)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info["cost"] == 0
    costs = []
    for _ in range(60):  # spinning on the spot loses R1 without the shield (test_shield.py)
        out = env.step(np.array([0.0, 1.0], np.float32))
        assert len(out) == 6
        obs, reward, cost, terminated, truncated, info = out
        assert isinstance(cost, float) and cost == info["cost"]
        assert isinstance(reward, float) and isinstance(terminated, bool)
        costs.append(cost)
        if terminated or truncated:
            break
    assert truncated and len(costs) == 60
    assert (sum(costs) == 0) if shield else (sum(costs) > 0)


@pytest.mark.parametrize("shield", [False, True])
def test_parallel_step_returns_costs_per_agent(shield):
    env = visform_env.parallel_env("paper_triangle", max_cycles=40)
    env = SafetyParallelStep(SafetyShield(env) if shield else env)
    env.reset(seed=1)
    total = dict.fromkeys(env.possible_agents, 0.0)
    while env.agents:
        obs, rewards, costs, terms, truncs, infos = env.step(
            {a: np.array([0.0, -1.0], np.float32) for a in env.agents}
        )
        assert costs.keys() == rewards.keys() == infos.keys()
        for a, c in costs.items():
            assert c == float(infos[a]["cost"])
            total[a] += c
    assert (sum(total.values()) == 0) if shield else (sum(total.values()) > 0)


def test_only_visform_envs_are_wrapped():
    with pytest.raises(TypeError, match="SafetyGymnasiumStep wraps visform's envs"):
        SafetyGymnasiumStep(gymnasium.make("CartPole-v1"))
