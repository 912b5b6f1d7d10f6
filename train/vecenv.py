"""An SB3 ``VecEnv`` over the batched env: every follower of every copy is one slot.

All followers share one observation and action space, so one policy serves them all (parameter
sharing). ``num_envs = copies x followers``; slot ``b * F + f`` is follower ``f`` of copy ``b``.
The copies step together in numpy (``BatchedFormationEnv``), optionally behind the batched
safety filter, and reset themselves when their episode ends. Each slot's info carries what SB3
needs: ``TimeLimit.truncated`` (so a truncated episode is bootstrapped) and
``terminal_observation``; plus ``applied_action``, the action the env actually applied (the
shield's output), which ``train.ppo`` feeds to the learner in place of the proposed one.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from safety.shield import with_shield
from visform_env.batched import BatchedFormationEnv
from visform_env.config import ScenarioConfig


class _SlotVecEnv(VecEnv):
    """What both VecEnvs share: one slot per follower per copy, SB3's seeding convention, the
    end-of-episode entries of a slot's info, and no per-slot attribute access."""

    def _start_counters(self) -> None:
        self.episode_returns = np.zeros(self.num_envs)
        self.episode_lengths = np.zeros(self.num_envs, dtype=np.int64)

    def _end_episode(self, i: int, info: dict, truncated: bool, terminal_obs) -> None:
        """Slot ``i``'s episode ended: what SB3 reads from its info; the counters restart."""
        info["TimeLimit.truncated"] = truncated
        info["terminal_observation"] = terminal_obs
        info["episode"] = {"r": float(self.episode_returns[i]), "l": int(self.episode_lengths[i])}
        self.episode_returns[i] = 0.0
        self.episode_lengths[i] = 0

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        self._base_seed = seed
        return [None if seed is None else seed + i for i in range(self.num_envs)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        raise AttributeError(f"{type(self).__name__} does not support set_attr({attr_name!r})")

    def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list[Any]:
        raise AttributeError(f"{type(self).__name__} does not support env_method({method_name!r})")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


class FormationVecEnv(_SlotVecEnv):
    def __init__(
        self,
        config: ScenarioConfig,
        num_copies: int,
        *,
        shield: bool | dict[str, Any] = False,
        shield_penalty: float = 0.0,
        seed: int | None = None,
    ):
        if shield_penalty < 0:
            raise ValueError(f"shield_penalty: expected >= 0, got {shield_penalty!r}")
        self.env = with_shield(BatchedFormationEnv(config, num_copies, autoreset=True), shield)
        self.config = self.env.config
        self.copies = num_copies
        self.followers = self.env.n_followers
        self.shield_penalty = shield_penalty
        low, high = self.env.core.obs_low, self.env.core.obs_high
        obs_space = spaces.Box(low, high, dtype=np.float32)
        act_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        super().__init__(num_copies * self.followers, obs_space, act_space)
        self._base_seed = seed
        self._actions: np.ndarray | None = None
        self._start_counters()
        self.violations = 0  # follower-steps with a true barrier < 0, since construction
        self.steps = 0  # follower-steps since construction

    # -- SB3 VecEnv API -----------------------------------------------------------------

    def reset(self) -> np.ndarray:
        seed = self._base_seed
        obs, _ = self.env.reset(seed=seed)
        self._base_seed = None  # like gymnasium: a seed applies to the next reset only
        self.episode_returns[:] = 0.0
        self.episode_lengths[:] = 0
        return obs.reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(
            self.copies, self.followers, 2
        )

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        proposed = np.clip(self._actions, -1.0, 1.0)
        obs, rew, term, trunc, info = self.env.step(proposed)
        self._actions = None
        applied = proposed
        if "shield" in info:
            applied = info["shield"].action.astype(np.float64)
            if self.shield_penalty:
                rew = rew - self.shield_penalty * np.linalg.norm(applied - proposed, axis=-1)
        n, F = self.num_envs, self.followers
        h = info["barrier"]
        mask = self.env.core.slot_mask
        violated = np.any((h < 0) & mask, axis=-1)  # (copies, followers)
        self.violations += int(violated.sum())
        self.steps += n
        rewards = rew.reshape(n).astype(np.float32)
        done_copy = term | trunc
        dones = np.repeat(done_copy, F)
        self.episode_returns += rewards
        self.episode_lengths += 1
        flat_applied = applied.reshape(n, 2).astype(np.float32)
        infos: list[dict[str, Any]] = []
        final = info.get("final_observation")
        for i in range(n):
            b = i // F
            d = {"applied_action": flat_applied[i], "violation": bool(violated.flat[i])}
            if done_copy[b]:
                self._end_episode(i, d, bool(trunc[b] and not term[b]), final[b, i % F].copy())
            infos.append(d)
        return obs.reshape(n, -1), rewards, dones, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        idx = self._get_indices(indices)
        if attr_name == "render_mode":
            return [None for _ in idx]
        value = getattr(self.env, attr_name)
        return [value for _ in idx]


class PettingZooVecEnv(_SlotVecEnv):
    """The per-env path: ``copies`` PettingZoo envs (behind ``SafetyShield`` if asked), each
    follower a slot, stepped one env at a time in Python. Works with any visform parallel env
    (and wrappers); ``FormationVecEnv`` is the same interface on the batched core."""

    def __init__(self, config: ScenarioConfig, num_copies: int, *, shield: bool = False,
                 seed: int | None = None, make_env=None):  # fmt: skip
        from safety.shield import SafetyShield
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
