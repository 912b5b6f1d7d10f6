"""The visibility safety filter: eq. (13) for every follower, from what its camera shows.

For each follower the filter reconstructs its leaders' relative positions and velocities
(``visform_env.estimation``), builds one CBF row per leader currently in view, and projects the
proposed input onto the safe set with the QP of ``safety.qp``.

Discrete-time safety. Eq. (13) is a continuous-time condition; held over a finite step ``dt``
it lets ``h`` dip below zero while the constraint is active (the curvature of ``h`` along the
motion is ignored). The default ``condition = "discrete"`` instead imposes the discrete-time
CBF condition on the exact one-step prediction of the relative position,

    h(r_{k+1}(u)) >= margin + (1 - gamma dt) (h(r_k) - margin),

where ``r_{k+1}(u)`` integrates the unicycle exactly (eq. 1) and moves the leader with its
estimated velocity (eq. 2). The condition is nonlinear in ``u``; it is linearised around the
follower's last input and re-linearised around each solution (``iterations`` times, sequential
QP). The small ``margin`` absorbs what the one-step model does not know (the leader's
acceleration over a step, the last linearisation's error, the velocity estimate's error).
``condition = "continuous"`` is eq. (13) as written, with ``alpha(h) = gamma (h - margin)``.

Infeasibility never raises: the QP softens the CBF rows with a slack (actuator bounds stay
hard, ``safety.qp``) and reports it. A leader out of view gives no row and is reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safety.barrier import barrier_and_grad, continuous_row, discrete_row, discrete_target
from safety.qp import QPStatus, _validate_solver, solve_cbf_qp
from visform_env.config import ScenarioConfig, ShieldConfig
from visform_env.estimation import FollowerModel, LeaderTracker, decode_observation


@dataclass(frozen=True)
class FilterResult:
    """Per follower ``(..., )`` unless noted; inputs are physical (v, omega)."""

    action: np.ndarray  # (..., 2) normalised safe action
    u_nominal: np.ndarray  # (..., 2) proposed input (after clipping to the action range)
    u_safe: np.ndarray  # (..., 2)
    delta: np.ndarray  # ||u_safe - u_nominal||
    status: np.ndarray  # QPStatus
    slack: np.ndarray  # (..., 2) per slot, 0 where no row
    rows: np.ndarray  # (..., 2) a CBF row was imposed for this slot
    barrier_est: np.ndarray  # (..., 2) h the follower believes now (0 where no row)
    barrier_pred: np.ndarray  # (..., 2) predicted h after the step with u_safe (0 where no row)
    velocity_valid: np.ndarray  # (..., 2) leader velocity from two successive frames

    @property
    def active(self) -> np.ndarray:
        return (self.delta > 1e-9) | (self.status != QPStatus.OPTIMAL)


class SafetyFilter:
    """Batched CBF-QP safety filter for ``batch_shape = (B, F)`` followers.

    ``filter(obs, action)`` takes observations ``(B, F, OBS_DIM)`` and proposed normalised
    actions ``(B, F, 2)``; with ``observe = "ground_truth"`` pass ``truth = (rel_body, vel)``
    from ``FormationCore.ground_truth`` (and the true visibility as ``visible``).
    """

    def __init__(
        self,
        config: ScenarioConfig,
        batch_shape: tuple[int, ...],
        options: ShieldConfig | None = None,
    ):
        self.options = config.shield if options is None else options
        _validate_solver(self.options.solver, None)
        self.model = FollowerModel.from_config(config)
        self.k = config.barrier.k
        self.batch_shape = tuple(batch_shape)
        self.tracker = LeaderTracker.from_config(config, self.batch_shape)
        self.lb = self.model.lower
        self.ub = self.model.upper
        self.true_intr = config.camera.intrinsics()

    def reset(self, mask: np.ndarray | None = None) -> None:
        self.tracker.reset(mask)

    def filter(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        truth: tuple[np.ndarray, np.ndarray] | None = None,
        visible: np.ndarray | None = None,
    ) -> FilterResult:
        opt, model = self.options, self.model
        meas = decode_observation(obs, model)
        track = self.tracker.update(meas)
        if opt.observe == "ground_truth":
            if truth is None or visible is None:
                raise ValueError("observe='ground_truth' needs the true state: pass truth, visible")
            rel, vel = truth
            cov = None
            rows = np.asarray(visible, bool) & meas.slot_mask
            vel_valid = rows
            intr = self.true_intr
        else:
            rel, vel, cov = track.rel_body, track.vel_body, track.cov
            rows = track.tracked
            vel_valid = track.vel_valid
            intr = model.intr
        finite_vel = np.all(np.isfinite(vel), axis=-1)
        vel = np.where(finite_vel[..., None], vel, 0.0)  # a broken estimate: assume a still leader
        vel_valid = vel_valid & finite_vel
        # rows need a point in front of the camera; anything else is a corrupted estimate
        rows = rows & (rel[..., 0] > 0) & np.all(np.isfinite(rel), axis=-1)
        rel = np.where(rows[..., None], rel, _SAFE_REL)

        u_nom = model.action_to_input(np.asarray(action, dtype=np.float64))
        h_now, _ = barrier_and_grad(rel, intr, self.k)
        if opt.condition == "continuous":
            A, b, _ = continuous_row(rel, vel, intr, self.k, opt.gamma, opt.margin)
            res = self._solve(u_nom, A, b, rows)
            u = res.u
            h_pred = np.zeros_like(h_now)
        else:
            target = discrete_target(h_now, opt.gamma, model.dt, opt.margin)
            u = np.clip(meas.u_last, self.lb, self.ub)
            for _ in range(opt.iterations):
                A, b, _ = discrete_row(
                    rel, vel, u[..., None, :], target, intr, self.k, model.dt, cov, opt.robust
                )
                res = self._solve(u_nom, A, b, rows)
                u = res.u
            _, _, h_pred = discrete_row(rel, vel, u[..., None, :], target, intr, self.k, model.dt)
        zero = np.zeros_like(h_now)
        return FilterResult(
            action=np.clip(model.input_to_action(u), -1.0, 1.0).astype(np.float32),
            u_nominal=u_nom,
            u_safe=u,
            delta=np.linalg.norm(u - u_nom, axis=-1),
            status=res.status,
            slack=np.where(rows, res.slack, 0.0),
            rows=rows,
            barrier_est=np.where(rows, h_now, zero),
            barrier_pred=np.where(rows, h_pred, zero),
            velocity_valid=vel_valid & rows,
        )

    def _solve(self, u_nom, A, b, rows):
        opt = self.options
        return solve_cbf_qp(
            u_nom,
            A,
            b,
            self.lb,
            self.ub,
            row_mask=rows,
            solver=opt.solver,
            slack_weight=opt.slack_weight,
        )


#: Placeholder relative position for slots without a row: keeps the row maths finite.
_SAFE_REL = np.array([1.0, 0.0])
