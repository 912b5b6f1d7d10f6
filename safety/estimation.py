"""What a follower can know: its observation decoded, and its leaders tracked over time.

A follower has no communication and no world pose. From its image it reconstructs each
leader's relative position (inverse of eq. 6, with the intrinsics it *assumes*); from two
successive frames and its own odometry it estimates the leader's velocity (Sec. 3.2, "VO and
IMU"), removing its own motion exactly with the relative kinematics (docs/design.md). When a leader
is out of view the track is carried forward by the same relative kinematics (dead reckoning).
With a known camera latency of ``d`` frames the delayed measurement is propagated to the
present with the follower's own last ``d`` inputs.

``LeaderTracker`` keeps that small state for any batch shape ``(..., F)``; the maths is the
pure functions of ``camera`` and ``dynamics``. The nominal controller and the shield both use it;
the env never does, so it lives in the safety layer. ``decode_observation`` lives here too: the
env owns the layout (``visform_env.core.SLOT_FEATURES``, ``FormationCore.observe``), but reading
it back is the follower's act, done with its ``FollowerModel`` (its own calibration and input
box), and only the tracker's users need it.

(Just over 400 lines: one job, what a follower knows of its leaders; the tracker's compiled
kernel sits beside the class that owns its state.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from visform_env.camera import (
    Intrinsics,
    backproject_jacobian_point,
    backproject_point,
    project_point,
    rotate_to_body,
)
from visform_env.config import ScenarioConfig
from visform_env.core import OBS_DIM, SLOT_FEATURES
from visform_env.dynamics import (
    Drive,
    DrivenMixin,
    action_to_input_point,
    leader_velocity_terms,
    predict_point,
    predict_terms,
    propagate_covariance,
    step_terms,
)
from visform_env.jit import borrowed, chunk_count, chunked, njit, prange


@dataclass(frozen=True)
class FollowerModel(DrivenMixin):
    """A follower's knowledge of itself: the camera as calibrated (possibly wrong), its
    actuator limits, the control period and the camera latency."""

    intr: Intrinsics
    drive: Drive
    delay: int

    @classmethod
    def from_config(cls, config: ScenarioConfig) -> FollowerModel:
        return cls(
            intr=config.camera.intrinsics(config.noise.focal_scale),
            drive=config.drive(),
            delay=config.noise.delay_frames,
        )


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
    obs = np.asarray(obs)
    if obs.ndim < 1 or obs.shape[-1] != OBS_DIM:  # the kernel reads OBS_DIM values a row
        raise ValueError(f"observations of shape {obs.shape}; expected (..., {OBS_DIM})")
    lead = obs.shape[:-1]
    n = int(np.prod(lead, dtype=np.int64))
    pixel, seen = np.empty(lead + (2, 2)), np.empty(lead + (2,), dtype=np.bool_)
    desired, u_last = np.empty(lead + (2,)), np.empty(lead + (2,))
    decode_flat(obs.reshape(n, OBS_DIM), model, pixel.reshape(n, 2, 2), seen.reshape(n, 2),
                desired.reshape(n, 2), u_last.reshape(n, 2))  # fmt: skip
    return Measurement(
        pixel=pixel, seen=seen, desired=desired, slot_mask=desired > 0, u_last=u_last
    )


def decode_flat(obs: np.ndarray, model: FollowerModel, pixel, seen, desired, u_last) -> None:
    """``decode_observation`` of ``(n, OBS_DIM)`` observations into flat ``(n, 2, 2)``,
    ``(n, 2)`` x 3 arrays (reused between steps by ``SafetyFilter``)."""
    _decode_kernel(np.ascontiguousarray(obs, dtype=np.float64), model.intr.a, model.intr.b,
                   model.drive.lower, model.drive.upper, pixel, seen, desired, u_last)  # fmt: skip


@njit
def _decode_kernel(obs, a, b, lower, upper, pixel, seen, desired, u_last):
    """The inverse of ``FormationCore.observe``'s layout (see ``visform_env.core``)."""
    for i in range(obs.shape[0]):
        for s in range(2):
            o = s * SLOT_FEATURES
            pixel[i, s, 0] = obs[i, o] * a
            pixel[i, s, 1] = obs[i, o + 1] * b
            seen[i, s] = obs[i, o + 2] > 0.5
            desired[i, s] = obs[i, o + 3]
        for c in range(2):
            u_last[i, c] = action_to_input_point(
                obs[i, 2 * SLOT_FEATURES + c], lower[c], upper[c]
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
    age: np.ndarray  # (..., 2) frames since the last detection (0: seen now, inf: no track)
    innovation: np.ndarray  # (..., 2, 2) predicted minus observed pixel (NaN: no prediction)


#: Prior standard deviation of a newly seen leader's velocity (m/s), Kalman filter.
VEL_PRIOR_STD = 2.0
#: The ``smoothing`` weight that makes the two-frame update ``2 w_k - w_{k-1}``.
EXTRAPOLATE = -1.0
#: Pixel noise floor (px) so that a noise-free camera still gives a well-posed filter.
PIXEL_STD_FLOOR = 0.01


class LeaderTracker:
    """Relative positions and leader velocities from successive frames and odometry.

    ``method``: ``"difference"`` (two frames, Sec. 3.2, exact for a leader of constant velocity;
    after missed frames, the detections on either side of the gap: ``gap_velocity_point``),
    ``"extrapolate"`` (the two-frame velocity extrapolated to the middle of the next step by its
    change since the previous pair, ``2 w_k - w_{k-1}``: exact to first order for a leader of
    constant acceleration, at about five times the difference's noise variance; its covariance
    is left the difference's, so ``shield.robust`` underestimates its noise)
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
        max_speed: np.ndarray | float = np.inf,
    ):
        if method not in ("difference", "kalman", "extrapolate"):
            raise ValueError(
                f"method: expected 'difference', 'kalman' or 'extrapolate', got {method!r}"
            )
        if not 0.0 <= smoothing < 1.0:
            raise ValueError(f"smoothing: expected a weight in [0, 1), got {smoothing!r}")
        self.model = model
        self.method = method
        self.smoothing = smoothing
        self._lam = EXTRAPOLATE if method == "extrapolate" else smoothing
        self.coast = np.inf if coast_frames is None else coast_frames
        self.batch_shape = tuple(batch_shape)
        self.pixel_var = max(pixel_var, PIXEL_STD_FLOOR**2)
        self.q = accel_std**2
        # the state in two blocks (named slots: ``TS_*``): per leader slot the estimate at the
        # measurement time (k - delay), the last two-frame difference in F_i now, the frames
        # since the last detection, the detections in this track and whether the velocity rests
        # on two of them (1.0/0.0); and each slot's covariance of (rel, vel)
        self._state = np.zeros(self.batch_shape + (2, len(TRACK_STATE)))
        self._state[..., TS_AGE] = np.inf
        self._P = np.zeros(self.batch_shape + (2, 4, 4))
        # own inputs, newest first: u_hist[j] = u_{k-1-j}
        self._u_hist = np.zeros((model.delay + 1,) + self.batch_shape + (2,))
        self._fresh = np.ones(self.batch_shape, dtype=bool)
        # each slot's leader speed bound (m/s; ``bound_speed_point``; inf: none), a constant
        self._state[..., TS_VMAX] = np.broadcast_to(np.asarray(max_speed, np.float64),
                                                    self.batch_shape + (2,))  # fmt: skip
        n = self._n = int(np.prod(self.batch_shape, dtype=np.int64))
        self._flat = self._views()
        self._chunks = chunk_count(n)
        intr = model.intr
        self._params = np.array([intr.a_m, intr.a_n, intr.feature_height, model.dt, self._lam,
                                 self.coast, self.q, self.pixel_var], np.float64)  # fmt: skip
        # the integers, typed: the latency in frames and whether the method is the Kalman filter
        self._flags = np.array([model.delay, method == "kalman"], np.int64)

    def _views(self) -> tuple[np.ndarray, ...]:
        """Flat views of the state for the kernel (the same memory as the state arrays)."""
        n = self._n
        return (
            self._state.reshape(n, 2, len(TRACK_STATE)),
            self._P.reshape(n, 2, 4, 4),
            self._u_hist.reshape(self.model.delay + 1, n, 2),
            self._fresh.reshape(n),
        )

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["_flat"]  # views would unpickle as copies, cut off from the state
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._flat = self._views()

    @classmethod
    def from_config(cls, config: ScenarioConfig, batch_shape, coast_frames: int | None = -1,
                    max_speed: np.ndarray | float = np.inf):  # fmt: skip
        """The tracker ``[estimator]`` describes; ``coast_frames=-1`` takes it from there;
        ``max_speed``: each slot's leader speed bound (``bound_speed_point``)."""
        est = config.estimator
        return cls(
            FollowerModel.from_config(config),
            batch_shape,
            method=est.method,
            smoothing=est.smoothing,
            coast_frames=est.coast_frames if coast_frames == -1 else coast_frames,
            accel_std=est.accel_std,
            # the contract's (its one owner): the shield's tightening and innovation allowance
            # read the same number
            pixel_var=config.resolved_contract.pixel_variance,
            max_speed=max_speed,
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
        vmax = self._state[..., TS_VMAX].copy()  # a bound, not a track: kept
        self._state[m] = 0.0
        self._state[m, :, TS_AGE] = np.inf
        self._state[..., TS_VMAX] = vmax
        self._P[m] = 0.0
        self._u_hist[:, m] = 0.0
        self._fresh[m] = True

    def update(self, meas: Measurement) -> Track:
        """Fold in a new frame; returns the estimates at the present time."""
        n = self._n
        out = self.outputs(n)
        self.update_flat(
            _c(meas.pixel, np.float64).reshape(n, 2, 2), _c(meas.seen, np.bool_).reshape(n, 2),
            _c(meas.slot_mask, np.bool_).reshape(n, 2), _c(meas.u_last, np.float64).reshape(n, 2),
            out,
        )  # fmt: skip
        return track_of(out, self.batch_shape)

    @staticmethod
    def outputs(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fresh output blocks of ``update_flat`` for ``n`` followers: the estimates ``(n, 2,
        len(TRACK_OUT))`` (slots ``TE_*``), the covariances ``(n, 2, 4, 4)`` and the flags ``(n,
        2, len(TRACK_FLAGS))`` (slots ``TF_*``)."""
        return (np.empty((n, 2, len(TRACK_OUT))), np.empty((n, 2, 4, 4)),
                np.empty((n, 2, len(TRACK_FLAGS)), np.bool_))  # fmt: skip

    def update_flat(self, pixel, seen, slot_mask, u_last, out) -> None:
        """``update`` on flat arrays: a frame ``(n, 2, 2)``, ``(n, 2)``, ``(n, 2)``, ``(n, 2)``
        (float64, bool, bool, float64, contiguous) in, the estimates written into ``out``, the
        blocks of ``outputs`` (the ``Track`` fields: position, velocity, innovation and age in
        the first, the covariances, then measured, tracked and velocity-valid). What
        ``SafetyFilter`` calls every step, into blocks it reuses."""
        state, P, u_hist, fresh = self._flat
        track_kernel(pixel, seen, slot_mask, u_last, state, P, u_hist, fresh, self._params,
                     self._flags, *out, self._chunks)  # fmt: skip


#: The tracker kernel's scalars, one float64 array (``LeaderTracker._params``) read by these
#: names: the camera's intrinsics, ``dt``, ``[estimator]``'s smoothing weight (negative:
#: ``EXTRAPOLATE``), coast frames, ``accel_std`` squared and the pixel noise variance.
TRACK_PARAMS = ("a_m", "a_n", "feature_height", "dt", "smoothing", "coast_frames", "accel_var",
                "pixel_var")  # fmt: skip
(T_A_M, T_A_N, T_FEATURE_HEIGHT, T_DT, T_SMOOTHING, T_COAST_FRAMES, T_ACCEL_VAR,
 T_PIXEL_VAR) = range(len(TRACK_PARAMS))  # fmt: skip
#: Its integers, one int64 array (``LeaderTracker._flags``): the latency in frames and
#: whether ``[estimator]``'s method is the Kalman filter.
TRACK_INTS = ("delay", "kalman")
TI_DELAY, TI_KALMAN = range(len(TRACK_INTS))
#: The tracker's state block ``(n, 2, len(TRACK_STATE))``, per leader slot: the estimate
#: (position, world velocity in F_i) at the measurement's time, the last two-frame difference,
#: the frames since the last detection (inf: no track), the detections in this track (a whole
#: number), whether the velocity rests on two of them (1.0 or 0.0), and the leader's speed
#: bound (m/s, a constant; ``bound_speed_point``).
TRACK_STATE = ("rx", "ry", "vx", "vy", "dx", "dy", "age", "count", "vvalid", "vmax")
(TS_RX, TS_RY, TS_VX, TS_VY, TS_DX, TS_DY, TS_AGE, TS_COUNT, TS_VVALID,
 TS_VMAX) = range(len(TRACK_STATE))  # fmt: skip
#: The tracker's output block ``(n, 2, len(TRACK_OUT))`` per slot: the estimate carried to now,
#: the innovation (predicted minus observed pixel; NaN: no prediction) and the age (frames).
TRACK_OUT = ("rx", "ry", "vx", "vy", "innov_m", "innov_n", "age")
TE_RX, TE_RY, TE_VX, TE_VY, TE_IX, TE_IY, TE_AGE = range(len(TRACK_OUT))
#: Its flags block ``(n, 2, len(TRACK_FLAGS))``: detected in the newest frame, tracked (seen
#: now or coasting within ``coast_frames``), the velocity resting on two detections.
TRACK_FLAGS = ("measured", "tracked", "vvalid")
TF_MEASURED, TF_TRACKED, TF_VVALID = range(len(TRACK_FLAGS))


def track_of(out: tuple[np.ndarray, np.ndarray, np.ndarray], batch_shape: tuple[int, ...]) -> Track:
    """``update_flat``'s output blocks (``LeaderTracker.outputs``) as a ``Track`` of batch shape
    ``batch_shape`` (views of the blocks, the age a copy)."""
    est, P, flags = (x.reshape(tuple(batch_shape) + x.shape[1:]) for x in out)
    return Track(rel_body=est[..., TE_RX:TE_RY + 1], vel_body=est[..., TE_VX:TE_VY + 1],
                 cov=P, measured=flags[..., TF_MEASURED], tracked=flags[..., TF_TRACKED],
                 vel_valid=flags[..., TF_VVALID], age=est[..., TE_AGE].copy(),
                 innovation=est[..., TE_IX:TE_IY + 1])  # fmt: skip


def _c(x: np.ndarray, dtype) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=dtype)


@njit
def _track_span(lo, hi, pixel, seen_in, slot_mask, u_last, state, P, u_hist, fresh, prm, flags,
                out, out_P, out_flags):  # fmt: skip
    """Followers ``lo..hi-1`` of ``track_kernel``: its serial path, and each chunk of its
    parallel one (compiled once for both: ``jit.chunked``'s ``span``). The arrays are
    borrowed (``jit.borrowed``)."""
    pixel, seen_in, slot_mask = borrowed(pixel), borrowed(seen_in), borrowed(slot_mask)
    u_last, state, P = borrowed(u_last), borrowed(state), borrowed(P)
    u_hist, fresh, prm, flags = borrowed(u_hist), borrowed(fresh), borrowed(prm), borrowed(flags)
    out, out_P, out_flags = borrowed(out), borrowed(out_P), borrowed(out_flags)
    a_m, a_n, hf, dt = prm[T_A_M], prm[T_A_N], prm[T_FEATURE_HEIGHT], prm[T_DT]
    delay, kalman, lam = flags[TI_DELAY], flags[TI_KALMAN] != 0, prm[T_SMOOTHING]
    coast, q, pix_var = prm[T_COAST_FRAMES], prm[T_ACCEL_VAR], prm[T_PIXEL_VAR]
    Rz = np.empty((2, 2))
    Pp = np.empty((4, 4))
    Pn = np.empty((4, 4))
    x = np.empty(4)
    for i in range(lo, hi):
        new_track = fresh[i]
        for j in range(delay, 0, -1):
            u_hist[j, i, 0], u_hist[j, i, 1] = u_hist[j - 1, i, 0], u_hist[j - 1, i, 1]
        u_hist[0, i, 0] = 0.0 if new_track else u_last[i, 0]
        u_hist[0, i, 1] = 0.0 if new_track else u_last[i, 1]
        vm, wm = (
            u_hist[delay, i, 0],
            u_hist[delay, i, 1],
        )  # input over the step before the frame
        phi = wm * dt
        # shared by both leaders: the step before the frame and the follower's turn over it
        T = step_terms(vm, wm, dt)
        c_phi, s_phi = math.cos(phi), math.sin(phi)
        for s in range(2):
            # this slot's state, read once (the slots by name)
            rx0, ry0, vx0, vy0 = (state[i, s, TS_RX], state[i, s, TS_RY], state[i, s, TS_VX],
                                  state[i, s, TS_VY])  # fmt: skip
            age, vvalid = state[i, s, TS_AGE], state[i, s, TS_VVALID] != 0.0
            mx, my, ok = backproject_point(pixel[i, s, 0], pixel[i, s, 1], a_m, a_n, hf)
            # a corrupted (non-finite) pixel is no detection: it would poison the track
            ok = ok and math.isfinite(mx) and math.isfinite(my)
            seen = seen_in[i, s] and ok and slot_mask[i, s]
            alive = age < np.inf and not new_track  # a track from earlier frames
            # the previous estimate carried to this frame's time by the relative kinematics
            px, py = predict_terms(rx0, ry0, vx0, vy0, dt, T)
            # the same world velocity, seen from the frame turned by the follower's own turn
            qx, qy = _turned(vx0, vy0, c_phi, s_phi)
            dqx, dqy = _turned(state[i, s, TS_DX], state[i, s, TS_DY], c_phi, s_phi)
            ndx, ndy = dqx, dqy
            out[i, s, TE_IX] = out[i, s, TE_IY] = math.nan
            if seen and alive and vvalid:
                pm, pn, front = project_point(px, py, a_m, a_n, hf)
                out[i, s, TE_IX] = pm - pixel[i, s, 0] if front else math.inf
                out[i, s, TE_IY] = pn - pixel[i, s, 1] if front else math.inf
            if kalman or not seen:  # the difference estimate replaces it when seen
                propagate_covariance(P[i, s], phi, dt, q, Pp)
            # measurement noise of the back-projected position, from the pixel noise
            dx_dn, dy_dm, dy_dn = backproject_jacobian_point(mx, pixel[i, s, 0], a_m, a_n, hf)
            Rz[0, 0] = pix_var * dx_dn * dx_dn
            Rz[0, 1] = Rz[1, 0] = pix_var * dx_dn * dy_dn
            Rz[1, 1] = pix_var * (dy_dm * dy_dm + dy_dn * dy_dn)
            if kalman:
                upd, first = seen and alive, seen and not alive
                if upd:
                    s00, s01 = Pp[0, 0] + Rz[0, 0], Pp[0, 1] + Rz[0, 1]
                    s10, s11 = Pp[1, 0] + Rz[1, 0], Pp[1, 1] + Rz[1, 1]
                    det = s00 * s11 - s01 * s10
                    i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
                    ex, ey = mx - px, my - py
                    x[0], x[1], x[2], x[3] = px, py, qx, qy
                    for r in range(4):  # K = P[:, :2] S^-1; x += K e; P -= K P[:2, :]
                        k0 = Pp[r, 0] * i00 + Pp[r, 1] * i10
                        k1 = Pp[r, 0] * i01 + Pp[r, 1] * i11
                        x[r] += k0 * ex + k1 * ey
                        for c in range(4):
                            Pn[r, c] = Pp[r, c] - (k0 * Pp[0, c] + k1 * Pp[1, c])
                    nrx, nry, nvx, nvy = x[0], x[1], x[2], x[3]
                elif first:  # a new track starts at the measurement with a broad prior
                    nrx, nry, nvx, nvy = mx, my, 0.0, 0.0
                    _prior(Rz, Pn)
                else:
                    nrx, nry, nvx, nvy = px, py, qx, qy
                    _copy44(Pp, Pn)
                valid = alive and state[i, s, TS_COUNT] + seen >= 2
            else:
                # this frame and the track's last detection, g = age + 1 frames apart
                both = seen and alive
                coasting = alive and not both
                if both:
                    g = age + 1.0
                    if age == 0.0:  # the previous frame: the two-frame difference
                        nvx, nvy = leader_velocity_terms(rx0, ry0, mx, my, dt, T, c_phi, s_phi)
                    else:  # after a gap: its mean velocity (``gap_velocity_point``)
                        nvx, nvy = gap_velocity_point(qx, qy, mx - px, my - py, g * dt)
                    ndx, ndy = nvx, nvy
                    if vvalid and lam > 0.0:
                        nvx, nvy = lam * qx + (1 - lam) * nvx, lam * qy + (1 - lam) * nvy
                    elif vvalid and lam < 0.0:  # EXTRAPOLATE: 2 w_k - w_{k-1}
                        nvx, nvy = 2.0 * nvx - dqx, 2.0 * nvy - dqy
                    # covariance of a difference over g frames (both frames with noise Rz)
                    gdt = g * dt
                    for r in range(2):
                        for c in range(2):
                            Pn[r, c] = Rz[r, c]
                            Pn[r, c + 2] = Pn[r + 2, c] = Rz[r, c] / gdt
                            Pn[r + 2, c + 2] = 2.0 * Rz[r, c] / (gdt * gdt)
                elif coasting:
                    nvx, nvy = qx, qy
                else:
                    nvx, nvy = 0.0, 0.0
                if seen:
                    nrx, nry = mx, my
                    if not both:
                        _prior(Rz, Pn)
                else:
                    nrx, nry = px, py
                    _copy44(Pp, Pn)
                valid = both or (coasting and vvalid)
            nvx, nvy = bound_speed_point(nvx, nvy, state[i, s, TS_VMAX], Pn)
            a = 0.0 if seen else age + 1.0
            tracked = a < np.inf and a <= coast
            if tracked:
                state[i, s, TS_COUNT] += seen
                state[i, s, TS_RX], state[i, s, TS_RY] = nrx, nry
                state[i, s, TS_VX], state[i, s, TS_VY] = nvx, nvy
                state[i, s, TS_DX], state[i, s, TS_DY] = ndx, ndy
                for r in range(4):
                    for c in range(4):
                        P[i, s, r, c] = 0.5 * (Pn[r, c] + Pn[c, r])
                state[i, s, TS_AGE] = a
            else:
                state[i, s, TS_COUNT] = 0.0
                state[i, s, TS_RX] = state[i, s, TS_RY] = 0.0
                state[i, s, TS_VX] = state[i, s, TS_VY] = 0.0
                state[i, s, TS_DX] = state[i, s, TS_DY] = 0.0
                for p in range(4):
                    for c in range(4):
                        P[i, s, p, c] = 0.0
                state[i, s, TS_AGE] = np.inf
            vv = valid and tracked
            state[i, s, TS_VVALID] = 1.0 if vv else 0.0
            out_flags[i, s, TF_MEASURED] = seen
            out_flags[i, s, TF_TRACKED] = tracked
            out_flags[i, s, TF_VVALID] = vv
            out[i, s, TE_AGE] = state[i, s, TS_AGE]
            # latency compensation: carry the estimate to now with the own inputs since
            rx, ry = state[i, s, TS_RX], state[i, s, TS_RY]
            wx, wy = state[i, s, TS_VX], state[i, s, TS_VY]
            _copy44(P[i, s], Pn)
            for j in range(delay - 1, -1, -1):
                v, w = u_hist[j, i, 0], u_hist[j, i, 1]
                if tracked:
                    rx, ry = predict_point(rx, ry, wx, wy, v, w, dt)
                wx, wy = rotate_to_body(wx, wy, w * dt)
                propagate_covariance(Pn, w * dt, dt, q, Pp)
                _copy44(Pp, Pn)
            out[i, s, TE_RX], out[i, s, TE_RY] = rx, ry
            out[i, s, TE_VX], out[i, s, TE_VY] = wx, wy
            _copy44(Pn, out_P[i, s])
        fresh[i] = False


@chunked(span=_track_span)
def track_kernel(pixel, seen_in, slot_mask, u_last, state, P, u_hist, fresh, prm, flags, out,
                 out_P, out_flags, nchunks):  # fmt: skip
    """One frame for N followers x 2 slots; the state blocks (``state``: ``TRACK_STATE``'s
    slots, ``P``, ``u_hist``, ``fresh``) are updated in place, the estimates written into the
    output blocks ``out`` (``TRACK_OUT``), ``out_P`` and ``out_flags`` (``TRACK_FLAGS``). The
    innovation: the previous estimate's prediction of this frame's pixels minus the pixels
    observed, where a detection meets a track with a known velocity (NaN elsewhere; inf where
    the prediction is behind the camera). ``prm``, ``flags``: the scalars as two bundles,
    ``TRACK_PARAMS`` and ``TRACK_INTS``. The chunks over the threads are all there is here
    (``_track_span``)."""
    n = pixel.shape[0]
    for chunk in prange(nchunks):  # followers are independent: split them over the cores
        _track_span(chunk * n // nchunks, (chunk + 1) * n // nchunks, pixel, seen_in, slot_mask,
                    u_last, state, P, u_hist, fresh, prm, flags, out, out_P,
                    out_flags)  # fmt: skip


@njit(inline="always")
def _turned(x, y, c, s):
    """``camera.rotate_to_body(x, y, phi)`` with ``c, s = cos(phi), sin(phi)`` given (the same
    bits): the tracker turns both leaders' vectors by the follower's one turn."""
    return c * x + s * y, -s * x + c * y


@njit(inline="always")
def gap_velocity_point(qx, qy, ex, ey, span):
    """A leader's mean world velocity (in ``F_i`` now) between its last detection and this
    one, ``span = g dt`` apart (``g >= 2`` frames: missed ones between), from the track coasted
    over the gap with the old velocity estimate ``(qx, qy)`` (turned into ``F_i`` now) and this
    detection's miss of it, ``(ex, ey)`` = detected minus coasted position.

    Derivation. One step of the relative kinematics, ``r+ = R(-phi) (r + w dt - dp(u))`` with
    ``w+ = R(-phi) w`` (``dynamics.predict_point``), is affine in ``(r, w)``, and a constant
    world velocity adds ``w+ dt`` in the new frame each step: over the gap the coasted position
    is ``Phi(r_0) + g dt q`` (``Phi``: the follower's own motion, the same for the truth), and
    the detection is ``Phi(r_0) + g dt w_mean`` (``w_mean``: the leader's mean world velocity
    over the gap, in ``F_i`` now). So ``w_mean = q + e / (g dt)`` exactly, whatever ``q`` was
    (0 for a track of one detection). At ``g = 1`` it is ``leader_velocity_terms``' two-frame
    difference, which the tracker keeps there (the same bits as before).

    Why (issue 23). The mean velocity over the gap errs by at most ``a g dt / 2`` at the new
    detection, the error of a two-frame difference ``(g - 1) / 2`` frames old: the tightening's
    velocity age ``W = (g - 1) / 2`` (``filter_kernels._pre_one``) instead of the old estimate's
    ``W + g``; after a single missed frame with 2 frames of delay (``j = 3``) that is 37% less
    of the unseen displacement ``e`` (``j + 1 + 2 W``: 5 instead of 8)."""
    return qx + ex / span, qy + ey / span


@njit(inline="always")
def bound_speed_point(wx, wy, vmax, P):
    """The leader velocity estimate ``(wx, wy)`` (m/s) within the contract's speed bound
    ``vmax`` (the scripted leader's ``contract.leader_speed``, a following leader's robot
    limit), and the velocity block of its covariance ``P`` (4x4, in place) within what that
    bound leaves; returns the velocity.

    Why. The two-frame difference divides the back-projection's error by ``dt``; at range,
    where a pixel of noise moves the depth by tens of percent (the feature a few pixels below
    the horizon), it reports a leader at 70-100 m/s (``wedge10``, 1 px of noise: a leader
    2.5 m ahead carried over the delay to behind the camera, its row lost, or predicted at
    ``h = -100``, its QP relaxed). Why it is sound. The true velocity lies in the disc ``|w|
    <= vmax`` (the leader's world velocity turned into the follower's frame keeps its length),
    so the estimate's projection onto that disc is never farther from it (the projection onto
    a convex set holding a point is non-expansive): the error bound the tightening rests on
    (``|w^ - w| <= a dt (W + 1/2)`` for exact pixels, ``visform.safety.filter``) still holds,
    and the projected error is at most ``2 vmax``, so its second moment is at most ``(2
    vmax)^2``: the velocity rows and columns of ``P`` are scaled (a congruence, positive
    semi-definite still) to a velocity trace of at most that where it claims more."""
    sq = wx * wx + wy * wy
    if sq > vmax * vmax:
        c = vmax / math.sqrt(sq)
        wx, wy = c * wx, c * wy
    tr = P[2, 2] + P[3, 3]
    if tr > 4.0 * vmax * vmax:
        c = 2.0 * vmax / math.sqrt(tr)
        for p in range(4):
            for q in range(2, 4):
                P[p, q] *= c
                P[q, p] *= c
    return wx, wy


@njit
def _prior(Rz, out) -> None:
    """Covariance of a first detection: position from the pixels, a broad velocity prior."""
    for p in range(4):
        for c in range(4):
            out[p, c] = Rz[p, c] if p < 2 and c < 2 else 0.0
    out[2, 2] = out[3, 3] = VEL_PRIOR_STD**2


@njit(inline="always")
def _copy44(src, dst) -> None:
    for p in range(4):
        for c in range(4):
            dst[p, c] = src[p, c]
