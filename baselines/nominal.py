"""The paper's nominal controller, eq. (14), on the distance-based formation law of ref. [9].

    f_i = K sum_{j in N_i} (||r_j||^2 - d_ij^2) r_j           (in the follower's frame F_i)
    u_i = [h_i^T; h_i_perp^T] f_i = (f_x, f_y)                 (eq. 14 expressed in F_i)

Everything comes from the camera: ``r_j`` is reconstructed from pixels (inverse of eq. 6) and
carried forward by dead reckoning while a leader is out of view; the controller never uses a
world pose (``[estimator]`` sets how leaders are tracked). Optionally the estimated leader
velocity is fed forward, as the input that would cancel it in the relative kinematics.
"""

from __future__ import annotations

import numpy as np

from visform.baselines.policy import Policy
from visform.safety.estimation import FollowerModel, LeaderTracker, decode_observation


def nominal_input(
    rel_body: np.ndarray,
    desired: np.ndarray,
    slot_mask: np.ndarray,
    gain: float,
    vel_leader_body: np.ndarray | None = None,
) -> np.ndarray:
    """eq. (14): ``(v, omega)`` ``(..., 2)`` from leader positions ``(..., 2, 2)`` in F_i.

    ``slot_mask`` ``(..., 2)`` selects the slots that hold a (tracked) leader; the others are
    ignored whatever they hold. With ``vel_leader_body`` a feed-forward is added: per leader
    the input that would hold its relative position still, ``M(r) u_ff = -w`` (the relative
    kinematics, docs/design.md), i.e. ``omega_ff = w_y / x_F``, ``v_ff = w_x + y_F omega_ff``,
    averaged over the leaders.
    """
    rel = np.where(slot_mask[..., None], rel_body, 0.0)
    sq = rel[..., 0] ** 2 + rel[..., 1] ** 2
    weight = np.where(slot_mask, gain * (sq - desired**2), 0.0)
    f = np.sum(weight[..., None] * rel, axis=-2)
    if vel_leader_body is not None:
        w = np.where(slot_mask[..., None], vel_leader_body, 0.0)
        x = np.where(slot_mask & (rel[..., 0] > 0), rel[..., 0], np.inf)  # no leader: no term
        omega_ff = w[..., 1] / x
        v_ff = np.where(np.isfinite(x), w[..., 0] + rel[..., 1] * omega_ff, 0.0)
        count = np.maximum(np.sum(np.isfinite(x), axis=-1), 1)
        f = f + np.stack((v_ff.sum(axis=-1), omega_ff.sum(axis=-1)), axis=-1) / count[..., None]
    return f


class NominalController(Policy):
    """eq. (14) from camera measurements only; ``gain``/``feedforward`` default to
    ``[controller]`` of the scenario. The env clips actions to the actuator limits."""

    name = "nominal"

    def __init__(
        self,
        config,
        agents,
        num_envs: int = 1,
        gain: float | None = None,
        feedforward: bool | None = None,
    ):
        super().__init__(config, agents, num_envs)
        self.gain = config.controller.gain if gain is None else float(gain)
        self.feedforward = config.controller.feedforward if feedforward is None else feedforward
        if not (np.isfinite(self.gain) and self.gain > 0):
            raise ValueError(f"gain: expected > 0, got {gain!r}")
        self.model = FollowerModel.from_config(config)
        # a controller keeps steering on its dead-reckoned estimate however long a leader is
        # out of view (coast_frames=None); it has nothing better to steer on
        self.tracker = LeaderTracker.from_config(
            config, (num_envs, len(self.agents)), coast_frames=None
        )

    def reset(self, mask=None, seed=None) -> None:
        self.tracker.reset(mask)

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        meas = decode_observation(obs, self.model)
        track = self.tracker.update(meas)
        u = nominal_input(
            track.rel_body,
            meas.desired,
            track.tracked,
            self.gain,
            track.vel_body if self.feedforward else None,
        )
        return np.clip(self.model.input_to_action(u), -1.0, 1.0).astype(np.float32)
