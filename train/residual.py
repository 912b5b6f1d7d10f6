"""Residual learning: the applied action is the nominal controller's plus the policy's output.

``policy = "residual"`` in ``TrainConfig`` (``--hp policy=residual``). Each follower's nominal
action is eq. (14) computed from its own camera measurements, exactly as
``visform.baselines.nominal.NominalController`` computes it (the same class, with its leader
tracker), and the policy learns a correction on top of it:

    a_applied = clip(a_nominal(o_t) + s a_policy(o_t), -1, 1)     (normalised actions)

before the shield, which filters ``a_applied`` as it would any proposal. SB3 initialises the
action head near zero, so training starts from the paper's controller.

Bounded authority. ``s = residual_scale`` in [0, 1] bounds what the correction can do
(``a_policy`` is in [-1, 1]): 1 is the whole action range, 0 the nominal controller alone, at
evaluation too (``ResidualPolicy`` reads it from the run's ``config.json``). Annealed:
``residual_anneal`` ``> 0`` ramps ``s`` during training from ``residual_scale_start``
linearly to ``residual_scale`` over that share of the run, then holds it
(``annealed_scale``, set before each rollout by ``scale_schedule_callback``), so the policy
starts near the nominal controller and is given authority as it learns; the model is
evaluated at ``residual_scale``, the scale it ends training with. Two reward terms
pull toward the nominal controller (both on the raw reward, before normalisation):

- ``residual_l2`` ``w``: ``- w ||s a_policy||^2``, a regulariser toward a zero correction;
- ``shield_penalty_on = "learned"``: the shield penalty charges the learned part only,
  ``- shield_penalty * max(0, ||a_safe - a_applied|| - ||a_safe - a_nominal||)``: how much
  farther from the shield's action the correction moved the proposal than the nominal action
  alone was. It is 0 for a zero correction, so the shield's corrections of the nominal part
  (which the paper's controller needs on many steps) never count against the policy, and a
  correction toward the safe action is free. (``"action"``, the default, charges the whole
  ``||a_safe - a_applied||``, in ``visform.train.vecenv``.) The observation is the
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


def check_scale(scale: float, field: str = "train.residual_scale") -> float:
    """``scale`` as a float in [0, 1]; ``ValueError`` naming ``field`` otherwise."""
    ok = isinstance(scale, (int, float, np.floating)) and not isinstance(scale, bool)
    if not ok or not 0.0 <= float(scale) <= 1.0:
        raise ValueError(f"{field}: expected a number in [0, 1], got {scale!r}")
    return float(scale)


def annealed_scale(start: float, final: float, anneal: float, progress: float) -> float:
    """The correction's authority after the share ``progress`` in [0, 1] of training: from
    ``start`` linearly to ``final`` over the first ``anneal`` of it, then ``final``; ``final``
    throughout when ``anneal = 0`` (``TrainConfig.residual_scale_start``,
    ``residual_scale``, ``residual_anneal``, each checked in [0, 1] there). A convex
    combination of two scales in [0, 1], so in [0, 1] itself."""
    if anneal <= 0.0:
        return float(final)
    w = min(1.0, max(0.0, progress) / anneal)
    return float(start + w * (final - start))


def set_residual_scale(venv, scale: float) -> bool:
    """Set the scale of the residual in ``venv``'s wrapper chain (the first class on it that
    has ``set_residual_scale``: ``ResidualVecEnv``, or a ``MixtureVecEnv``, which sets its
    groups' and the one it builds new groups with); False if the chain has none."""
    while venv is not None:
        setter = getattr(type(venv), "set_residual_scale", None)
        if setter is not None:
            setter(venv, scale)
            return True
        venv = vars(venv).get("venv")
    return False


def scale_schedule_callback(cfg):
    """An SB3 callback that sets the residual's scale (``annealed_scale`` at the run's
    progress ``num_timesteps / timesteps``) before each rollout, so a rollout's transitions
    share one scale (PPO's on-policy batch: one action map) and a resumed run, which
    restarts at a rollout boundary, sets the same scale the uninterrupted one did."""
    from stable_baselines3.common.callbacks import BaseCallback

    class ScaleSchedule(BaseCallback):
        def _on_rollout_start(self) -> None:
            s = scale_at(cfg, self.model.num_timesteps)
            if not set_residual_scale(self.model.get_env(), s):
                raise RuntimeError("residual_anneal: the training env has no residual wrapper")
            self.logger.record("train/residual_scale", s)

        def _on_step(self) -> bool:
            return True

    return ScaleSchedule()


def scale_at(cfg, num_timesteps: int) -> float:
    """``annealed_scale`` of a ``TrainConfig`` ``cfg`` after ``num_timesteps`` steps."""
    progress = num_timesteps / cfg.timesteps
    return annealed_scale(cfg.residual_scale_start, cfg.residual_scale, cfg.residual_anneal,
                          progress)  # fmt: skip


def residual_action(nominal: np.ndarray, correction: np.ndarray, scale: float = 1.0
                    ) -> np.ndarray:  # fmt: skip
    """``clip(nominal + scale * correction, -1, 1)``: the applied normalised action,
    ``(..., 2)``."""
    return np.clip(np.asarray(nominal) + scale * np.asarray(correction), -1.0, 1.0)


def learned_shield_penalty(safe: np.ndarray, applied: np.ndarray, nominal: np.ndarray
                           ) -> np.ndarray:  # fmt: skip
    """``max(0, ||safe - applied|| - ||safe - nominal||)`` over the last axis: how much
    farther from the shield's action the learned correction moved the proposal (module
    notes); 0 where the correction is 0."""
    d_applied = np.linalg.norm(np.asarray(safe) - applied, axis=-1)
    d_nominal = np.linalg.norm(np.asarray(safe) - nominal, axis=-1)
    return np.maximum(0.0, d_applied - d_nominal)


class ResidualVecEnv(PicklableWrapper):
    """Adds the nominal action to every slot's action before ``venv`` steps.

    ``venv`` is a ``visform.train.vecenv.FormationVecEnv`` (slot ``b * F + f`` is follower ``f`` of
    copy ``b``); one ``NominalController`` holds the trackers of all its followers, reset per copy
    when that copy's episode ends (the env resets it itself). ``scale``, ``l2`` and
    ``learned_penalty`` (the shield penalty's weight when it charges the learned part only;
    ``venv``'s own penalty is then 0) as in the module notes."""

    def __init__(self, venv, scale: float = 1.0, l2: float = 0.0, learned_penalty: float = 0.0):
        super().__init__(venv)
        self.scale = check_scale(scale)
        for name, v in (("train.residual_l2", l2), ("train.shield_penalty", learned_penalty)):
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0 <= v < np.inf:
                raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")
        self.l2, self.learned_penalty = float(l2), float(learned_penalty)
        self.copies, self.followers = venv.copies, venv.followers
        self.nominal = NominalController(
            venv.config, [f"F{i}" for i in range(self.followers)], num_envs=self.copies
        )
        self._obs: np.ndarray | None = None
        self._step: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def set_residual_scale(self, scale: float) -> None:
        """The correction's authority from the next step on (``scale_schedule_callback``)."""
        self.scale = check_scale(scale)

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
        correction = np.clip(np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 2),
                             -1.0, 1.0)  # fmt: skip
        nominal = np.clip(self._nominal(), -1.0, 1.0)
        applied = residual_action(nominal, correction, self.scale)
        self._step = (nominal, correction, applied)
        self.venv.step_async(applied)

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        if self._step is not None and (self.l2 or self.learned_penalty):
            nominal, correction, applied = self._step
            penalty = self.l2 * np.sum((self.scale * correction) ** 2, axis=-1)
            if self.learned_penalty:
                safe = np.stack([i["applied_action"] for i in infos]).astype(np.float64)
                penalty = penalty + self.learned_penalty * learned_shield_penalty(
                    safe, applied, nominal)
            rewards = (rewards - penalty).astype(np.float32)
        self._step = None
        ended = dones.reshape(self.copies, self.followers).any(axis=1)
        if ended.any():  # those copies started a new episode: forget their tracks
            self.nominal.reset(ended)
        self._obs = obs
        return obs, rewards, dones, infos


class ResidualPolicy(Policy):
    """A residual model at evaluation: ``NominalController`` plus the learned correction."""

    name = "residual"

    def __init__(self, config, agents, num_envs=1, *, learned: Policy, scale: float = 1.0):
        super().__init__(config, agents, num_envs)
        self.learned = learned
        self.scale = check_scale(scale)
        self.nominal = NominalController(config, agents, num_envs)
        self.name = learned.name

    def reset(self, mask=None, seed=None) -> None:
        self.nominal.reset(mask)
        self.learned.reset(mask, seed)

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        a = residual_action(self.nominal.act_batch(obs), self.learned.act_batch(obs), self.scale)
        return a.astype(np.float32)


def residual_factory(factory, scale: float = 1.0):
    """Wrap a learned-policy factory ``env -> Policy`` as a residual one of ``scale``."""
    scale = check_scale(scale)

    def make(env) -> ResidualPolicy:
        return ResidualPolicy.for_env(env, learned=factory(env), scale=scale)

    return make
