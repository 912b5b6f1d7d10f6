"""Constrained-RL baselines on SB3's PPO: a fixed cost penalty and PPO-Lagrangian.

The cost is the safe-RL one of every visform env: ``info["cost"]``, a follower's number of
leaders out of its image after the step (``visform.train.vecenv``). ``method`` in ``TrainConfig``:

- ``"ppo"``: the scenario's reward as it is (which already holds ``-reward.visibility * cost``,
  weight 1 by default; set ``reward.visibility=0`` for a reward without it).
- ``"penalty"``: PPO on ``r - cost_penalty * c``, a fixed weight.
- ``"lagrangian"``: PPO on ``r - lambda * c`` with the multiplier learned by dual ascent on the
  constraint ``J_c <= cost_limit``, ``J_c`` the expected episode cost of a follower (the sum of
  its ``c`` over an episode, the benchmark's ``episode_cost``):

      lambda <- max(0, lambda + lagrangian_lr * (mean J_c of the episodes ended - cost_limit))

  after each rollout in which at least one episode ended (``LagrangianCallback``), starting at
  ``lagrangian_init``. The shaping is applied to the raw reward, before ``VecNormalize``.

Convention: the reward the learner maximises is ``r - lambda * c`` (never ``(r - lambda c) /
(1 + lambda)``); ``lambda`` is logged as ``cost/lambda`` with the episode cost behind it
(``cost/episode_cost``) and lives in ``CostShapedVecEnv`` (recorded with the env's state in a
checkpoint, ``visform.train.envstate``, so a resumed run continues with it).
"""

from __future__ import annotations

import math

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import unwrap_vec_wrapper

from visform.train.vecenv import PicklableWrapper

#: ``TrainConfig.method`` values.
METHODS = ("ppo", "penalty", "lagrangian")


def update_multiplier(lam: float, episode_cost: float, limit: float, lr: float) -> float:
    """One step of projected dual ascent: ``max(0, lam + lr * (episode_cost - limit))``.

    Rises while the constraint is violated (``episode_cost > limit``), falls (to 0 at least)
    otherwise. Every argument must be a finite number, ``lam``, ``limit`` and ``lr`` >= 0."""
    for name, v in (("lambda", lam), ("episode_cost", episode_cost), ("cost_limit", limit),
                    ("lagrangian_lr", lr)):  # fmt: skip
        if (
            isinstance(v, bool)
            or not isinstance(v, (int, float, np.floating, np.integer))
            or (not math.isfinite(v))
        ):
            raise ValueError(f"{name}: expected a finite number, got {v!r}")
        if name != "episode_cost" and v < 0:
            raise ValueError(f"{name}: expected >= 0, got {v!r}")
    if episode_cost < 0:
        raise ValueError(f"episode_cost: expected >= 0 (a count of leaders out of view), got "
                         f"{episode_cost!r}")  # fmt: skip
    return max(0.0, float(lam) + float(lr) * (float(episode_cost) - float(limit)))


class CostShapedVecEnv(PicklableWrapper):
    """Rewards ``r - lam * info["cost"]``, and each slot's episode cost collected as its
    episodes end (``pop_episode_costs``)."""

    def __init__(self, venv, lam: float = 0.0):
        super().__init__(venv)
        self.lam = update_multiplier(lam, 0.0, 0.0, 0.0)  # validated, unchanged
        self._running = np.zeros(self.num_envs)
        self._ended: list[float] = []

    def reset(self) -> np.ndarray:
        self._running[:] = 0.0
        return self.venv.reset()

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(actions)

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        cost = np.fromiter((i["cost"] for i in infos), float, count=len(infos))
        self._running += cost
        if dones.any():
            self._ended.extend(self._running[dones].tolist())
            self._running[dones] = 0.0
        if self.lam:
            rewards = (rewards - self.lam * cost).astype(np.float32)
        return obs, rewards, dones, infos

    def pop_episode_costs(self) -> list[float]:
        """The episode costs (one per follower slot) of the episodes ended since the last call."""
        out, self._ended = self._ended, []
        return out


def find_cost_env(venv) -> CostShapedVecEnv | None:
    """The ``CostShapedVecEnv`` in a chain of VecEnv wrappers, if any."""
    return unwrap_vec_wrapper(venv, CostShapedVecEnv)


class LagrangianCallback(BaseCallback):
    """After each rollout: the dual-ascent step of the multiplier (``update_multiplier``) from
    the episodes that ended in it (none ended: no step), logged as ``cost/*``."""

    def __init__(self, limit: float, lr: float, learn: bool = True):
        super().__init__()
        self.limit, self.lr, self.learn = limit, lr, learn

    def _on_rollout_end(self) -> None:
        env = find_cost_env(self.model.get_env())
        if env is None:  # pragma: no cover - wiring error
            raise RuntimeError("LagrangianCallback needs a CostShapedVecEnv in the env chain")
        costs = env.pop_episode_costs()
        if costs:
            mean = float(np.mean(costs))
            if self.learn:
                env.lam = update_multiplier(env.lam, mean, self.limit, self.lr)
            self.logger.record("cost/episode_cost", mean)
        self.logger.record("cost/lambda", env.lam)

    def _on_step(self) -> bool:
        return True
