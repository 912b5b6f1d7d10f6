"""RLlib interop (``visform.train.rllib_env``): the env creator with the shield inside, a fixed
agent order whatever ``PYTHONHASHSEED`` is, the shared policy, the safety metrics callback and a
2-iteration RLlib PPO run. Needs the ``rllib`` extra (part of ``dev``)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("ray.rllib", reason="RLlib is the rllib extra: pip install '.[rllib]'")

from visform.safety.shield import SafetyShield  # noqa: E402
from visform.train.rllib_env import (  # noqa: E402
    ENV_NAME,
    SHARED_POLICY,
    env_creator,
    policy_mapping_fn,
    ppo_config,
)

TRIANGLE = {"scenario": "paper_triangle", "sets": ["episode.duration=2"]}


@pytest.mark.slow
def test_env_creator_builds_the_shield_and_a_fixed_agent_order():
    env = env_creator(TRIANGLE)
    assert isinstance(env.env, SafetyShield)
    assert env.possible_agents == ["R2", "R3"]
    obs, infos = env.reset(seed=3)
    assert list(obs) == list(infos) == ["R2", "R3"]
    steps = 0
    while True:
        acts = {a: env.action_spaces[a].sample() for a in env.agents}
        obs, rew, term, trunc, infos = env.step(acts)
        steps += 1
        assert list(obs) == list(rew) == ["R2", "R3"]
        assert "shield_active" in infos["R2"] and "barrier" in infos["R3"]
        if term["__all__"] or trunc["__all__"]:
            # every agent ends at the same step (RLlib leaves mixed endings undefined)
            assert len({term["R2"], term["R3"]}) == 1 and len({trunc["R2"], trunc["R3"]}) == 1
            break
    assert steps == 40 and env.agents == []
    assert env_creator({**TRIANGLE, "shield": False}).env.__class__.__name__ == "FormationEnv"
    assert policy_mapping_fn("R3", None) == SHARED_POLICY
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['scenrio'\]"):
        env_creator({"scenrio": "paper_triangle"})


@pytest.mark.slow
def test_same_rollout_under_any_pythonhashseed():
    code = (
        "import numpy as np\n"
        "from visform.train.rllib_env import env_creator\n"
        "env = env_creator({'scenario': 'paper_triangle', 'sets': ['episode.duration=1']})\n"
        "obs, _ = env.reset(seed=0)\n"
        "out = [list(obs)]\n"
        "for k in range(5):\n"
        "    acts = {a: np.full(2, 0.1 * (i + 1)) for i, a in enumerate(env.agents)}\n"
        "    obs, rew, *_ = env.step(acts)\n"
        "    out.append([list(obs), [round(float(r), 12) for r in rew.values()]])\n"
        "print(out)\n"
    )
    runs = set()
    for hs in ("0", "12345"):
        env = {**os.environ, "PYTHONHASHSEED": hs}
        res = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
        )
        runs.add(res.stdout)
    assert len(runs) == 1, runs


# RLlib registers its env wrapper with gymnasium on every build; a build earlier in this process
# (the README's snippet) makes this one warn about re-registering it
@pytest.mark.ray
@pytest.mark.training
@pytest.mark.filterwarnings("ignore:.*Overriding environment rllib-multi-agent-env-v0")
def test_two_iterations_of_rllib_ppo_with_the_safety_metrics():
    import ray
    from ray.tune.registry import register_env

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        register_env(ENV_NAME, env_creator)
        algo = (
            ppo_config(TRIANGLE)
            .training(train_batch_size_per_learner=200, minibatch_size=100, num_epochs=1)
            .build_algo()
        )
        try:
            for _ in range(2):
                result = algo.train()
        finally:
            algo.stop()
    finally:
        ray.shutdown()
    runners = result["env_runners"]
    assert runners["num_env_steps_sampled_lifetime"] >= 400
    m = runners["visform"]
    assert set(m) >= {"min_barrier", "violation_fraction", "intervention_rate"}
    assert 0 <= m["violation_fraction"] <= 1 and 0 <= m["intervention_rate"] <= 1
    assert np.isfinite(m["min_barrier"]) and m["min_barrier"] <= 1
    assert m["cost"] >= 0  # the env's per-step cost (infos["cost"]), summed per episode
    assert SHARED_POLICY in result["learners"]  # one module, shared by R2 and R3
