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

import math
from dataclasses import dataclass

import numpy as np

from safety.barrier import (
    barrier_and_grad,
    barrier_grad_point,
    continuous_row,
    continuous_row_point,
    discrete_condition_point,
    discrete_condition_terms,
    discrete_row,
    discrete_row_terms,
    discrete_target,
    discrete_target_point,
)
from safety.qp import QPStatus, _validate_solver, solve_cbf_qp
from safety.qp_kernel import qp_point
from visform_env.config import ScenarioConfig, ShieldConfig
from visform_env.dynamics import step_terms
from visform_env.estimation import FollowerModel, LeaderTracker, decode_observation
from visform_env.jit import njit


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
            cov = np.zeros(track.cov.shape)
            rows = np.asarray(visible, bool) & meas.slot_mask
            vel_valid = rows
            intr = self.true_intr
        else:
            rel, vel, cov = track.rel_body, track.vel_body, track.cov
            rows = track.tracked
            vel_valid = track.vel_valid
            intr = model.intr
        u_nom = model.action_to_input(np.asarray(action, dtype=np.float64))
        if opt.solver != "exact":
            return self._filter_qpsolvers(meas, rel, vel, cov, rows, vel_valid, u_nom, intr)
        shape = u_nom.shape[:-1]
        n = int(np.prod(shape, dtype=np.int64))
        out = _outputs(shape)
        _filter_kernel(
            np.ascontiguousarray(rel, dtype=np.float64).reshape(n, 2, 2),
            np.ascontiguousarray(vel, dtype=np.float64).reshape(n, 2, 2),
            np.ascontiguousarray(cov, dtype=np.float64).reshape(n, 2, 4, 4),
            np.ascontiguousarray(rows, dtype=np.bool_).reshape(n, 2),
            np.ascontiguousarray(vel_valid, dtype=np.bool_).reshape(n, 2),
            np.ascontiguousarray(u_nom).reshape(n, 2),
            np.ascontiguousarray(meas.u_last).reshape(n, 2),
            *(float(x) for x in self.lb), *(float(x) for x in self.ub),
            *intr.params, self.k, model.dt,
            opt.gamma, opt.margin, opt.robust, opt.condition == "discrete", opt.iterations,
            opt.slack_weight, QP_TOL,
            *(a.reshape((n,) + a.shape[len(shape):]) for a in out),
        )  # fmt: skip
        u, status, slack, rows_out, h_est, h_pred, vvalid = out
        return FilterResult(
            action=np.clip(model.input_to_action(u), -1.0, 1.0).astype(np.float32),
            u_nominal=u_nom,
            u_safe=u,
            delta=np.hypot(u[..., 0] - u_nom[..., 0], u[..., 1] - u_nom[..., 1]),
            status=status,
            slack=slack,
            rows=rows_out,
            barrier_est=h_est,
            barrier_pred=h_pred,
            velocity_valid=vvalid,
        )

    def _filter_qpsolvers(self, meas, rel, vel, cov, rows, vel_valid, u_nom, intr):
        """The same filter with a qpsolvers backend for the QP (slow; for cross-checks)."""
        opt, model = self.options, self.model
        finite_vel = np.all(np.isfinite(vel), axis=-1)
        vel = np.where(finite_vel[..., None], vel, 0.0)
        vel_valid = vel_valid & finite_vel
        rows = rows & (rel[..., 0] > 0) & np.all(np.isfinite(rel), axis=-1)
        rel = np.where(rows[..., None], rel, _SAFE_REL)
        h_now, _ = barrier_and_grad(rel, intr, self.k)

        def solve(A, b):
            return solve_cbf_qp(u_nom, A, b, self.lb, self.ub, row_mask=rows, solver=opt.solver,
                                slack_weight=opt.slack_weight)

        if opt.condition == "continuous":
            A, b, _ = continuous_row(rel, vel, intr, self.k, opt.gamma, opt.margin)
            res = solve(A, b)
            u = res.u
            h_pred = np.zeros_like(h_now)
        else:
            target = discrete_target(h_now, opt.gamma, model.dt, opt.margin)
            u = np.clip(meas.u_last, self.lb, self.ub)
            for _ in range(opt.iterations):
                A, b, _ = discrete_row(
                    rel, vel, u[..., None, :], target, intr, self.k, model.dt, cov, opt.robust
                )
                res = solve(A, b)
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


#: Placeholder relative position for slots without a row: keeps the row maths finite.
_SAFE_REL = np.array([1.0, 0.0])
#: Distance by which the QP loosens rows whose polygon is empty before softening them.
QP_TOL = 1e-9


def _outputs(shape):
    return (
        np.empty(shape + (2,)),
        np.empty(shape, np.int8),
        np.empty(shape + (2,)),
        np.empty(shape + (2,), np.bool_),
        np.empty(shape + (2,)),
        np.empty(shape + (2,)),
        np.empty(shape + (2,), np.bool_),
    )


@njit
def _filter_kernel(
    rel, vel, cov, rows_in, vvalid_in, u_nom, u_last,
    lbx, lby, ubx, uby, a_m, a_n, hf, a, b, k, dt,
    gamma, margin, kappa, discrete, iterations, w, tol,
    u_out, status, slack, rows, h_est, h_pred, vvalid,
):  # fmt: skip
    """eq. (13) for N followers: rows from their two leader slots, the discrete (or
    continuous) condition, the exact QP; see ``SafetyFilter``."""
    A = np.empty((2, 2))
    rhs = np.empty(2)
    target = np.empty(2)
    r = np.empty((2, 2))
    wv = np.empty((2, 2))
    sl = np.empty(2)
    work = np.empty((10, 20))  # qp_kernel.workspace(2)
    for i in range(u_nom.shape[0]):
        for s in range(2):
            x, y, wx, wy = rel[i, s, 0], rel[i, s, 1], vel[i, s, 0], vel[i, s, 1]
            fin = math.isfinite(wx) and math.isfinite(wy)
            if not fin:  # a broken estimate: assume a still leader, and report it
                wx = wy = 0.0
            # a row needs a finite point in front of the camera
            ok = rows_in[i, s] and math.isfinite(x) and math.isfinite(y) and x > 0.0
            rows[i, s] = ok
            vvalid[i, s] = vvalid_in[i, s] and fin and ok
            if not ok:
                x, y = 1.0, 0.0
            r[s, 0], r[s, 1], wv[s, 0], wv[s, 1] = x, y, wx, wy
            h_est[i, s] = barrier_grad_point(x, y, a_m, a_n, hf, a, b, k)[0]
            target[s] = discrete_target_point(h_est[i, s], gamma, dt, margin)
        un, wn = u_nom[i, 0], u_nom[i, 1]
        if not discrete:
            for s in range(2):
                A[s, 0], A[s, 1], rhs[s], _ = continuous_row_point(
                    r[s, 0], r[s, 1], wv[s, 0], wv[s, 1], a_m, a_n, hf, a, b, k, gamma, margin
                )
            ux, uy, st = qp_point(un, wn, A, rhs, rows[i], lbx, lby, ubx, uby, w, tol, sl, work)
            for s in range(2):
                h_pred[i, s] = 0.0
        else:
            ux, uy = min(max(u_last[i, 0], lbx), ubx), min(max(u_last[i, 1], lby), uby)
            cx, cy = min(max(un, lbx), ubx), min(max(wn, lby), uby)  # the nominal, clipped
            st = 0
            best_g, ax_, ay_ = -math.inf, ux, uy  # the safest point linearised at so far
            # the margin absorbs the one-step model's small errors, linearisation included;
            # only a miss by a fifth of it calls for backing off
            ftol = 0.2 * margin + tol
            for _ in range(iterations):  # sequential linearisation of the discrete condition
                g = math.inf
                T = step_terms(ux, uy, dt)  # shared by both rows
                for s in range(2):
                    A[s, 0], A[s, 1], rhs[s], _ = discrete_row_terms(
                        r[s, 0], r[s, 1], wv[s, 0], wv[s, 1], ux, uy, target[s], a_m, a_n, hf,
                        a, b, k, dt, cov[i, s], kappa, T,
                    )
                    if rows[i, s]:
                        g = min(g, A[s, 0] * ux + A[s, 1] * uy - rhs[s])
                if g > best_g:
                    best_g, ax_, ay_ = g, ux, uy
                nux, nuy, st = qp_point(un, wn, A, rhs, rows[i], lbx, lby, ubx, uby, w, tol, sl,
                                        work)
                # converged: linearised where the solution is (steady tracking), or the
                # nominal itself meets the exact condition
                done = abs(nux - ux) + abs(nuy - uy) <= 1e-9
                ux, uy = nux, nuy
                if done or (nux == cx and nuy == cy and _condition(
                        r, wv, rows[i], ux, uy, target, a_m, a_n, hf, a, b, k, dt, cov[i], kappa,
                        h_pred[i]) >= -ftol):
                    break
            g = _condition(r, wv, rows[i], ux, uy, target, a_m, a_n, hf, a, b, k, dt, cov[i],
                           kappa, h_pred[i])
            if g > best_g:
                best_g, ax_, ay_ = g, ux, uy
            if g < -ftol and st == 0:
                # the linearisations did not converge onto the condition (it curves strongly
                # near the image border); if a point linearised at satisfies it, back off along
                # the segment towards it, by bisection, to the nearest point where it holds;
                # otherwise keep the point that violates it least and report the relaxation
                if best_g >= 0.0:
                    lo, hi = 0.0, 1.0  # fraction of the way from (ux, uy) to the anchor
                    for _ in range(30):
                        mid = 0.5 * (lo + hi)
                        if _condition(r, wv, rows[i], ux + mid * (ax_ - ux), uy + mid * (ay_ - uy),
                                      target, a_m, a_n, hf, a, b, k, dt, cov[i], kappa,
                                      h_pred[i]) >= 0.0:
                            hi = mid
                        else:
                            lo = mid
                    ux, uy = ux + hi * (ax_ - ux), uy + hi * (ay_ - uy)
                else:
                    ux, uy, st = ax_, ay_, 1
                g = _condition(r, wv, rows[i], ux, uy, target, a_m, a_n, hf, a, b, k, dt,
                               cov[i], kappa, h_pred[i])
                for s in range(2):  # the reported slack: the condition's violation
                    sl[s] = 0.0
                if st == 1:
                    for s in range(2):
                        if rows[i, s]:
                            sl[s] = max(0.0, -discrete_condition_point(
                                r[s, 0], r[s, 1], wv[s, 0], wv[s, 1], ux, uy, target[s], a_m,
                                a_n, hf, a, b, k, dt, cov[i, s], kappa)[0])
        u_out[i, 0], u_out[i, 1], status[i] = ux, uy, st
        for s in range(2):
            slack[i, s] = sl[s] if rows[i, s] else 0.0
            if not rows[i, s]:
                h_est[i, s] = h_pred[i, s] = 0.0


@njit
def _condition(r, wv, rows, ux, uy, target, a_m, a_n, hf, a, b, k, dt, cov, kappa, h_pred):
    """The exact one-step condition at ``u``, the least over the slots with a row (``inf`` if
    none); writes the predicted barriers into ``h_pred``."""
    g = math.inf
    T = step_terms(ux, uy, dt)
    for s in range(2):
        gs, h_pred[s] = discrete_condition_terms(
            r[s, 0], r[s, 1], wv[s, 0], wv[s, 1], target[s], a_m, a_n, hf, a, b, k, dt, cov[s],
            kappa, T,
        )
        if rows[s]:
            g = min(g, gs)
    return g
