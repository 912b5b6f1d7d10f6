"""RLlib interop: the visform env as an RLlib ``MultiAgentEnv`` with the shield inside, one
policy shared by the followers, and the safety metrics as an RLlib callback.

RLlib is the interoperability path, not the fast one: one env runner samples a few hundred
env-steps/s here against ~15k for ``visform.train.ppo``'s batched trainer (README, "Scaling out").
Needs the ``rllib`` extra (``pip install 'visform[rllib]'``, which pins gymnasium 1.2.2).

Usage (the test runs exactly this for two iterations)::

    from ray.tune.registry import register_env
    from visform.train.rllib_env import ENV_NAME, ppo_config, env_creator

    register_env(ENV_NAME, env_creator)
    algo = ppo_config({"scenario": "paper_triangle"}).build_algo()
    algo.train()

Why not ``ray.rllib.env.wrappers.pettingzoo_env.ParallelPettingZooEnv``: it builds its agent
list from a ``set``, so the agent order (and with it the order of observations, actions and
every sampled batch) changes with ``PYTHONHASHSEED``. Here the order is the env's
``possible_agents`` (``R2, R3, ...``), always. The shield is built in the constructor, so each
env runner (each process that samples) has its own; nothing unpicklable crosses processes.
All agents end together (the env terminates or truncates every follower at the same step), as
RLlib requires of multi-agent episodes.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.env.multi_agent_env import MultiAgentEnv

from visform.safety.shield import SafetyShield
from visform_env import parallel_env

ENV_NAME = "visform"
#: The one policy every follower maps to.
SHARED_POLICY = "shared"
_CONFIG_KEYS = ("scenario", "sets", "shield", "shield_options")


class VisformMultiAgentEnv(MultiAgentEnv):
    """``visform_env.parallel_env`` (behind ``SafetyShield`` unless ``shield`` is False) as an
    RLlib multi-agent env with a fixed agent order.

    ``env_config`` keys: ``scenario`` (name or TOML path, default ``"paper_single"``),
    ``sets`` (``section.field=value`` overrides), ``shield`` (default True),
    ``shield_options`` (``[shield]`` fields, as for ``SafetyShield``). An unknown key raises
    ``ValueError`` naming it. Per-agent infos are the env's and the shield's (``barrier``,
    ``shield_active``, ...), which ``SafetyMetricsCallback`` reads."""

    def __init__(self, env_config: Mapping[str, Any] | None = None):
        super().__init__()
        cfg = dict(env_config or {})
        unknown = sorted(set(cfg) - set(_CONFIG_KEYS))
        if unknown:
            raise ValueError(f"env_config: unknown key(s) {unknown}; keys are {list(_CONFIG_KEYS)}")
        env = parallel_env(cfg.get("scenario", "paper_single"), overrides=list(cfg.get("sets", ())))
        shield = cfg.get("shield", True)
        if not isinstance(shield, bool):
            raise ValueError(f"env_config['shield']: expected True or False, got {shield!r}")
        self.env = SafetyShield(env, **dict(cfg.get("shield_options", {}))) if shield else env
        self.possible_agents = list(env.possible_agents)  # R2, R3, ...: never a set
        self.agents = list(self.possible_agents)
        self.observation_spaces = {a: env.observation_space(a) for a in self.possible_agents}
        self.action_spaces = {a: env.action_space(a) for a in self.possible_agents}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        return self._ordered(obs), self._ordered(infos)

    def step(self, action_dict: Mapping[str, Any]):
        actions = {
            a: np.asarray(action_dict[a], dtype=np.float64) for a in self.agents if a in action_dict
        }
        obs, rew, terms, truncs, infos = self.env.step(actions)
        terminated = {a: bool(terms[a]) for a in self.agents}
        truncated = {a: bool(truncs[a]) for a in self.agents}
        terminated["__all__"] = all(terminated[a] for a in self.agents)
        truncated["__all__"] = all(truncated[a] for a in self.agents)
        if terminated["__all__"] or truncated["__all__"]:
            self.agents = []
        rewards = {a: float(r) for a, r in self._ordered(rew).items()}
        return self._ordered(obs), rewards, terminated, truncated, self._ordered(infos)

    def _ordered(self, d: Mapping[str, Any]) -> dict[str, Any]:
        return {a: d[a] for a in self.possible_agents if a in d}


def env_creator(env_config: Mapping[str, Any] | None = None) -> VisformMultiAgentEnv:
    """For ``ray.tune.registry.register_env(ENV_NAME, env_creator)``."""
    return VisformMultiAgentEnv(env_config)


def policy_mapping_fn(agent_id: str, *args: Any, **kwargs: Any) -> str:
    """Every follower acts with the one shared policy (as in ``visform.train.ppo``)."""
    return SHARED_POLICY


class SafetyMetricsCallback(RLlibCallback):
    """Per episode, into RLlib's metrics under ``env_runners/visform/``: the lowest barrier
    ``h`` of any follower and leader (eq. 12; < 0: a leader left the image), the fraction of
    steps with a violation, the fraction of agent-steps the shield corrected, and the
    episode's ``cost`` (``infos["cost"]``: leaders out of view) summed over steps and
    followers, where the infos carry one."""

    def on_episode_start(self, *, episode, **kwargs) -> None:
        episode.custom_data["visform"] = {"min_h": np.inf, "violations": 0, "steps": 0,
                                          "active": 0, "agent_steps": 0, "cost": 0.0,
                                          "has_cost": False}  # fmt: skip

    def on_episode_step(self, *, episode, **kwargs) -> None:
        acc = episode.custom_data.get("visform")
        if acc is None:
            return
        infos = episode.get_infos(-1)
        hs = [
            np.min(i["barrier"]) for i in infos.values() if len(np.atleast_1d(i.get("barrier", [])))
        ]
        if hs:
            acc["min_h"] = min(acc["min_h"], float(min(hs)))
            acc["violations"] += int(min(hs) < 0)
        acc["steps"] += 1
        for i in infos.values():
            acc["agent_steps"] += 1
            acc["active"] += int(bool(i.get("shield_active", False)))
            if "cost" in i:
                acc["has_cost"] = True
                acc["cost"] += float(i["cost"])

    def on_episode_end(self, *, episode, metrics_logger=None, **kwargs) -> None:
        acc = episode.custom_data.get("visform")
        if acc is None or metrics_logger is None or not acc["steps"]:
            return
        values = {
            "min_barrier": acc["min_h"],
            "violation_fraction": acc["violations"] / acc["steps"],
            "intervention_rate": acc["active"] / max(1, acc["agent_steps"]),
        }
        if acc["has_cost"]:
            values["cost"] = acc["cost"]
        for k, v in values.items():
            metrics_logger.log_value(("visform", k), v, reduce="mean")


def ppo_config(env_config: Mapping[str, Any] | None = None, num_env_runners: int = 0):
    """An RLlib ``PPOConfig`` (new API stack) on ``ENV_NAME`` with one shared policy and the
    safety metrics; register the env first (``register_env(ENV_NAME, env_creator)``)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    return (
        PPOConfig()
        .environment(ENV_NAME, env_config=dict(env_config or {}))
        .multi_agent(policies={SHARED_POLICY}, policy_mapping_fn=policy_mapping_fn)
        .rl_module(
            rl_module_spec=MultiRLModuleSpec(rl_module_specs={SHARED_POLICY: RLModuleSpec()})
        )
        .env_runners(num_env_runners=num_env_runners)
        .callbacks(SafetyMetricsCallback)
    )
