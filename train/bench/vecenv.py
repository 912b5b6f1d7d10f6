"""The speed bench's VecEnvs (``visform bench`` only; training uses ``visform.train.vecenv``).

``PettingZooVecEnv`` is the per-env path PPO's throughput is compared against: the same slot
layout as ``FormationVecEnv`` (slot ``b * F + f`` is follower ``f`` of copy ``b``) over ``copies``
PettingZoo envs stepped one at a time in Python. ``TimedVecEnv`` measures the share of training
time spent inside the env.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from visform.train.vecenv import SlotVecEnv
from visform_env.config import ScenarioConfig


class PettingZooVecEnv(SlotVecEnv):
    """The per-env path: ``copies`` PettingZoo envs (behind ``SafetyShield`` if asked), each
    follower a slot, stepped one env at a time in Python. Works with any visform parallel env
    (and wrappers); ``FormationVecEnv`` is the same interface on the batched core."""

    def __init__(self, config: ScenarioConfig, num_copies: int, *, shield: bool = False,
                 seed: int | None = None, make_env=None):  # fmt: skip
        from visform.safety.shield import SafetyShield
        from visform_env.parallel import FormationEnv

        make = make_env or (lambda: FormationEnv(config))
        self.envs = [SafetyShield(make()) if shield else make() for _ in range(num_copies)]
        base = self.envs[0].unwrapped
        self.config = base.config
        self.agents = list(base.possible_agents)
        self.followers = len(self.agents)
        self.copies = num_copies
        space = self.envs[0].observation_space(self.agents[0])
        super().__init__(
            num_copies * self.followers, space, self.envs[0].action_space(self.agents[0])
        )
        self._base_seed = seed
        self._actions = None
        self._obs = None
        self._start_counters()

    def _flat(self, obs_list) -> np.ndarray:
        return np.stack([o[a] for o in obs_list for a in self.agents]).astype(np.float32)

    def reset(self) -> np.ndarray:
        seed = self._base_seed
        obs = [env.reset(seed=None if seed is None else seed + b)[0]
               for b, env in enumerate(self.envs)]  # fmt: skip
        self._base_seed = None
        self._obs = obs
        self.episode_returns[:] = 0.0
        self.episode_lengths[:] = 0
        return self._flat(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float32).reshape(
            self.copies, self.followers, 2
        )

    def step_wait(self):
        F = self.followers
        obs_out = np.empty((self.num_envs,) + self.observation_space.shape, dtype=np.float32)
        rewards = np.empty(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = []
        for b, env in enumerate(self.envs):
            act = {a: np.clip(self._actions[b, f], -1.0, 1.0) for f, a in enumerate(self.agents)}
            obs, rew, term, trunc, info = env.step(act)
            done = any(term.values()) or any(trunc.values())
            truncated = any(trunc.values()) and not any(term.values())
            if done:
                final = obs
                obs, _ = env.reset()
            for f, a in enumerate(self.agents):
                i = b * F + f
                obs_out[i] = obs[a]
                rewards[i] = rew[a]
                self.episode_returns[i] += rew[a]
                self.episode_lengths[i] += 1
                d = {"applied_action": info[a].get("action_safe", act[a]),
                     "violation": bool(np.any(info[a]["barrier"] < 0))}  # fmt: skip
                if done:
                    dones[i] = True
                    self._end_episode(i, d, truncated, final[a])
                infos.append(d)
        return obs_out, rewards, dones, infos

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        if attr_name == "render_mode":
            return [None for _ in self._get_indices(indices)]
        raise AttributeError(f"PettingZooVecEnv does not support get_attr({attr_name!r})")


class TimedVecEnv(VecEnvWrapper):
    """Adds up the wall time spent inside the wrapped env (``env_time``, seconds)."""

    def __init__(self, venv: VecEnv):
        super().__init__(venv)
        self.env_time = 0.0

    def reset(self):
        t0 = time.perf_counter()
        obs = self.venv.reset()
        self.env_time += time.perf_counter() - t0
        return obs

    def step_wait(self):
        t0 = time.perf_counter()
        out = self.venv.step_wait()
        self.env_time += time.perf_counter() - t0
        return out
