"""Residual learning: the applied action is the nominal controller's plus the policy's output.

``policy = "residual"`` in ``TrainConfig`` (``--hp policy=residual``). Each follower's nominal
action is eq. (14) computed from its own camera measurements, exactly as
``visform.baselines.nominal.NominalController`` computes it (the same class, with its leader
tracker), and the policy learns a correction on top of it:

    a_applied = clip(a_nominal(o_t) + a_policy(o_t), -1, 1)     (normalised actions)

before the shield, which filters ``a_applied`` as it would any proposal. SB3 initialises the
action head near zero, so training starts from the paper's controller. The observation is the
same ``(OBS_DIM,)`` follower observation as plain PPO's (the tracker's state is the nominal
controller's, not the policy's), so a residual model has the same spaces as a plain one; what
tells them apart is ``train.policy`` in its ``config.json``, which ``train.policy`` reads to
add the nominal part back at evaluation (``ResidualPolicy``).
"""

from __future__ import annotations

import numpy as np

from visform.baselines.nominal import NominalController
from visform.baselines.policy import Policy
from visform.train.vecenv import PicklableWrapper

#: ``TrainConfig.policy`` values.
POLICIES = ("mlp", "residual")


def residual_action(nominal: np.ndarray, correction: np.ndarray) -> np.ndarray:
    """``clip(nominal + correction, -1, 1)``: the applied normalised action, ``(..., 2)``."""
    return np.clip(np.asarray(nominal) + np.asarray(correction), -1.0, 1.0)


class ResidualVecEnv(PicklableWrapper):
    """Adds the nominal action to every slot's action before ``venv`` steps.

    ``venv`` is a ``visform.train.vecenv.FormationVecEnv`` (slot ``b * F + f`` is follower ``f`` of
    copy ``b``); one ``NominalController`` holds the trackers of all its followers, reset per copy
    when that copy's episode ends (the env resets it itself)."""

    def __init__(self, venv):
        super().__init__(venv)
        self.copies, self.followers = venv.copies, venv.followers
        self.nominal = NominalController(
            venv.config, [f"F{i}" for i in range(self.followers)], num_envs=self.copies
        )
        self._obs: np.ndarray | None = None

    def _nominal(self) -> np.ndarray:
        if self._obs is None:
            raise RuntimeError("ResidualVecEnv: step before reset")
        obs = self._obs.reshape(self.copies, self.followers, -1)
        return self.nominal.act_batch(obs).reshape(self.num_envs, 2)

    def reset(self) -> np.ndarray:
        self._obs = self.venv.reset()
        self.nominal.reset()
        return self._obs

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 2)
        self.venv.step_async(residual_action(self._nominal(), actions))

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        ended = dones.reshape(self.copies, self.followers).any(axis=1)
        if ended.any():  # those copies started a new episode: forget their tracks
            self.nominal.reset(ended)
        self._obs = obs
        return obs, rewards, dones, infos


class ResidualPolicy(Policy):
    """A residual model at evaluation: ``NominalController`` plus the learned correction."""

    name = "residual"

    def __init__(self, config, agents, num_envs=1, *, learned: Policy):
        super().__init__(config, agents, num_envs)
        self.learned = learned
        self.nominal = NominalController(config, agents, num_envs)
        self.name = learned.name

    def reset(self, mask=None, seed=None) -> None:
        self.nominal.reset(mask)
        self.learned.reset(mask, seed)

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        a = residual_action(self.nominal.act_batch(obs), self.learned.act_batch(obs))
        return a.astype(np.float32)


def residual_factory(factory):
    """Wrap a learned-policy factory ``env -> Policy`` as a residual one."""

    def make(env) -> ResidualPolicy:
        return ResidualPolicy.for_env(env, learned=factory(env))

    return make
