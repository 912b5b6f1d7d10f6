"""What a follower can know: its observation decoded, and its leaders tracked over time.

A follower has no communication and no world pose. From its image it reconstructs each
leader's relative position (inverse of eq. 6, with the intrinsics it *assumes*); from two
successive frames and its own odometry it estimates the leader's velocity (Sec. 3.2, "VO and
IMU"), removing its own motion exactly with the relative kinematics (DESIGN.md). When a leader
is out of view the track is carried forward by the same relative kinematics (dead reckoning).
With a known camera latency of ``d`` frames the delayed measurement is propagated to the
present with the follower's own last ``d`` inputs.

``LeaderTracker`` keeps that small state for any batch shape ``(..., F)``; the maths is the
pure functions of ``camera`` and ``dynamics``. The nominal controller and the shield both use it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from visform_env.camera import Intrinsics, backproject, rotate_world_to_body
from visform_env.config import ScenarioConfig
from visform_env.core import SLOT_FEATURES
from visform_env.dynamics import leader_velocity_body, predict_relative, transition_matrix


@dataclass(frozen=True)
class FollowerModel:
    """A follower's knowledge of itself: the camera as calibrated (possibly wrong), its
    actuator limits, the control period and the camera latency."""

    intr: Intrinsics
    lower: np.ndarray
    upper: np.ndarray
    dt: float
    delay: int

    @classmethod
    def from_config(cls, config: ScenarioConfig) -> FollowerModel:
        return cls(
            intr=config.camera.intrinsics(config.noise.focal_scale),
            lower=np.array(config.robot.lower),
            upper=np.array(config.robot.upper),
            dt=config.episode.dt,
            delay=config.noise.delay_frames,
        )

    def action_to_input(self, action: np.ndarray) -> np.ndarray:
        a = np.clip(action, -1.0, 1.0)
        return self.lower + 0.5 * (a + 1.0) * (self.upper - self.lower)

    def input_to_action(self, u: np.ndarray) -> np.ndarray:
        return 2.0 * (u - self.lower) / (self.upper - self.lower) - 1.0


@dataclass(frozen=True)
class Measurement:
    """A decoded observation, batch shape ``(...)`` of followers."""

    pixel: np.ndarray  # (..., 2, 2) centred pixels per slot
    seen: np.ndarray  # (..., 2) detected
    desired: np.ndarray  # (..., 2) desired distance, 0 for an empty slot
    slot_mask: np.ndarray  # (..., 2) slot holds a leader
    u_last: np.ndarray  # (..., 2) own last applied (v, omega)


def decode_observation(obs: np.ndarray, model: FollowerModel) -> Measurement:
    """Invert ``FormationCore.observe`` for observations ``(..., OBS_DIM)``."""
    obs = np.asarray(obs, dtype=np.float64)
    slots = obs[..., : 2 * SLOT_FEATURES].reshape(obs.shape[:-1] + (2, SLOT_FEATURES))
    pixel = np.stack((slots[..., 0] * model.intr.a, slots[..., 1] * model.intr.b), axis=-1)
    desired = slots[..., 3]
    return Measurement(
        pixel=pixel,
        seen=slots[..., 2] > 0.5,
        desired=desired,
        slot_mask=desired > 0,
        u_last=model.action_to_input(obs[..., 2 * SLOT_FEATURES :]),
    )


@dataclass(frozen=True)
class Track:
    """Current estimates per slot, batch shape ``(..., 2)``."""

    rel_body: np.ndarray  # (..., 2, 2) leader position in F_i now (0 where not tracked)
    vel_body: np.ndarray  # (..., 2, 2) leader world velocity in F_i now (0 where unknown)
    cov: np.ndarray  # (..., 2, 4, 4) covariance of (rel_body, vel_body)
    measured: np.ndarray  # (..., 2) the newest frame detected this leader
    tracked: np.ndarray  # (..., 2) detected now, or missed for at most ``coast_frames`` frames
    vel_valid: np.ndarray  # (..., 2) the velocity rests on at least two detections


#: Prior standard deviation of a newly seen leader's velocity (m/s), Kalman filter.
VEL_PRIOR_STD = 2.0
#: Pixel noise floor (px) so that a noise-free camera still gives a well-posed filter.
PIXEL_STD_FLOOR = 0.01


def backproject_jacobian(rel_body: np.ndarray, pixel: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """``d rel_body / d(m, n)`` of the inverse of eq. (6), ``(..., 2, 2)``."""
    x = rel_body[..., 0]
    dx_dn = x * x / (intr.a_n * intr.feature_height)
    J = np.zeros(rel_body.shape[:-1] + (2, 2))
    J[..., 0, 1] = dx_dn
    J[..., 1, 0] = -x / intr.a_m
    J[..., 1, 1] = -pixel[..., 0] / intr.a_m * dx_dn
    return J


class LeaderTracker:
    """Relative positions and leader velocities from successive frames and odometry.

    ``method``: ``"difference"`` (two frames, Sec. 3.2, exact for a leader of constant velocity)
    or ``"kalman"`` (constant-velocity Kalman filter; use it with a noisy camera).
    """

    def __init__(
        self,
        model: FollowerModel,
        batch_shape: tuple[int, ...],
        method: str = "difference",
        smoothing: float = 0.0,
        coast_frames: int | None = 5,
        accel_std: float = 2.0,
        pixel_var: float = 0.0,
    ):
        if method not in ("difference", "kalman"):
            raise ValueError(f"method: expected 'difference' or 'kalman', got {method!r}")
        if not 0.0 <= smoothing < 1.0:
            raise ValueError(f"smoothing: expected a weight in [0, 1), got {smoothing!r}")
        self.model = model
        self.method = method
        self.smoothing = smoothing
        self.coast = np.inf if coast_frames is None else coast_frames
        self.batch_shape = tuple(batch_shape)
        self.pixel_var = max(pixel_var, PIXEL_STD_FLOOR**2)
        dt = model.dt
        q = accel_std**2
        eye = np.eye(2)
        self._Q = np.block(
            [[q * dt**4 / 4 * eye, q * dt**3 / 2 * eye], [q * dt**3 / 2 * eye, q * dt**2 * eye]]
        )
        slot = self.batch_shape + (2,)
        self._rel = np.zeros(slot + (2,))  # estimate at the measurement time (k - delay)
        self._vel = np.zeros(slot + (2,))
        self._P = np.zeros(slot + (4, 4))
        self._age = np.full(slot, np.inf)  # frames since the last detection
        self._count = np.zeros(slot, dtype=np.int64)  # detections in this track
        self._vel_valid = np.zeros(slot, dtype=bool)
        # own inputs, newest first: u_hist[j] = u_{k-1-j}
        self._u_hist = np.zeros((model.delay + 1,) + self.batch_shape + (2,))
        self._fresh = np.ones(self.batch_shape, dtype=bool)

    @classmethod
    def from_config(cls, config: ScenarioConfig, batch_shape, coast_frames: int | None = -1):
        """The tracker ``[estimator]`` describes; ``coast_frames=-1`` takes it from there."""
        est, noise = config.estimator, config.noise
        return cls(
            FollowerModel.from_config(config),
            batch_shape,
            method=est.method,
            smoothing=est.smoothing,
            coast_frames=est.coast_frames if coast_frames == -1 else coast_frames,
            accel_std=est.accel_std,
            pixel_var=noise.pixel_std**2 + (1 / 12 if noise.round_pixels else 0.0),
        )

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Forget the tracks in ``mask`` (all if None), e.g. at an env reset. ``mask`` may cover
        the leading batch dims only (``(B,)`` for a ``(B, F)`` tracker)."""
        if mask is None:
            m = np.ones(self.batch_shape, dtype=bool)
        else:
            m = np.asarray(mask, dtype=bool)
            m = np.broadcast_to(
                m.reshape(m.shape + (1,) * (len(self.batch_shape) - m.ndim)), self.batch_shape
            )
        self._rel[m] = 0.0
        self._vel[m] = 0.0
        self._P[m] = 0.0
        self._age[m] = np.inf
        self._count[m] = 0
        self._vel_valid[m] = False
        self._u_hist[:, m] = 0.0
        self._fresh[m] = True

    def update(self, meas: Measurement) -> Track:
        """Fold in a new frame; returns the estimates at the present time."""
        model = self.model
        fresh = self._fresh[..., None]
        self._u_hist[1:] = self._u_hist[:-1]
        self._u_hist[0] = np.where(self._fresh[..., None], 0.0, meas.u_last)
        u_meas = self._u_hist[model.delay][..., None, :]  # input over the step before the frame

        rel_meas, ok = backproject(meas.pixel, model.intr)
        seen = meas.seen & ok & meas.slot_mask
        alive = (self._age < np.inf) & ~fresh  # a track exists from earlier frames
        # previous estimate carried to this frame's time by the relative kinematics
        rel_pred = predict_relative(self._rel, self._vel, u_meas, model.dt)
        # the same world velocity, seen from the frame rotated by the follower's own turn
        vel_pred = rotate_world_to_body(self._vel, u_meas[..., 1] * model.dt)
        F = transition_matrix(u_meas, model.dt)
        P_pred = F @ self._P @ np.swapaxes(F, -1, -2) + self._Q
        # measurement noise of the back-projected position, from the pixel noise
        Jb = backproject_jacobian(rel_meas, meas.pixel, model.intr)
        Rz = self.pixel_var * Jb @ np.swapaxes(Jb, -1, -2)
        if self.method == "kalman":
            rel, vel, P, valid = self._kalman(seen, alive, rel_meas, rel_pred, vel_pred, P_pred, Rz)
        else:
            rel, vel, P, valid = self._difference(
                seen, alive, rel_meas, rel_pred, vel_pred, u_meas, P_pred, Rz
            )
        self._age = np.where(seen, 0.0, self._age + 1)
        tracked = np.isfinite(self._age) & (self._age <= self.coast)
        self._count = np.where(tracked, self._count + seen, 0)
        self._rel = np.where(tracked[..., None], rel, 0.0)
        self._vel = np.where(tracked[..., None], vel, 0.0)
        self._P = np.where(tracked[..., None, None], 0.5 * (P + np.swapaxes(P, -1, -2)), 0.0)
        self._vel_valid = valid & tracked
        self._age = np.where(tracked, self._age, np.inf)
        self._fresh[...] = False

        rel, vel, P = self._rel, self._vel, self._P
        for j in range(model.delay - 1, -1, -1):  # latency compensation, oldest input first
            u = self._u_hist[j][..., None, :]
            rel = np.where(tracked[..., None], predict_relative(rel, vel, u, model.dt), 0.0)
            vel = rotate_world_to_body(vel, u[..., 1] * model.dt)
            F = transition_matrix(u, model.dt)
            P = F @ P @ np.swapaxes(F, -1, -2) + self._Q
        return Track(
            rel_body=rel,
            vel_body=vel,
            cov=P,
            measured=seen,
            tracked=tracked,
            vel_valid=self._vel_valid.copy(),
        )

    def _difference(self, seen, alive, rel_meas, rel_pred, vel_pred, u_meas, P_pred, Rz):
        dt = self.model.dt
        both = seen & alive & (self._age == 0)  # this frame and the previous one
        vel_new = leader_velocity_body(self._rel, rel_meas, u_meas, dt)
        lam = self.smoothing
        smooth = (both & self._vel_valid)[..., None]
        vel_new = np.where(smooth, lam * vel_pred + (1 - lam) * vel_new, vel_new)
        coasting = alive & ~both
        vel = np.where(both[..., None], vel_new, np.where(coasting[..., None], vel_pred, 0.0))
        rel = np.where(seen[..., None], rel_meas, rel_pred)
        # covariance of a two-frame difference (both frames with noise Rz), else the prior
        P_diff = np.block([[Rz, Rz / dt], [Rz / dt, 2 * Rz / dt**2]])
        P_first = np.zeros_like(P_pred)
        P_first[..., :2, :2] = Rz
        P_first[..., 2:, 2:] = VEL_PRIOR_STD**2 * np.eye(2)
        P = np.where(
            both[..., None, None], P_diff, np.where(seen[..., None, None], P_first, P_pred)
        )
        return rel, vel, P, both | (coasting & self._vel_valid)

    def _kalman(self, seen, alive, rel_meas, rel_pred, vel_pred, P_pred, Rz):
        x_pred = np.concatenate((rel_pred, vel_pred), axis=-1)
        S = P_pred[..., :2, :2] + Rz
        K = P_pred[..., :, :2] @ np.linalg.inv(np.where(seen[..., None, None], S, np.eye(2)))
        innov = rel_meas - rel_pred
        x_upd = x_pred + np.einsum("...ij,...j->...i", K, innov)
        P_upd = P_pred - K @ P_pred[..., :2, :]
        # a new track starts at the measurement with a broad velocity prior
        P_new = np.zeros_like(P_pred)
        P_new[..., :2, :2] = Rz
        P_new[..., 2:, 2:] = VEL_PRIOR_STD**2 * np.eye(2)
        x_new = np.concatenate((rel_meas, np.zeros_like(rel_meas)), axis=-1)
        upd = (seen & alive)[..., None]
        new = (seen & ~alive)[..., None]
        x = np.where(upd, x_upd, np.where(new, x_new, x_pred))
        P = np.where(upd[..., None], P_upd, np.where(new[..., None], P_new, P_pred))
        return x[..., :2], x[..., 2:], P, alive & (self._count + seen >= 2)
