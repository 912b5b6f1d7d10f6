"""One policy interface for scripted and learned controllers.

A policy maps the followers' observations to normalised actions. It works on batches:
``act_batch(obs)`` takes ``(B, F, OBS_DIM)`` (B copies of a scenario with F followers each)
and returns ``(B, F, 2)``; ``act`` is the PettingZoo form (dicts keyed by agent). ``reset``
forgets per-episode state (all copies, or those in ``mask``). Policies with internal state
(trackers) are built for a given scenario and number of copies.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from visform_env.config import ScenarioConfig


class Policy:
    """Base class: subclasses implement ``act_batch`` and, if stateful, ``reset``."""

    #: a short name for tables and file names
    name = "policy"

    def __init__(self, config: ScenarioConfig, agents: Sequence[str], num_envs: int = 1):
        self.config = config
        self.agents = tuple(agents)
        self.num_envs = num_envs

    def reset(self, mask: np.ndarray | None = None, seed: int | None = None) -> None:
        """Forget episode state of the copies in ``mask`` (all if None)."""

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def act(self, observations: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """PettingZoo form for a single env: ``{agent: obs}`` -> ``{agent: action}``.

        Agents missing from ``observations`` (already done) get no action.
        """
        if self.num_envs != 1:
            raise RuntimeError(f"act() is for a single env; this policy has {self.num_envs}")
        dim = next(iter(observations.values())).shape[-1] if observations else 0
        obs = np.zeros((1, len(self.agents), dim), dtype=np.float32)
        for i, agent in enumerate(self.agents):
            if agent in observations:
                obs[0, i] = observations[agent]
        act = self.act_batch(obs)[0].astype(np.float32)
        return {a: act[i] for i, a in enumerate(self.agents) if a in observations}

    @classmethod
    def for_env(cls, env, **kwargs):
        """Build for a visform env (single or batched), reading its scenario and agents."""
        base = getattr(env, "unwrapped", env)
        return cls(base.config, base.possible_agents, getattr(base, "num_envs", 1), **kwargs)


class RandomPolicy(Policy):
    """Uniform random actions in [-1, 1]^2, seeded."""

    name = "random"

    def __init__(self, config, agents, num_envs=1, seed: int | None = None):
        super().__init__(config, agents, num_envs)
        self.rng = np.random.default_rng(seed)

    def reset(self, mask=None, seed=None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=obs.shape[:-1] + (2,)).astype(np.float32)


class ZeroPolicy(Policy):
    """Stand still: (v, omega) = (0, 0), whatever the limits."""

    name = "zero"

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        from visform.safety.estimation import FollowerModel

        model = FollowerModel.from_config(self.config)
        zero = model.input_to_action(np.zeros(2))
        return np.broadcast_to(zero, obs.shape[:-1] + (2,)).astype(np.float32)
