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
hard, ``safety.qp``) and reports it.

The contract (``[contract]``, ``visform_env.config.ContractConfig``; README, "The contract").
The shield promises ``h >= 0`` after every step, for every leader that gave a row, on every
step whose QP was feasible (status OPTIMAL, COASTING or LOST), provided that: the scripted
leader's acceleration is at most ``a_L`` (centripetal included: speed x turn rate), a
following leader's at most ``shield.follower_leader_accel``, its speed at most
``leader_speed`` (the robots' limit for a following leader); pixel noise has a standard
deviation of at most ``pixel_std``; at most ``missed_frames`` consecutive frames are missed;
the latency is at most ``delay_frames`` = D frames; the assumed focal length is within
``[focal_scale_min, focal_scale_max]`` of the true one; ``dt <= max_dt``.

The tightening derived from them. Let the leader's last detection be ``age`` frames ago
(frames of the measurement's time; 0 when seen now), measured D frames late, and let its
velocity estimate ``w^`` be the two-frame difference of a pair ``W`` frames older than that
detection. The difference is the mean velocity over its frame pair, so at the pair's time
``|w^ - w| <= a dt / 2``, and ``W`` frames later ``<= a dt (W + 1/2)``. The prediction
carries the detection over ``j = 1 + D + age`` frames (the delay multiplies the horizon the
leader moves unseen), along which ``|integral w - w^ j dt| <= a dt (W + 1/2) j dt + a (j
dt)^2 / 2``, so the leader ends up within

    e = a dt^2 j (j + 1 + 2 W) / 2        (x SAFETY_FACTOR = 1.5; 1.5 a dt^2 at j = 1)

of where the constant-velocity model puts it; a leader whose velocity is not known yet is
predicted still and ends up within ``v_max dt j + a (j dt)^2 / 2``. The discrete condition
is tightened by ``e |grad h|`` (first order in the barrier; ``barrier_tightening``, inside the
compiled kernels, which the single and batched shields share), on top of ``robust``
standard deviations of the predicted barrier from the tracker's covariance, which carries
the pixel noise (and rounding, 1/12 px^2). A leader missed for longer than ``missed_frames``
gets no row: the step is LOST, never a silent OPTIMAL, and with ``shield.recovery`` the
follower's proposal becomes "stop translating, turn towards the leader's last estimated
bearing at up to ``recovery_turn_rate``" until it is seen again (its other leader's row
still holds). A focal length off by ``eps`` leaves ``h`` exact now (pixels are re-projected
with the same intrinsics) and misplaces only the follower's own motion in the prediction,
by ``eps (|dv| + sqrt(2) |r| |d omega|) dt`` for an input change ``du`` between frames: the
margin absorbs it (measured: the stress grid's focal-scale variants), and the innovation
check below allows for it.

Outside the contract the shield says so: each detection that meets a track with a known
velocity gives an innovation, predicted minus observed pixels; beyond what the contract
allows (``_innovation_allowance``: ``e`` over the gap through the pixel Jacobian, 4 standard
deviations of the pixel noise through the two-frame prediction, the focal error's share)
the follower-step is flagged ``assumption_violated``: the guarantee did not apply.

Extra rows (``filter(..., extra=(A, b, active))``; the shields' ``extra_rows``): any other
linear constraint on a follower's input, ``A u >= b`` (issue 17's collision rows), joins the
leaders' rows in every QP of the step, fixed over the linearisations and softened with them when
the QP is infeasible; the discrete condition's safeguard only backs off towards points that meet
them, so a feasible step's input always does.

Input the filter cannot use. Arrays of the wrong shape or of a non-numeric dtype are a
``ValueError`` naming the expected shape, before any compiled code reads them. A follower whose
proposed action is not finite, or whose observation is not finite or lies outside the
observation space (``visform_env.core.observation_bounds``: a pixel beyond the image cannot
come from the camera), gets status ``INVALID`` and the braking input ``clip((0, 0), lb, ub)``,
no rows and zero slack and barriers; its frame reaches the tracker as a frame without
detections (as a dropped frame would). The other followers are unaffected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from safety.barrier import (
    barrier_grad_point,
    continuous_row_point,
    discrete_condition_terms,
    discrete_row_terms,
    discrete_target_point,
)
from safety.estimation import FollowerModel, LeaderTracker, decode_flat
from safety.qp import QPStatus, _validate_solver, solve_cbf_qp
from safety.qp_kernel import qp_point, workspace
from visform_env.camera import CameraParams, pixel_jacobian_point
from visform_env.config import ScenarioConfig, ShieldConfig
from visform_env.core import OBS_DIM, SLOT_FEATURES, observation_bounds
from visform_env.dynamics import action_to_input_point, input_to_action_point, step_terms
from visform_env.jit import chunk_count, chunked, njit, prange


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
    coasting: np.ndarray  # (..., 2) a row from dead reckoning: the leader missed this frame
    lost: np.ndarray  # (..., 2) a leader that should be tracked gave no row
    innovation: np.ndarray  # (..., 2) |predicted - observed pixel| (px; NaN: no prediction)
    assumption_violated: np.ndarray  # (...,) an innovation beyond what [contract] allows
    active: np.ndarray  # (...,) where the shield acted (``shield_active``)
    action_nominal: np.ndarray  # (..., 2) float32: u_nominal as a normalised action


def shield_active(delta: np.ndarray, status: np.ndarray) -> np.ndarray:
    """Where the shield acted: it changed the input, its QP was not feasible, or it ran its
    recovery for a lost leader (a coasting step with the input unchanged is not acting)."""
    return (delta > ACTED) | ((status != _OPTIMAL) & (status != _COASTING))


#: A correction (physical input units) above which the shield counts as having acted.
ACTED = 1e-9


# IntEnum members cost microseconds in an array compare
_OPTIMAL, _COASTING, _LOST = int(QPStatus.OPTIMAL), int(QPStatus.COASTING), int(QPStatus.LOST)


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
        self._box = (*(float(x) for x in self.lb), *(float(x) for x in self.ub))
        contract = self.contract = config.resolved_contract
        # the bound on each slot's leader acceleration: the scripted leader's, or that of a
        # leader that is itself a follower (whose next move no camera predicts)
        follows = np.array([[f.slot_mask[i, s] and f.slot_leaders[i, s] != f.leader
                             for s in range(2)] for i in range(len(f.followers))])  # fmt: skip
        accel = np.where(follows, self.options.follower_leader_accel, contract.leader_accel)
        n = self._n = math.prod(self.batch_shape)
        self._accel = np.ascontiguousarray(
            np.broadcast_to(accel, self.batch_shape[:-1] + accel.shape)
        ).reshape(n, 2)
        # recovery state: each leader's last estimated bearing, turned with the follower since
        self._bearing = np.zeros((n, 2))
        self._bearing_known = np.zeros((n, 2), bool)
        self._prev_age = np.full((n, 2), np.inf)
        self._vel_age = np.full((n, 2), np.inf)  # frames since the last two-frame difference
        self._prev_u = np.zeros((n, 2))
        # the bound on each slot's leader speed when its velocity is not yet known (a following
        # leader: the robots' speed limit)
        self._speed = np.ascontiguousarray(np.broadcast_to(
            np.where(follows, max(abs(self.lb[0]), abs(self.ub[0])), contract.leader_speed),
            self.batch_shape[:-1] + accel.shape)).reshape(n, 2)  # fmt: skip
        self._chunks = chunk_count(n)
        # a miss of the exact condition below ftol (the linearisation's curvature error) is
        # accepted; were it accepted every step, h would settle ftol / (cbf_rate dt) below the
        # margin, so ftol keeps that at half the margin
        opt, dt = self.options, self.model.dt
        ftol = 0.5 * opt.margin * min(1.0, opt.cbf_rate * dt) + QP_TOL
        self._params = filter_params(opt, contract, self.model.intr.params, self.k, dt, self._box,
                                     ftol)  # fmt: skip
        self._params_truth = filter_params(opt, contract, self.intr_true.params, self.k, dt,
                                           self._box, ftol)  # fmt: skip
        self._no_extra = (np.zeros((n, 0, 2)), np.zeros((n, 0)), np.zeros((n, 0), np.bool_))
        # the decoded frame and the tracker's estimates, reused between calls (the result's
        # arrays are fresh every call)
        self._frame = (np.empty((n, 2, 2)), np.empty((n, 2), np.bool_), np.empty((n, 2)),
                       np.empty((n, 2)))  # fmt: skip
        self._track = (np.empty((n, 2, 2)), np.empty((n, 2, 2)), np.empty((n, 2, 4, 4)),
                       np.empty((n, 2), np.bool_), np.empty((n, 2), np.bool_),
                       np.empty((n, 2), np.bool_), np.empty((n, 2, 2)))  # fmt: skip
        self._no_cov = np.zeros((n, 2, 4, 4))  # observe = "ground_truth": no estimation error
        self._work = (
            np.empty((n, 2, 2)),
            np.empty((n, 2, 2)),
            np.empty((n, 2)),
            np.empty((n, 2, 2)),
            np.empty((n, 2)),
            np.empty((n, 2)),
            np.empty((n, 3)),
            np.empty((n, 2)),  # V: the squared bound on each leader's unseen displacement
            np.empty((n, 2)),  # w_innov: the velocity estimate's age at the previous frame
            np.empty((n, 2)),  # u_nom: the proposal the QP starts from (recovery applied)
        )

    _CONTRACT_STATE = ("_bearing", "_bearing_known", "_prev_age", "_vel_age", "_prev_u")

    def contract_state(self) -> dict[str, np.ndarray]:
        """A copy of what the filter keeps between steps besides its tracker: the leaders' last
        bearings (recovery), the ages and last input (unseen displacement, innovations)."""
        return {k: getattr(self, k).copy() for k in self._CONTRACT_STATE}

    def set_contract_state(self, state: dict[str, np.ndarray]) -> None:
        for k in self._CONTRACT_STATE:
            setattr(self, k, np.array(state[k], copy=True))

    def reset(self, mask: np.ndarray | None = None) -> None:
        self.tracker.reset(mask)
        if mask is None:
            m = np.ones(self._n, bool)
        else:
            m = np.asarray(mask, bool)
            m = np.broadcast_to(m.reshape(m.shape + (1,) * (len(self.batch_shape) - m.ndim)),
                                self.batch_shape).reshape(self._n)  # fmt: skip
        self._bearing[m] = 0.0
        self._bearing_known[m] = False
        self._prev_age[m] = np.inf
        self._vel_age[m] = np.inf
        self._prev_u[m] = 0.0

    def filter(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        truth: tuple[np.ndarray, np.ndarray] | None = None,
        visible: np.ndarray | None = None,
        extra: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> FilterResult:
        """The filter contract: a proposed action in, the safe action and diagnostics out.

        ``obs`` ``(*batch_shape, OBS_DIM)`` are the env's observations the proposal was made
        from (the follower's camera and odometry, all the filter uses by default) and
        ``action`` ``(*batch_shape, 2)`` the proposed normalised actions. Returns a
        ``FilterResult``: ``action``, the safe normalised action to apply instead, plus per
        follower the inputs before and after (physical units), the correction, the QP status,
        the slack, which leaders gave a row, and the barrier believed now and predicted after
        the step; which rows coast and which leaders are lost (``QPStatus.COASTING`` /
        ``LOST``), the innovations and whether one left the contract (``assumption_violated``).
        Each call advances the leader tracks by one frame, so call it once per env
        step, in order, and ``reset`` where the env resets. ``truth`` and ``visible`` are for
        ``observe = "ground_truth"`` only (see the class docstring). Both shield wrappers
        (``safety.shield``) drive the filter through this call alone. Arrays of another
        shape or a non-numeric dtype are a ``ValueError``; a follower with a non-finite action
        or an observation outside the observation space gets status ``INVALID`` and the braking
        input (see the module docstring), the others are unaffected.

        ``extra = (A, b, active)``, shapes ``(*batch_shape, K, 2)``, ``(*batch_shape, K)``,
        ``(*batch_shape, K)`` bool with ``K <= MAX_EXTRA_ROWS``, adds to each follower's QP the
        linear rows ``A[..., k, :] . u >= b[..., k]`` on its input ``u = (v, omega)`` where
        ``active``: fixed over the linearisations, softened with the CBF rows when the QP is
        infeasible (status RELAXED), and met by the returned input whenever the status is
        OPTIMAL, COASTING or LOST (the discrete condition's safeguard stays within them). None:
        no extra rows, at no cost. Extra rows do not appear in the result's ``slack``.
        """
        proposed = action
        obs, action, bad = self._checked(obs, action, truth, visible)
        extra = self._extra_rows(extra)
        res = self._filter(obs, action, truth, visible, extra)
        if bad is not None:
            self._brake(res, bad, proposed)
        return res

    def _checked(self, obs, action, truth, visible):
        """Shapes and dtypes (a ``ValueError``), then the followers whose input is unusable:
        ``(obs, action, bad)`` with those followers' entries made harmless, ``bad`` their
        flattened indices (None if there are none)."""
        bs = self.batch_shape
        obs = _real("obs", obs, bs + (OBS_DIM,), bs)
        action = _real("action", action, bs + (2,), bs)
        if truth is not None:
            if not isinstance(truth, (tuple, list)) or len(truth) != 2:
                raise ValueError("filter: truth must be a pair (rel_body, vel)")
            _real("truth rel_body", truth[0], bs + (2, 2), bs)
            _real("truth vel", truth[1], bs + (2, 2), bs)
        if visible is not None:
            _real("visible", visible, bs + (2,), bs)
        obs, action = np.ascontiguousarray(obs), np.ascontiguousarray(action)
        bad = np.empty(self._n, np.bool_)
        if not _unusable_kernel(obs.reshape(-1, OBS_DIM), action.reshape(-1, 2), _OBS_LOW,
                                _OBS_HIGH, bad):  # fmt: skip
            return obs, action, None
        obs, action = obs.copy(), action.copy()
        o, a = obs.reshape(-1, OBS_DIM), action.reshape(-1, 2)
        with np.errstate(invalid="ignore"):  # NaN compares False: not inside
            inside = (o >= _OBS_LOW) & (o <= _OBS_HIGH)
        # the frame as one without detections; what is still finite and in range stays
        o[bad] = np.where(inside[bad] & np.isfinite(o[bad]), o[bad], 0.0)
        for s_ in range(2):
            o[bad, s_ * SLOT_FEATURES : s_ * SLOT_FEATURES + 3] = 0.0
        a[bad] = 0.0
        return obs, action, np.flatnonzero(bad)

    def _extra_rows(self, extra):
        """The caller's extra rows as flat contiguous arrays ``(n, K, 2), (n, K), (n, K)``, or
        None; a ``ValueError`` for anything else."""
        if extra is None:
            return None
        if not isinstance(extra, (tuple, list)) or len(extra) != 3:
            raise ValueError("filter: extra must be a triple (A, b, active) or None")
        bs, n = self.batch_shape, self._n
        b = np.asarray(extra[1])
        if b.ndim != len(bs) + 1:
            raise ValueError(f"filter: extra b has shape {b.shape}; expected {bs} + (K,)")
        K = b.shape[-1]
        if K > MAX_EXTRA_ROWS:
            raise ValueError(f"filter: {K} extra rows per follower; at most {MAX_EXTRA_ROWS}")
        A = _real("extra A", extra[0], bs + (K, 2), bs)
        b = _real("extra b", b, bs + (K,), bs)
        active = np.asarray(extra[2])
        if active.shape != bs + (K,) or active.dtype != np.bool_:
            raise ValueError(f"filter: extra active must be bool of shape {bs + (K,)}, got "
                             f"{active.dtype} {active.shape}")  # fmt: skip
        return (_c(A, np.float64).reshape(n, K, 2), _c(b, np.float64).reshape(n, K),
                _c(active, np.bool_).reshape(n, K))  # fmt: skip

    def _brake(self, res: FilterResult, bad: np.ndarray, proposed) -> None:
        """The documented answer to unusable input, for the followers ``bad`` (``proposed``:
        the actions as given, reported as ``u_nominal``)."""
        lb, ub = np.asarray(self.lb, float), np.asarray(self.ub, float)
        brake = np.clip(0.0, lb, ub)
        nb = len(self.batch_shape)
        flat = {k: getattr(res, k).reshape((self._n,) + getattr(res, k).shape[nb:])
                for k in ("action", "u_safe", "delta", "status", "slack", "rows", "barrier_est",
                          "barrier_pred", "velocity_valid")}  # fmt: skip
        flat["u_safe"][bad] = brake
        flat["action"][bad] = np.clip(self.model.input_to_action(brake), -1.0, 1.0)
        flat["status"][bad] = QPStatus.INVALID
        u_nom = self.model.action_to_input(np.asarray(proposed, np.float64).reshape(-1, 2)[bad])
        flat["delta"][bad] = np.sqrt(((brake - u_nom) ** 2).sum(axis=-1))
        for k in ("slack", "barrier_est", "barrier_pred"):
            flat[k][bad] = 0.0
        flat["rows"][bad] = False
        flat["velocity_valid"][bad] = False
        res.u_nominal.reshape(self._n, 2)[bad] = u_nom
        res.action_nominal.reshape(self._n, 2)[bad] = self.model.input_to_action(u_nom)
        res.active.reshape(self._n)[bad] = True  # INVALID: the shield acted

    def _filter(self, obs, action, truth, visible, extra) -> FilterResult:
        opt, model, n, shape = self.options, self.model, self._n, self.batch_shape
        f64, b1 = np.float64, np.bool_
        pixel, seen, desired, u_last = self._frame  # buffers reused between calls
        decode_flat(obs.reshape(n, OBS_DIM), model, pixel, seen, desired, u_last)
        slot_mask = desired > 0
        rel_, vel_, P, measured, tracked, vv_, innov_px = self._track
        self.tracker.update_flat(pixel, seen, slot_mask, u_last, self._track)
        age = self.tracker.age_flat
        if opt.observe == "ground_truth":
            if truth is None or visible is None:
                raise ValueError("observe='ground_truth' needs the true state: pass truth, visible")
            rel_, vel_ = _c(truth[0], f64).reshape(n, 2, 2), _c(truth[1], f64).reshape(n, 2, 2)
            P = self._no_cov
            rows_ = np.asarray(visible, bool).reshape(n, 2) & slot_mask
            vv_ = rows_
        else:
            # a row while the contract covers the gap since the last detection
            rows_ = tracked & (age <= self.contract.missed_frames)
        action = _c(action, f64).reshape(n, 2)
        # with recovery, a follower with a lost leader gets the recovery proposal, and then
        # every follower's proposal is clipped to the box and its correction measured with hypot
        # from the policy's proposal (as the filter always did)
        recovering = bool(opt.recovery) and bool(np.any(slot_mask > rows_))
        u_prop, a_nom, active = np.empty((n, 2)), np.empty((n, 2), np.float32), np.empty(n, b1)
        r, wv, target, A, rhs, hp, best, V, w_innov, u_nom = self._work  # reused between calls
        contract = (age, measured, slot_mask, innov_px, self._accel, self._speed, self._vel_age,
                    self._prev_age, self._prev_u, self._bearing, self._bearing_known)  # fmt: skip
        act, coasting, lost = np.empty((n, 2), b1), np.empty((n, 2), b1), np.empty((n, 2), b1)
        u, status, slack = np.empty((n, 2)), np.empty(n, np.int8), np.zeros((n, 2))
        vvalid, h_est, h_pred = np.empty((n, 2), b1), np.empty((n, 2)), np.empty((n, 2))
        act_out, delta = np.empty((n, 2), np.float32), np.empty(n)
        innov, violated = np.empty((n, 2)), np.empty(n, b1)
        prm = self._params_truth if opt.observe == "ground_truth" else self._params
        ex_A, ex_b, ex_act = self._no_extra if extra is None else extra
        outputs = (u, status, slack, h_est, h_pred, vvalid, act_out, delta, innov, violated,
                   coasting, lost, active, a_nom)  # fmt: skip
        if opt.solver == "exact":
            _filter_kernel(rel_, vel_, P, rows_, vv_, action, u_prop, u_last, ex_A, ex_b, ex_act,
                           prm, recovering, *contract, V, w_innov, u_nom, r, wv, act, target, A,
                           rhs, hp, best, *outputs, self._chunks)  # fmt: skip
        else:
            _pre_many(prm, recovering, rows_, vv_, action, u_prop, *contract, V, w_innov, u_nom)
            _setup_many(rel_, vel_, rows_, vv_, u_last, prm, r, wv, act, target, h_est, vvalid, u,
                        best)  # fmt: skip
            g, st = self._general_qp(u_nom, r, wv, P, V, act, target, u, A, rhs, hp, best, slack,
                                     prm, ex_A, ex_b, ex_act)  # fmt: skip
            _safeguard_finish_many(r, wv, P, V, act, target, u, g, st, best, prm, hp, slack,
                                   u_nom, h_est, status, delta, act_out, h_pred)  # fmt: skip
            _post_many(prm, self._params, recovering, rel_, u_prop, u_last, r, act, w_innov,
                       *contract, *outputs)  # fmt: skip
        return FilterResult(
            action=act_out.reshape(shape + (2,)),
            u_nominal=u_prop.reshape(shape + (2,)),
            u_safe=u.reshape(shape + (2,)),
            delta=delta.reshape(shape),
            status=status.reshape(shape),
            slack=slack.reshape(shape + (2,)),
            rows=act.reshape(shape + (2,)),
            barrier_est=h_est.reshape(shape + (2,)),
            barrier_pred=h_pred.reshape(shape + (2,)),
            velocity_valid=vvalid.reshape(shape + (2,)),
            coasting=coasting.reshape(shape + (2,)),
            lost=lost.reshape(shape + (2,)),
            innovation=innov.reshape(shape + (2,)),
            assumption_violated=violated.reshape(shape),
            active=active.reshape(shape),
            action_nominal=a_nom.reshape(shape + (2,)),
        )

    def _general_qp(self, u_nom, r, wv, P, V, act, target, u, A, rhs, hp, best, slack, prm,
                    ex_A, ex_b, ex_act):  # fmt: skip
        """The linearisation loop of ``_filter_kernel`` with a qpsolvers backend (slow; for
        cross-checks): the same steps, the QP solved in Python."""
        opt, n = self.options, u.shape[0]
        g, st = np.full(n, -np.inf), np.zeros(n, np.int8)
        ftol = prm[P_FTOL]

        def solve(idx):
            rows = np.concatenate([A[idx], ex_A[idx]], axis=1)
            bs = np.concatenate([rhs[idx], ex_b[idx]], axis=1)
            mask = np.concatenate([act[idx], ex_act[idx]], axis=1)
            res = solve_cbf_qp(u_nom[idx], rows, bs, self.lb, self.ub, row_mask=mask,
                               solver=opt.solver, slack_weight=opt.slack_weight)  # fmt: skip
            return res.u, res.status, res.slack[:, :2]

        if prm[P_DISCRETE] == 0.0:
            idx = np.arange(n)
            cam = tuple(prm[P_A_M:P_K])
            for i in idx:
                for s in range(2):
                    A[i, s, 0], A[i, s, 1], rhs[i, s], _ = continuous_row_point(
                        r[i, s, 0], r[i, s, 1], wv[i, s, 0], wv[i, s, 1], *cam, self.k,
                        opt.cbf_rate, opt.margin)  # fmt: skip
            u[:], st[:], slack[:] = solve(idx)
            hp[:] = 0.0
            return g, st
        # the nominal itself meets the exact condition: it is the optimum (as in the kernel)
        nominal = np.clip(u_nom, self.lb, self.ub)
        _condition_many(r, wv, P, V, act, target, nominal, prm, ex_A, ex_b, ex_act, hp, g)
        idle = g >= 0.0
        u[idle] = nominal[idle]
        todo = np.flatnonzero(~idle)
        for it in range(opt.iterations + 1):
            _linearise_many(todo, r, wv, P, V, act, target, u, prm, A, rhs, hp, best, ex_A, ex_b,
                            ex_act, g)  # fmt: skip
            if it > 0:
                todo = todo[(g[todo] < -ftol) & (st[todo] == 0)]
            if it == opt.iterations or todo.size == 0:
                break
            new_u, st[todo], slack[todo] = solve(todo)
            moved = np.any(new_u != u[todo], axis=-1)
            u[todo] = new_u
            todo = todo[moved]
        return g, st


#: The most extra rows a follower's QP takes (``SafetyFilter.filter``'s ``extra``): the relaxed
#: QP enumerates the subsets of its rows.
MAX_EXTRA_ROWS = 8
#: Distance by which the QP loosens rows whose polygon is empty before softening them.
QP_TOL = 1e-9
#: Factor on the derived bound of a leader's unpredicted displacement (the default shield's
#: earlier follower-leader bound, ``1.5 a dt^2``, is this at one frame): the bound is first
#: order in the barrier, and the factor covers its curvature over the displacement.
SAFETY_FACTOR = 1.5
#: Standard deviations of the pixel noise an innovation may reach within the contract.
INNOVATION_SIGMAS = 4.0
#: Innovation (px) always allowed: the float32 observation's rounding and the linearisation.
INNOVATION_FLOOR = 0.05
#: Recovery turn rate per radian of bearing (1/s), before the ``recovery_turn_rate`` clip.
RECOVERY_GAIN = 2.0


def _c(x: np.ndarray, dtype) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=dtype)


#: The observation space with room for float32 rounding at its edges.
_OBS_LOW, _OBS_HIGH = (b.astype(np.float64) + 1e-5 * d
                       for b, d in zip(observation_bounds(), (-1, 1), strict=True))  # fmt: skip


@njit
def _unusable_kernel(obs, action, low, high, bad):
    """Per follower: an observation entry outside ``[low, high]`` (NaN included) or a proposed
    action that is not finite; returns whether any follower is."""
    found = False
    for i in range(obs.shape[0]):
        ok = math.isfinite(action[i, 0]) and math.isfinite(action[i, 1])
        for j in range(obs.shape[1]):
            x = obs[i, j]
            if not (low[j] <= x <= high[j]):
                ok = False
        bad[i] = not ok
        found = found or not ok
    return found


def _real(name: str, x, shape: tuple[int, ...], batch_shape: tuple[int, ...]) -> np.ndarray:
    """``x`` as floats of exactly ``shape``, else a ``ValueError`` saying what was expected."""
    arr = np.asarray(x)
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"filter: {name} must hold real numbers, got dtype {arr.dtype}")
    if arr.shape != shape:
        raise ValueError(
            f"filter: {name} has shape {arr.shape}; expected {shape} (the filter's batch_shape "
            f"{batch_shape} + {shape[len(batch_shape) :]})"
        )
    return arr if arr.dtype.kind == "f" else arr.astype(np.float64)  # float32 stays (a copy costs)


# ----------------------------------------------------------------------------- parameters
#: The filter kernels' scalar parameters, as one float64 array (``filter_params``) with a slot
#: per parameter, each named as its TOML field (``[shield]``, ``[barrier]``, the camera's
#: intrinsics ``CameraParams``) or, for the box, ``lb``/``ub``'s components: one bundle
#: instead of 19 positional scalars (numba's parallel loops take an array of numbers at no
#: cost; tuples of arrays slowed them down).
PARAM_NAMES = ("lbx", "lby", "ubx", "uby", *CameraParams._fields, "k", "dt", "cbf_rate", "margin",
               "robust", "discrete", "iterations", "slack_weight", "tol", "ftol", "observe_camera",
               "recovery_turn_rate", "delay_frames", "focal_error", "pixel_variance")  # fmt: skip
(P_LBX, P_LBY, P_UBX, P_UBY, P_A_M, P_A_N, P_FEATURE_HEIGHT, P_A, P_B, P_K, P_DT, P_CBF_RATE,
 P_MARGIN, P_ROBUST, P_DISCRETE, P_ITERATIONS, P_SLACK_WEIGHT, P_TOL, P_FTOL, P_OBSERVE_CAMERA,
 P_RECOVERY_TURN_RATE, P_DELAY_FRAMES, P_FOCAL_ERROR,
 P_PIXEL_VARIANCE) = range(len(PARAM_NAMES))  # fmt: skip


def filter_params(opt: ShieldConfig, contract, cam: CameraParams, k: int, dt: float, box,
                  ftol: float) -> np.ndarray:  # fmt: skip
    """The kernels' parameter bundle (``PARAM_NAMES``) for the shield options ``opt`` and the
    resolved ``[contract]`` (``pixel_variance``: the pixel noise's, rounding included)."""
    var = contract.pixel_std**2 + (1.0 / 12.0 if contract.round_pixels else 0.0)
    values = dict(zip(("lbx", "lby", "ubx", "uby"), box, strict=True), **cam._asdict(), k=k,
                  dt=dt, cbf_rate=opt.cbf_rate, margin=opt.margin, robust=opt.robust,
                  discrete=float(opt.condition == "discrete"), iterations=opt.iterations,
                  slack_weight=opt.slack_weight, tol=QP_TOL, ftol=ftol,
                  observe_camera=float(opt.observe == "camera"),
                  recovery_turn_rate=opt.recovery_turn_rate, delay_frames=contract.delay_frames,
                  focal_error=contract.focal_error, pixel_variance=var)  # fmt: skip
    return np.array([values[name] for name in PARAM_NAMES], np.float64)


@njit(inline="always")
def _camera(prm):
    """The barrier's camera and exponent: ``(a_m, a_n, feature_height, a, b, k)``."""
    return prm[P_A_M], prm[P_A_N], prm[P_FEATURE_HEIGHT], prm[P_A], prm[P_B], int(prm[P_K])


# ----------------------------------------------------------------------------- kernels
# One follower's filter in three steps, each a scalar function over the batch arrays at index
# ``i`` (indexing, not views: views cost reference counting). The exact path fuses them with
# the compiled QP in one parallel kernel; the qpsolvers path runs the same steps as batch
# kernels around a Python QP call. Per-follower state: r, wv (leader positions/velocities),
# act (rows), target (the discrete condition's bound), u, best (g, anchor). ``ex_A, ex_b,
# ex_act`` are the caller's extra rows (``SafetyFilter.filter``), K = ``ex_b.shape[1]`` per
# follower (0: none).


@njit(inline="always")
def _extra_ok(i, ex_A, ex_b, ex_act, ux, uy, tol):
    """Whether ``u`` meets follower ``i``'s active extra rows, to the QP's tolerance."""
    for j in range(ex_b.shape[1]):
        if ex_act[i, j]:
            ax, ay, bj = ex_A[i, j, 0], ex_A[i, j, 1], ex_b[i, j]
            if ax * ux + ay * uy - bj < -tol * (1.0 + abs(ax) + abs(ay) + abs(bj)):
                return False
    return True


@njit(inline="always")
def _setup_one(i, rel, vel, rows_in, vvalid_in, u_last, prm, r, wv, act, target, h_est, vvalid,
               u, best):  # fmt: skip
    """Sanitise the estimates, evaluate h and the discrete targets; start at the last input."""
    a_m, a_n, hf, a, b, k = _camera(prm)
    dt, cbf_rate, margin = prm[P_DT], prm[P_CBF_RATE], prm[P_MARGIN]
    for s in range(2):
        x, y, wx, wy = rel[i, s, 0], rel[i, s, 1], vel[i, s, 0], vel[i, s, 1]
        fin = math.isfinite(wx) and math.isfinite(wy)
        if not fin:  # a broken estimate: assume a still leader, and report it
            wx = wy = 0.0
        # a row needs a finite point in front of the camera
        ok = rows_in[i, s] and math.isfinite(x) and math.isfinite(y) and x > 0.0
        act[i, s] = ok
        vvalid[i, s] = vvalid_in[i, s] and fin and ok
        if not ok:  # a placeholder in front of the camera keeps the row maths finite
            x, y = 1.0, 0.0
        r[i, s, 0], r[i, s, 1], wv[i, s, 0], wv[i, s, 1] = x, y, wx, wy
        h_est[i, s] = barrier_grad_point(x, y, a_m, a_n, hf, a, b, k)[0]
        target[i, s] = discrete_target_point(h_est[i, s], cbf_rate, dt, margin)
    u[i, 0] = min(max(u_last[i, 0], prm[P_LBX]), prm[P_UBX])
    u[i, 1] = min(max(u_last[i, 1], prm[P_LBY]), prm[P_UBY])
    best[i, 0], best[i, 1], best[i, 2] = -math.inf, u[i, 0], u[i, 1]


@njit(inline="always")
def _linearise_one(i, r, wv, P, V, act, target, u, prm, A, rhs, hp, best, ex_A, ex_b, ex_act):
    """The discrete condition's rows linearised at ``u[i]``; returns the exact condition there
    (at its linearisation point a row is exact) and keeps in ``best`` the best point that meets
    the extra rows (the safeguard's anchor: its segment to a QP solution meets them too)."""
    a_m, a_n, hf, a, b, k = _camera(prm)
    dt, robust = prm[P_DT], prm[P_ROBUST]
    ux, uy = u[i, 0], u[i, 1]
    T = step_terms(ux, uy, dt)  # shared by both rows
    g = math.inf
    for s in range(2):
        A[i, s, 0], A[i, s, 1], rhs[i, s], hp[i, s] = discrete_row_terms(
            r[i, s, 0], r[i, s, 1], wv[i, s, 0], wv[i, s, 1], ux, uy, target[i, s], a_m, a_n,
            hf, a, b, k, dt, P[i, s], V[i, s], robust, T,
        )  # fmt: skip
        if act[i, s]:
            g = min(g, A[i, s, 0] * ux + A[i, s, 1] * uy - rhs[i, s])
    if g > best[i, 0] and _extra_ok(i, ex_A, ex_b, ex_act, ux, uy, prm[P_TOL]):
        best[i, 0], best[i, 1], best[i, 2] = g, ux, uy
    return g


@njit
def _condition_one(i, r, wv, P, V, act, target, ux, uy, prm, hp):
    """The exact one-step condition at ``u`` (least over the rows; ``inf`` without any);
    writes the predicted barriers into ``hp[i]``."""
    a_m, a_n, hf, a, b, k = _camera(prm)
    dt, robust = prm[P_DT], prm[P_ROBUST]
    g = math.inf
    T = step_terms(ux, uy, dt)
    for s in range(2):
        gs, hp[i, s] = discrete_condition_terms(
            r[i, s, 0], r[i, s, 1], wv[i, s, 0], wv[i, s, 1], target[i, s], a_m, a_n, hf, a, b,
            k, dt, P[i, s], V[i, s], robust, T,
        )  # fmt: skip
        if act[i, s]:
            g = min(g, gs)
    return g


@njit
def _safeguard_one(i, r, wv, P, V, act, target, u, g, st, best, prm, hp, slack):
    """After the linearisations: if the solution misses the exact condition by more than
    ``ftol`` (the condition curves strongly near the image border and the linearisations did
    not converge onto it), back off along the segment towards the safest point linearised at,
    by bisection, to the nearest point where it holds; if no such point was seen keep the
    least violating one and report the step as relaxed. Returns the status. (Both ends of the
    segment meet the extra rows, so every point on it does: they are half-planes.)"""
    if not (g < -prm[P_FTOL] and st == 0):
        return st
    ux, uy = u[i, 0], u[i, 1]
    bx, by = best[i, 1], best[i, 2]
    if best[i, 0] >= 0.0:
        lo, hi = 0.0, 1.0  # fraction of the way from u to the anchor
        for _ in range(16):  # to 1.5e-5 of the segment
            mid = 0.5 * (lo + hi)
            vx, vy = ux + mid * (bx - ux), uy + mid * (by - uy)
            if _condition_one(i, r, wv, P, V, act, target, vx, vy, prm, hp) >= 0.0:
                hi = mid
            else:
                lo = mid
        ux, uy = ux + hi * (bx - ux), uy + hi * (by - uy)
    else:
        ux, uy, st = bx, by, 1
    u[i, 0], u[i, 1] = ux, uy
    _condition_one(i, r, wv, P, V, act, target, ux, uy, prm, hp)
    a_m, a_n, hf, a, b, k = _camera(prm)
    dt, robust = prm[P_DT], prm[P_ROBUST]
    T = step_terms(ux, uy, dt)
    for s in range(2):  # the reported slack: the exact condition's violation
        slack[i, s] = 0.0
        if st == 1 and act[i, s]:
            slack[i, s] = max(0.0, -discrete_condition_terms(
                r[i, s, 0], r[i, s, 1], wv[i, s, 0], wv[i, s, 1], target[i, s], a_m, a_n, hf,
                a, b, k, dt, P[i, s], V[i, s], robust, T)[0])  # fmt: skip
    return st


@njit(inline="always")
def _finish_one(i, u, u_nom, prm, act, h_est, hp, slack, status, st, delta, action, h_pred):
    """Outputs of one follower: status, correction, the normalised action, masked reports."""
    ux, uy = u[i, 0], u[i, 1]
    status[i] = st
    delta[i] = math.sqrt((ux - u_nom[i, 0]) ** 2 + (uy - u_nom[i, 1]) ** 2)
    # the normalised action the env applies (the inverse of its rescaling)
    action[i, 0] = min(max(input_to_action_point(ux, prm[P_LBX], prm[P_UBX]), -1.0), 1.0)
    action[i, 1] = min(max(input_to_action_point(uy, prm[P_LBY], prm[P_UBY]), -1.0), 1.0)
    for s in range(2):
        h_pred[i, s] = hp[i, s] if act[i, s] else 0.0
        if not act[i, s]:
            slack[i, s] = 0.0
            h_est[i, s] = 0.0


# The contract's bookkeeping around each follower's QP (module docstring, "The tightening" and
# "Outside the contract"): before it, the velocity estimates' ages, the bound V on each
# leader's unseen displacement and the recovery proposal; after it, the statuses, the
# innovations against what the contract allows, and the state the next step needs.


@njit(inline="always")
def _unseen_displacement(j, w, known, a, speed, dt):
    """The bound (m) on how far a leader may end up from where the constant-velocity
    prediction puts it, ``j`` frames after its last detection, with a velocity estimate taken
    ``w`` frames before that detection: ``SAFETY_FACTOR a dt^2 j (j + 1 + 2 w) / 2``; a leader
    whose velocity is not known yet (``known`` False, predicted still) ``v_max dt j + a (j
    dt)^2 / 2``. A ``j`` or ``w`` that is not finite (no track) counts as 1 or 0."""
    j = j if math.isfinite(j) else 1.0
    w = max(w, 0.0) if math.isfinite(w) else 0.0
    if known:
        return 0.5 * SAFETY_FACTOR * a * dt**2 * j * (j + 1.0 + 2.0 * w)
    return speed * dt * j + 0.5 * a * (j * dt) ** 2


@njit(inline="always")
def _pre_one(i, prm, recovering, rows_in, vknown, action, u_prop, age, measured, slot_mask,
             innov_px, accel, speed, vel_age, prev_age, prev_u, bearing, bearing_known, V,
             w_innov, u_nom):  # fmt: skip
    """The proposed input ``u_prop`` (the action clipped and mapped), ages, the
    unseen-displacement bound ``V`` (squared) and the QP's proposal ``u_nom``."""
    dt = prm[P_DT]
    u_prop[i, 0] = action_to_input_point(action[i, 0], prm[P_LBX], prm[P_UBX])
    u_prop[i, 1] = action_to_input_point(action[i, 1], prm[P_LBY], prm[P_UBY])
    for s in range(2):
        old = vel_age[i, s]
        w_innov[i, s] = old - prev_age[i, s]  # the previous frame's, for its innovation
        # the two-frame difference is refreshed by a detection right after a detection
        if measured[i, s] and prev_age[i, s] == 0.0:
            vel_age[i, s] = 0.0
        else:
            vel_age[i, s] = old + 1.0 if math.isfinite(age[i, s]) else math.inf
        V[i, s] = 0.0
        if prm[P_OBSERVE_CAMERA] != 0.0:
            d = _unseen_displacement(1.0 + prm[P_DELAY_FRAMES] + age[i, s],
                                     vel_age[i, s] - age[i, s], vknown[i, s], accel[i, s],
                                     speed[i, s], dt)  # fmt: skip
            V[i, s] = d * d
    ux, uy = u_prop[i, 0], u_prop[i, 1]
    if recovering:
        ux = min(max(ux, prm[P_LBX]), prm[P_UBX])
        uy = min(max(uy, prm[P_LBY]), prm[P_UBY])
        for s in range(2):  # the first lost leader is the one looked for
            if slot_mask[i, s] and not rows_in[i, s]:
                # stop translating, turn towards its last estimated bearing (unknown: left)
                rate = prm[P_RECOVERY_TURN_RATE]
                b = bearing[i, s] if bearing_known[i, s] else math.inf
                ux = min(max(0.0, prm[P_LBX]), prm[P_UBX])
                uy = min(max(min(max(RECOVERY_GAIN * b, -rate), rate), prm[P_LBY]), prm[P_UBY])
                break
    u_nom[i, 0], u_nom[i, 1] = ux, uy


@njit(inline="always")
def _innovation_allowance(i, s, cam, r, u_last, w, age, prev_u, accel, speed):
    """The largest innovation (px) the contract allows a detection of slot ``s`` after a gap
    of ``g`` frames (the previous frame's age + 1; ``cam``: the filter's own intrinsics): the
    leader's unpredictable displacement over the gap (``_unseen_displacement``) through the
    pixel Jacobian, ``INNOVATION_SIGMAS`` standard deviations of the pixel noise (rounding
    included) carried through the two-frame prediction (``(1 + g)^2 + g^2 + 1`` variances),
    and the calibration error's share: a focal length off by ``eps`` misplaces the follower's
    own motion by up to ``eps (|dv| + sqrt(2) |r| |d omega|) dt`` per frame where its input
    changed by ``du``."""
    dt = cam[P_DT]
    x, y = r[i, s, 0], r[i, s, 1]
    j00, j01, j10 = pixel_jacobian_point(x, y, cam[P_A_M], cam[P_A_N], cam[P_FEATURE_HEIGHT])
    jn = math.sqrt(j00 * j00 + j01 * j01 + j10 * j10 + 0.0)
    g = age + 1.0
    e = _unseen_displacement(g, w, True, accel, speed, dt)
    g = g if math.isfinite(g) else 1.0
    du0, du1 = abs(u_last[i, 0] - prev_u[i, 0]), abs(u_last[i, 1] - prev_u[i, 1])
    cal = cam[P_FOCAL_ERROR] * (du0 + math.sqrt(2.0) * math.hypot(x, y) * du1) * dt * g
    noise = INNOVATION_SIGMAS * math.sqrt(cam[P_PIXEL_VARIANCE] * ((1.0 + g) ** 2 + g**2 + 1.0))
    return jn * (e + cal) + noise + INNOVATION_FLOOR


@njit(inline="always")
def _post_one(i, prm, cam, recovering, rel, u_prop, u_last, r, act, w_innov, age, measured,
              slot_mask, innov_px, accel, speed, vel_age, prev_age, prev_u, bearing,
              bearing_known, u, status, delta, innov, violated, coasting, lost, active,
              a_nom):  # fmt: skip
    """Statuses, innovations and the contract check, where the shield acted, the proposal as
    an action; then what the next step needs: each leader's bearing (turned by the follower's
    own turn over this step), the ages, the input."""
    if recovering:  # the correction is measured from the policy's proposal
        delta[i] = math.hypot(u[i, 0] - u_prop[i, 0], u[i, 1] - u_prop[i, 1])
    any_coasting = any_lost = bad = False
    for s in range(2):
        lost[i, s] = slot_mask[i, s] and not act[i, s]
        coasting[i, s] = act[i, s] and not measured[i, s]
        any_lost, any_coasting = any_lost or lost[i, s], any_coasting or coasting[i, s]
        innov[i, s] = math.hypot(innov_px[i, s, 0], innov_px[i, s, 1])
        if prm[P_OBSERVE_CAMERA] != 0.0:
            bad = bad or innov[i, s] > _innovation_allowance(
                i, s, cam, r, u_last, w_innov[i, s], prev_age[i, s], prev_u, accel[i, s],
                speed[i, s])  # fmt: skip
    violated[i] = bad
    if status[i] == _OPTIMAL:
        if any_lost:
            status[i] = _LOST
        elif any_coasting:
            status[i] = _COASTING
    active[i] = delta[i] > ACTED or (status[i] != _OPTIMAL and status[i] != _COASTING)
    a_nom[i, 0] = input_to_action_point(u_prop[i, 0], prm[P_LBX], prm[P_UBX])
    a_nom[i, 1] = input_to_action_point(u_prop[i, 1], prm[P_LBY], prm[P_UBY])
    for s in range(2):
        b = bearing[i, s]
        if act[i, s]:
            b = math.atan2(rel[i, s, 1], rel[i, s, 0])
            bearing_known[i, s] = True
        b = b - u[i, 1] * prm[P_DT]
        bearing[i, s] = math.atan2(math.sin(b), math.cos(b))  # wrapped
        prev_age[i, s] = age[i, s]
    prev_u[i, 0], prev_u[i, 1] = u_last[i, 0], u_last[i, 1]


@njit
def _pre_many(prm, recovering, rows_in, vknown, action, u_prop, age, measured, slot_mask,
              innov_px, accel, speed, vel_age, prev_age, prev_u, bearing, bearing_known, V,
              w_innov, u_nom):  # fmt: skip
    for i in range(u_prop.shape[0]):
        _pre_one(i, prm, recovering, rows_in, vknown, action, u_prop, age, measured, slot_mask,
                 innov_px, accel, speed, vel_age, prev_age, prev_u, bearing, bearing_known, V,
                 w_innov, u_nom)  # fmt: skip


@njit
def _post_many(prm, cam, recovering, rel, u_prop, u_last, r, act, w_innov, age, measured,
               slot_mask, innov_px, accel, speed, vel_age, prev_age, prev_u, bearing,
               bearing_known, u, status, slack, h_est, h_pred, vvalid, action, delta, innov,
               violated, coasting, lost, active, a_nom):  # fmt: skip
    for i in range(u.shape[0]):
        _post_one(i, prm, cam, recovering, rel, u_prop, u_last, r, act, w_innov, age, measured,
                  slot_mask, innov_px, accel, speed, vel_age, prev_age, prev_u, bearing,
                  bearing_known, u, status, delta, innov, violated, coasting, lost, active,
                  a_nom)  # fmt: skip


@chunked
def _filter_kernel(rel, vel, P, rows_in, vvalid_in, proposed, u_prop, u_last, ex_A, ex_b, ex_act,
                   prm, recovering, age, measured, slot_mask, innov_px, accel, speed, vel_age,
                   prev_age, prev_u, bearing, bearing_known, V, w_innov, u_nom, r, wv, act,
                   target, A, rhs, hp, best, u, status, slack, h_est, h_pred, vvalid, action,
                   delta, innov, violated, coasting, lost, active, a_nom, nchunks):  # fmt: skip
    """eq. (13) for N followers with the exact QP and the contract's bookkeeping, all steps
    fused in one pass; see ``SafetyFilter``. ``prm``: ``filter_params``; each QP has the two
    leader rows and the K extra rows. (Arrays positional: numba's parallel loops take them
    so; the scalars are the one bundle ``prm``.)"""
    n = u_nom.shape[0]
    m = 2 + ex_b.shape[1]
    lbx, lby, ubx, uby = prm[P_LBX], prm[P_LBY], prm[P_UBX], prm[P_UBY]
    a_m, a_n, hf, a, b, k = _camera(prm)
    discrete, iterations = prm[P_DISCRETE] != 0.0, int(prm[P_ITERATIONS])
    slack_weight, tol, ftol = prm[P_SLACK_WEIGHT], prm[P_TOL], prm[P_FTOL]
    cbf_rate, margin = prm[P_CBF_RATE], prm[P_MARGIN]
    for chunk in prange(nchunks):  # followers are independent: split them over the cores
        Ai, bi, ai, si = np.empty((m, 2)), np.empty(m), np.empty(m, np.bool_), np.empty(m)
        work = workspace(m)
        for i in range(chunk * n // nchunks, (chunk + 1) * n // nchunks):
            _pre_one(i, prm, recovering, rows_in, vvalid_in, proposed, u_prop, age, measured,
                     slot_mask, innov_px, accel, speed, vel_age, prev_age, prev_u, bearing,
                     bearing_known, V, w_innov, u_nom)  # fmt: skip
            _setup_one(i, rel, vel, rows_in, vvalid_in, u_last, prm, r, wv, act, target, h_est,
                       vvalid, u, best)  # fmt: skip
            un, wn = u_nom[i, 0], u_nom[i, 1]
            for s in range(2):
                ai[s] = act[i, s]
            for j in range(m - 2):  # fixed over the linearisations
                Ai[2 + j, 0], Ai[2 + j, 1] = ex_A[i, j, 0], ex_A[i, j, 1]
                bi[2 + j], ai[2 + j] = ex_b[i, j], ex_act[i, j]
            st = 0
            if not discrete:
                for s in range(2):
                    Ai[s, 0], Ai[s, 1], bi[s], _ = continuous_row_point(
                        r[i, s, 0], r[i, s, 1], wv[i, s, 0], wv[i, s, 1], a_m, a_n, hf, a, b, k,
                        cbf_rate, margin)  # fmt: skip
                u[i, 0], u[i, 1], st = qp_point(un, wn, Ai, bi, ai, lbx, lby, ubx, uby,
                                                slack_weight, tol, si, work)  # fmt: skip
                hp[i, 0] = hp[i, 1] = 0.0
            else:
                # the nominal itself meets the exact condition (the shield is idle): it is the
                # optimum, no QP needed
                cx, cy = min(max(un, lbx), ubx), min(max(wn, lby), uby)
                g = _condition_one(i, r, wv, P, V, act, target, cx, cy, prm, hp)
                if g >= 0.0 and _extra_ok(i, ex_A, ex_b, ex_act, cx, cy, tol):
                    u[i, 0], u[i, 1] = cx, cy
                    si[0] = si[1] = 0.0
                    iters = -1
                else:
                    iters = iterations
                for it in range(iters + 1):  # sequential linearisation of the condition
                    g = _linearise_one(i, r, wv, P, V, act, target, u, prm, A, rhs, hp, best,
                                       ex_A, ex_b, ex_act)  # fmt: skip
                    # done once a QP solution meets the exact condition, when the QP had to
                    # relax, or when the budget is spent; g is then the condition at u
                    if (it > 0 and (g >= -ftol or st != 0)) or it == iters:
                        break
                    for s in range(2):
                        Ai[s, 0], Ai[s, 1], bi[s] = A[i, s, 0], A[i, s, 1], rhs[i, s]
                    nux, nuy, st = qp_point(un, wn, Ai, bi, ai, lbx, lby, ubx, uby, slack_weight,
                                            tol, si, work)  # fmt: skip
                    if nux == u[i, 0] and nuy == u[i, 1]:  # linearised at its own solution
                        break
                    u[i, 0], u[i, 1] = nux, nuy
            for s in range(2):
                slack[i, s] = si[s]
            if discrete:
                st = _safeguard_one(i, r, wv, P, V, act, target, u, g, st, best, prm, hp, slack)
            _finish_one(i, u, u_nom, prm, act, h_est, hp, slack, status, st, delta, action,
                        h_pred)  # fmt: skip
            _post_one(i, prm, prm, recovering, rel, u_prop, u_last, r, act, w_innov, age,
                      measured, slot_mask, innov_px, accel, speed, vel_age, prev_age, prev_u,
                      bearing, bearing_known, u, status, delta, innov, violated, coasting,
                      lost, active, a_nom)  # fmt: skip


@njit
def _setup_many(rel, vel, rows_in, vvalid_in, u_last, prm, r, wv, act, target, h_est, vvalid, u,
                best):  # fmt: skip
    for i in range(rel.shape[0]):
        _setup_one(i, rel, vel, rows_in, vvalid_in, u_last, prm, r, wv, act, target, h_est,
                   vvalid, u, best)  # fmt: skip


@njit
def _linearise_many(idx, r, wv, P, V, act, target, u, prm, A, rhs, hp, best, ex_A, ex_b, ex_act,
                    g):  # fmt: skip
    for i in idx:
        g[i] = _linearise_one(i, r, wv, P, V, act, target, u, prm, A, rhs, hp, best, ex_A, ex_b,
                              ex_act)  # fmt: skip


@njit
def _condition_many(r, wv, P, V, act, target, u, prm, ex_A, ex_b, ex_act, hp, g):
    """The exact condition at ``u`` per follower, ``-inf`` where ``u`` misses an extra row."""
    for i in range(u.shape[0]):
        g[i] = _condition_one(i, r, wv, P, V, act, target, u[i, 0], u[i, 1], prm, hp)
        if not _extra_ok(i, ex_A, ex_b, ex_act, u[i, 0], u[i, 1], prm[P_TOL]):
            g[i] = -math.inf


@njit
def _safeguard_finish_many(r, wv, P, V, act, target, u, g, st, best, prm, hp, slack, u_nom,
                           h_est, status, delta, action, h_pred):  # fmt: skip
    for i in range(u.shape[0]):
        s_i = st[i]
        if prm[P_DISCRETE] != 0.0:
            s_i = _safeguard_one(i, r, wv, P, V, act, target, u, g[i], s_i, best, prm, hp, slack)
        _finish_one(i, u, u_nom, prm, act, h_est, hp, slack, status, s_i, delta, action, h_pred)
