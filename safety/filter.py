"""The visibility safety filter: eq. (13) for every follower, from what its camera shows.

For each follower the filter reconstructs its leaders' relative positions and velocities
(``safety.estimation``), builds one CBF row per leader currently in view, and projects the
proposed input onto the safe set with the QP of ``safety.qp``.

Discrete-time safety. Eq. (13) is a continuous-time condition; held over a finite step ``dt``
it lets ``h`` dip below zero while the constraint is active (the curvature of ``h`` along the
motion is ignored). The default ``condition = "discrete"`` instead imposes the discrete-time
CBF condition on the exact one-step prediction of the relative position,

    h(r_{k+1}(u)) >= margin + (1 - cbf_rate dt) (h(r_k) - margin),

where ``r_{k+1}(u)`` integrates the unicycle exactly (eq. 1) and moves the leader with its
estimated velocity (eq. 2). The condition is nonlinear in ``u``; it is linearised around the
follower's last input and re-linearised around each solution (``iterations`` times, sequential
QP). The small ``margin`` absorbs what the one-step model does not know (the leader's
acceleration over a step, the last linearisation's error, the velocity estimate's error).
``condition = "continuous"`` is eq. (13) as written, with ``alpha(h) = cbf_rate (h - margin)``.

Infeasibility never raises: the QP softens the CBF rows with a slack (actuator bounds stay
hard, ``safety.qp``) and reports it. A leader out of view gives no row and is reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from safety.estimation import FollowerModel, LeaderTracker, decode_observation
from safety.filter_kernel import (
    FilterInputs,
    FilterOutputs,
    FilterParams,
    FilterWork,
    condition_many,
    continuous_rows_many,
    filter_kernel,
    linearise_many,
    safeguard_finish_many,
    setup_many,
)
from safety.qp import QPStatus, _validate_solver, solve_cbf_qp
from visform_env.config import ScenarioConfig, ShieldConfig
from visform_env.jit import chunk_count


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
        return shield_active(self.delta, self.status)


def shield_active(delta: np.ndarray, status: np.ndarray) -> np.ndarray:
    """Where the shield acted: it changed the input, or its QP was not plainly optimal."""
    return (delta > 1e-9) | (status != _OPTIMAL)


_OPTIMAL = int(QPStatus.OPTIMAL)  # an IntEnum member costs microseconds in an array compare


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
        f = config.formation_graph
        if not self.batch_shape or self.batch_shape[-1] != len(f.followers):
            raise ValueError(
                f"SafetyFilter: batch_shape must end in the number of followers "
                f"({len(f.followers)}), got {self.batch_shape}"
            )
        self.tracker = LeaderTracker.from_config(config, self.batch_shape)
        self.lb = self.model.lower
        self.ub = self.model.upper
        self.intr_true = config.camera.intrinsics()
        opt, dt = self.options, self.model.dt
        n = self._n = math.prod(self.batch_shape)
        # a leader that is itself a follower can manoeuvre between frames: the square of the
        # displacement bound for those slots, 0 elsewhere (``barrier_tightening``); a camera
        # cannot predict it, the ground truth needs no such bound
        follows = np.array([[f.slot_mask[i, s] and f.slot_leaders[i, s] != f.leader
                             for s in range(2)] for i in range(len(f.followers))])  # fmt: skip
        bound = 1.5 * opt.follower_leader_accel * dt**2
        var = np.where(follows, bound**2, 0.0)
        if opt.observe != "camera":
            var = np.zeros_like(var)
        # per follower and slot of the flattened batch: (n, 2), added inside the kernels (a
        # copy of the covariance per call cost more than the filter's arithmetic)
        var = np.ascontiguousarray(np.broadcast_to(var, self.batch_shape[:-1] + var.shape))
        # a miss of the exact condition below ftol (the linearisation's curvature error) is
        # accepted; were it accepted every step, h would settle ftol / (cbf_rate dt) below the
        # margin, so ftol keeps that at half the margin
        ftol = 0.5 * opt.margin * min(1.0, opt.cbf_rate * dt) + QP_TOL
        intr = self.intr_true if opt.observe == "ground_truth" else self.model.intr
        self._params = FilterParams(
            cam=intr.params, k=self.k, dt=float(dt), cbf_rate=float(opt.cbf_rate),
            margin=float(opt.margin), robust=float(opt.robust),
            discrete=opt.condition == "discrete", iterations=int(opt.iterations),
            slack_weight=float(opt.slack_weight), tol=QP_TOL, ftol=ftol,
            box=(*(float(x) for x in self.lb), *(float(x) for x in self.ub)),
            follower_leader_var=var.reshape(n, 2),
        )  # fmt: skip
        self._chunks = chunk_count(n)
        self._work = (np.empty((n, 2, 2)), np.empty((n, 2, 2)), np.empty((n, 2)),
                      np.empty((n, 2, 2)), np.empty((n, 2)), np.empty((n, 2)),
                      np.empty((n, 3)))  # fmt: skip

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
        else:
            rel, vel, cov = track.rel_body, track.vel_body, track.cov
            rows = track.tracked
            vel_valid = track.vel_valid
        u_nom = _c(model.action_to_input(np.asarray(action, dtype=np.float64)), np.float64)
        shape = u_nom.shape[:-1]
        n = math.prod(shape)
        if n != self._n:
            raise ValueError(
                f"filter: {shape} followers, but the filter was built for {self.batch_shape}"
            )
        u_nom = u_nom.reshape(n, 2)
        f64, b1 = np.float64, np.bool_
        inp = FilterInputs(
            rel=_c(rel, f64).reshape(n, 2, 2), vel=_c(vel, f64).reshape(n, 2, 2),
            cov=_c(cov, f64).reshape(n, 2, 4, 4), rows=_c(rows, b1).reshape(n, 2),
            vel_valid=_c(vel_valid, b1).reshape(n, 2), u_nom=u_nom,
            u_last=_c(meas.u_last, f64).reshape(n, 2),
        )  # fmt: skip
        r, wv, target, A, rhs, hp, best = self._work  # working state, reused between calls
        wk = FilterWork(r, wv, np.empty((n, 2), b1), target, A, rhs, hp, best)
        out = FilterOutputs(
            u=np.empty((n, 2)), status=np.empty(n, np.int8), slack=np.zeros((n, 2)),
            h_est=np.empty((n, 2)), h_pred=np.empty((n, 2)), vvalid=np.empty((n, 2), b1),
            action=np.empty((n, 2), np.float32), delta=np.empty(n),
        )  # fmt: skip
        prm = self._params
        if opt.solver == "exact":
            filter_kernel(inp, prm, wk, out, self._chunks)
        else:
            setup_many(inp, prm, wk, out)
            g, st = self._general_qp(inp, prm, wk, out)
            safeguard_finish_many(inp, prm, wk, out, g, st)
        u, act = out.u, wk.act
        return FilterResult(
            action=out.action.reshape(shape + (2,)),
            u_nominal=u_nom.reshape(shape + (2,)),
            u_safe=u.reshape(shape + (2,)),
            delta=out.delta.reshape(shape),
            status=out.status.reshape(shape),
            slack=out.slack.reshape(shape + (2,)),
            rows=act.reshape(shape + (2,)),
            barrier_est=out.h_est.reshape(shape + (2,)),
            barrier_pred=out.h_pred.reshape(shape + (2,)),
            velocity_valid=out.vvalid.reshape(shape + (2,)),
        )

    def _general_qp(self, inp, prm, wk, out):
        """The linearisation loop of ``filter_kernel`` with a qpsolvers backend (slow; for
        cross-checks): the same steps, the QP solved in Python."""
        opt, n = self.options, inp.u_nom.shape[0]
        u, u_nom, act, slack = out.u, inp.u_nom, wk.act, out.slack
        g, st = np.full(n, -np.inf), np.zeros(n, np.int8)

        def solve(idx):
            res = solve_cbf_qp(u_nom[idx], wk.A[idx], wk.rhs[idx], self.lb, self.ub,
                               row_mask=act[idx], solver=opt.solver,
                               slack_weight=prm.slack_weight)  # fmt: skip
            return res.u, res.status, res.slack

        if not prm.discrete:
            continuous_rows_many(prm, wk)
            u[:], st[:], slack[:] = solve(np.arange(n))
            wk.hp[:] = 0.0
            return g, st
        # the nominal itself meets the exact condition: it is the optimum (as in the kernel)
        nominal = np.clip(u_nom, self.lb, self.ub)
        condition_many(inp, prm, wk, nominal, g)
        idle = g >= 0.0
        u[idle] = nominal[idle]
        todo = np.flatnonzero(~idle)
        for it in range(prm.iterations + 1):
            linearise_many(todo, inp, prm, wk, out, g)
            if it > 0:
                todo = todo[(g[todo] < -prm.ftol) & (st[todo] == 0)]
            if it == prm.iterations or todo.size == 0:
                break
            new_u, st[todo], slack[todo] = solve(todo)
            moved = np.any(new_u != u[todo], axis=-1)
            u[todo] = new_u
            todo = todo[moved]
        return g, st


#: Distance by which the QP loosens rows whose polygon is empty before softening them.
QP_TOL = 1e-9


def _c(x: np.ndarray, dtype) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=dtype)
