"""What the policy observes (``TrainConfig.observe``): the env's follower observation, or that
plus the follower's own estimate of its leaders' velocities from successive frames.

``observe = "env"`` (the default): the env's ``(OBS_DIM,)`` observation as it is
(``visform_env.parallel``'s card). ``observe = "velocity"``: the follower runs the leader
tracker a real follower has (``visform.safety.estimation.LeaderTracker``, Sec. 3.2: two frames and
its odometry, its own motion removed by the relative kinematics; the scenario's ``[estimator]``),
and ``VEL_FEATURES`` values per leader slot are appended, so ``OBS_DIM + 6``:

    | index | value | range | meaning |
    |---|---|---|---|
    | 10 | ``w_x / v_max`` | [-2, 2] | leader 1's velocity estimate in the body frame, forward |
    | 11 | ``w_y / v_max`` | [-2, 2] | the same, to the left |
    | 12 | valid | {0, 1} | 1 if it rests on two detections (``Track.vel_valid``; coasting too) |
    | 13-15 | | | the same for leader 2 |

``v_max`` is the follower's own top speed (``robot.v_max``), so a leader at the follower's
top speed is 1; values are clipped to ``VEL_BOUND`` (a two-frame difference on a noisy pixel
can spike); a slot without a valid estimate (empty, never seen twice, lost longer than
``estimator.coast_frames``) is all zeros, as an undetected leader's pixels are.

The env never computes this (the tracker is the safety layer's, and the env's observation space
is one fixed shape per agent), so it is added here, on the training side: ``VelocityObsVecEnv``
(``visform.train.vecenv``) around each ``FormationVecEnv`` (outside ``ResidualVecEnv``, whose
nominal controller reads the env's observation) in training, and ``VelocityObsPolicy`` around the
learned policy when a model whose ``config.json`` says ``train.observe = "velocity"`` is
loaded (``visform.train.policy.load_learned_policy``), each frame folded in once, in the same order.
"""

from __future__ import annotations

import numpy as np

from visform.baselines.policy import Policy
from visform.safety.estimation import LeaderTracker, decode_observation
from visform.train.run_folder import trained_with
from visform_env.core import OBS_DIM, observation_bounds

#: ``TrainConfig.observe`` values.
OBSERVE = ("env", "velocity")
#: Appended per leader slot with ``observe="velocity"``: (w_x, w_y) / v_max, valid.
VEL_FEATURES = 3
#: Largest |w| / v_max in the observation (clipped beyond).
VEL_BOUND = 2.0


def extra_dim(observe: str) -> int:
    """Values appended to the env's observation with ``observe``."""
    if observe not in OBSERVE:
        raise ValueError(f"train.observe: expected one of {', '.join(OBSERVE)}, got {observe!r}")
    return 2 * VEL_FEATURES if observe == "velocity" else 0


def observation_dim(observe: str) -> int:
    """The policy's observation length with ``observe``."""
    return OBS_DIM + extra_dim(observe)


def observe_of(run_config: dict | None) -> str:
    """``train.observe`` of a run's ``config.json`` (``"env"`` when not recorded: a run from
    before the option, or a model that does not say how it was trained)."""
    return trained_with(run_config, "observe", "env")


def bounds(observe: str) -> tuple[np.ndarray, np.ndarray]:
    """The policy's observation Box bounds with ``observe``."""
    low, high = observation_bounds()
    if extra_dim(observe):
        slot_low, slot_high = [-VEL_BOUND, -VEL_BOUND, 0.0], [VEL_BOUND, VEL_BOUND, 1.0]
        low = np.concatenate([low, np.array(slot_low * 2, np.float32)])
        high = np.concatenate([high, np.array(slot_high * 2, np.float32)])
    return low, high


def velocity_features(vel_body: np.ndarray, valid: np.ndarray, v_max: float) -> np.ndarray:
    """``(..., 2 * VEL_FEATURES)`` float32 from the tracker's ``vel_body`` ``(..., 2, 2)`` and
    ``vel_valid`` ``(..., 2)``: per slot ``clip(w / v_max, +-VEL_BOUND)`` and the flag, all
    zeros where not valid."""
    valid = np.asarray(valid, dtype=bool)
    w = np.clip(np.asarray(vel_body) / v_max, -VEL_BOUND, VEL_BOUND) * valid[..., None]
    out = np.concatenate([w, valid[..., None].astype(w.dtype)], axis=-1)
    return out.reshape(valid.shape[:-1] + (2 * VEL_FEATURES,)).astype(np.float32)


class VelocityObserver:
    """One ``LeaderTracker`` for ``(B, F)`` followers: ``augment(obs)`` folds in a frame of
    env observations ``(B, F, OBS_DIM)`` and returns them with the features appended."""

    def __init__(self, config, batch_shape: tuple[int, int]):
        self.tracker = LeaderTracker.from_config(config, tuple(batch_shape))
        self.model = self.tracker.model
        self.v_max = float(self.model.drive.upper[0])

    def reset(self, mask: np.ndarray | None = None) -> None:
        self.tracker.reset(mask)

    def augment(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.shape != self.tracker.batch_shape + (OBS_DIM,):
            raise ValueError(
                f"observations of shape {obs.shape}; expected {self.tracker.batch_shape} "
                f"followers x ({OBS_DIM},) env observations"
            )
        track = self.tracker.update(decode_observation(obs, self.model))
        feats = velocity_features(track.vel_body, track.vel_valid, self.v_max)
        return np.concatenate([obs.astype(np.float32), feats], axis=-1)


class VelocityObsPolicy(Policy):
    """A velocity-observing model at evaluation: the features appended to every frame, then
    the learned policy (which normalises and acts on the longer observation)."""

    def __init__(self, config, agents, num_envs=1, *, learned: Policy):
        super().__init__(config, agents, num_envs)
        self.learned = learned
        self.observer = VelocityObserver(config, (num_envs, len(self.agents)))
        self.name = learned.name

    def reset(self, mask=None, seed=None) -> None:
        self.observer.reset(mask)
        self.learned.reset(mask, seed)

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        return self.learned.act_batch(self.observer.augment(obs))


def observe_factory(factory, observe: str):
    """Wrap a learned-policy factory ``env -> Policy`` for ``observe`` (unchanged for
    ``"env"``)."""
    if not extra_dim(observe):
        return factory

    def make(env) -> VelocityObsPolicy:
        return VelocityObsPolicy.for_env(env, learned=factory(env))

    return make
