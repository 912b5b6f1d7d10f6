"""The visibility safety filter: eq. (13) for every follower, from what its camera shows.

For each follower the filter reconstructs its leaders' relative positions and velocities
(``visform.safety.estimation``), builds one CBF row per leader currently in view, and projects the
proposed input onto the safe set with the QP of ``visform.safety.qp``.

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
hard, ``visform.safety.qp``) and reports it.

The contract (``[contract]``, ``visform_env.config.ContractConfig``; docs/contract.md).
The shield promises ``h >= 0`` after every step within the contract for every leader the
follower should keep in view: status OPTIMAL or COASTING (feasible, and every such leader gave
a row: a LOST step promises nothing, its missed-frames bound broke), no assumption seen to
break, the two-frame difference tracker (``visform.baselines.rollout.in_contract``), provided that:
the scripted leader's acceleration is at most ``a_L`` (centripetal included: speed x turn rate), a
following leader's at most ``shield.follower_leader_accel``, its speed at most
``leader_speed`` (the robots' limit for a following leader); pixel noise has a standard
deviation of at most ``pixel_std``; at most ``missed_frames`` consecutive frames are missed;
the latency is at most ``delay_frames`` = D frames; the assumed focal length is within
``[focal_scale_min, focal_scale_max]`` of the true one; ``dt <= max_dt``.

The tightening derived from them. Let the leader's last detection be ``age`` frames ago
(frames of the measurement's time; 0 when seen now), measured D frames late, and let its
velocity estimate ``w^`` be the two-frame difference of a pair ``W`` frames older than that
detection. The difference is the mean velocity over its frame pair, so at the pair's time
``|w^ - w| <= a dt / 2``, and ``W`` frames later ``<= a dt (W + 1/2)``. (The tracker refreshes
it at every detection of a track: after ``g - 1`` missed frames with the mean over the gap,
``visform.safety.estimation.gap_velocity_point``, within ``a g dt / 2`` of the velocity at the
detection: ``W = (g - 1) / 2``.) The prediction
carries the detection over ``j = 1 + D + age`` frames (the delay multiplies the horizon the
leader moves unseen), along which ``|integral w - w^ j dt| <= a dt (W + 1/2) j dt + a (j
dt)^2 / 2``, so the leader ends up within

    e = a dt^2 j (j + 1 + 2 W) / 2    (a dt^2 at j = 1, W = 0)

of where the constant-velocity model puts it; a leader whose velocity is not known yet is
predicted still and ends up within ``v_max dt j + a (j dt)^2 / 2``. The discrete condition is
tightened by how far ``h`` may fall over the disc of radius ``e`` around the prediction
(``visform.safety.barrier.displacement_drop``: the smaller of ``e G``, ``G`` a bound on ``|grad
h|`` over the disc, and ``h`` less a lower bound on ``h`` over it, ``disc_barrier_floor``, both
derived there for the pinhole model: bounds for every displacement up to ``e``, issue 23; the
first-order ``1.5 e |grad h|`` at the prediction they replace let 33-58 of ~390,000 sampled
accepted steps end with ``h < 0``; ``barrier_tightening``, inside the compiled kernels, which
the single and batched shields share), plus ``robust`` standard deviations of the predicted
barrier from the tracker's covariance, which carries the pixel noise (and rounding, 1/12 px^2;
the probability this stands for: docs/contract.md). A leader missed for longer than
``missed_frames`` gets no row: the step is LOST, never a silent OPTIMAL, and with
``shield.recovery`` the follower's proposal becomes "stop translating, turn towards the leader's
last estimated bearing at up to ``recovery_turn_rate``" until it is seen again (its other
leader's row still holds; while that one is in view, "back up" instead of "stop": backing turns
every bearing towards the optical axis, so a follower between its two leaders, which its other
row keeps from turning, still brings the lost one into view: ``filter_kernels.
RECOVERY_BACK_SPEED``). A focal length off by ``eps`` leaves ``h`` exact now (pixels are
re-projected with the same intrinsics) and misplaces only the follower's own motion in the
prediction, by ``eps (|dv| + sqrt(2) |r| |d omega|) dt`` for an input change ``du`` between
frames: the margin absorbs it (measured: the stress grid's focal-scale variants), and the
innovation check below allows for it.

Outside the contract the shield says so: each detection that meets a track with a known
velocity gives an innovation, predicted minus observed pixels; beyond what the contract
allows (``filter_kernels._innovation_allowance``: ``e`` over the gap through the pixel
Jacobian, 4 standard deviations of the pixel noise through the two-frame prediction, the focal
error's share) the follower-step is flagged ``assumption_violated``: the guarantee did not apply.

A following leader's bound is checked on the step itself (issue 17). The innovation sees a
leader's unpredicted motion one frame late, and not at all when that motion takes the leader
out of the image, which is when it matters (``dense10``: a PPO-driven follower reversed from
1.1 to -1.5 m/s in one step, 53 m/s^2, and the follower behind it lost it on a step reported
optimal and within the contract). In sampled positions the assumption reads: the second
difference ``|p_{k+1} - 2 p_k + p_{k-1}|`` of the leader's position is at most ``a dt^2``
(``|acceleration| <= a`` implies it; summed over the prediction it gives exactly the ``e``
above, before the factor 1.5). The shield applies every follower's input itself, so it knows
this step's second difference of each following leader exactly, from that leader's input now
and its last one (``filter_kernels.second_difference_point``, eq. 1). A row with a known
velocity whose prediction spans a frame where the bound was exceeded (from the velocity's
frame pair, ``delay + vel_age`` frames back, to this step) flags the follower-step
``assumption_violated``, on the step whose guarantee it voids.

The shield enforces its following leaders' bound (issue 23). The check above only reports a
broken bound; nothing kept a follower that leads another within it (``paper_triangle``, random
policy: R2's applied input broke it on 421 of 599 steps, up to 58.5 m/s^2, voiding R3's
promise). So every follower that leads another follower takes its input, in its own QP, from
the rate box around its last applied input (``filter_kernels.rate_box_point``, derived there:
``|v - v_p| <= dv``, ``|omega - omega_p| <= dw`` with ``dt dv + (|v_p| + dv) dt^2 dw / 2``
within what the steady turn ``d0`` leaves of ``follower_leader_accel dt^2``), intersected
with the actuator box: linear, in the QP's box, so the exact and the qpsolvers paths and the
single and batched shields share it (``SafetyFilter.input_box``). The box always holds the
last input, so it never empties the QP; ``visform_env.contract`` refuses a bound below what
holding the robots' fastest steady turn needs plus twice the leader's acceleration.

Which rows give way first. The rate box is hard, as the actuator bounds are; when the QP is
infeasible the leaders' view-keeping rows are softened first, the extra (collision) rows
last (``EXTRA_ROW_SCALE``). Why: a follower's own rows speak for one follower-step and are
reported (RELAXED) on it; its rate box speaks for every follower behind it, whose rows (and
whose followers' rows) rest on the bound for ``delay + velocity age`` frames each, so giving
it up would void several promises to keep one, and silently for them. A follower that cannot
brake or turn as a collision row wants within its rate box has its collision row softened
(``RELAXED``, counted as every relaxed step); the measured grids count the collisions. The
check above stays as a backstop: with the box it flags a step only if the box's derivation
were wrong, or where the input applied is not the shield's (the braking input of ``INVALID``
followers is clipped to the box too).

The discrete condition on the robust barrier (issue 23). The tightening bounds the barrier after
the step over every place the leader may be then, ``h(r_k+1) >= h(r^_k+1) - drop(e_j)``; the
target it must reach starts from the same bound now, ``h_rob = h(r^_k) - drop(e_(j-1))`` (the
estimate now is the detection carried ``j - 1 = D + age`` frames, wrong by up to that many
frames' ``e``; 0 right after a detection without delay), ``target = max(0, eps + (1 - gamma
dt)(h_rob - eps))``, with ``h_rob`` taken no lower than 0 while the estimate itself is inside
(``h >= 0``): the target stays at least ``eps gamma dt``, above the accepted linearisation miss
``ftol`` (half of it), as it was from ``h``. The promise needs only that: ``h >= h(r^_k+1) -
drop >= target - ftol > 0``. From ``h`` itself, as before, the condition asked every step to win
the whole tightening back, ``h(r^_k+1) - h(r^_k) >= drop - gamma dt (h - eps)``, which no input
can once ``drop`` passes ``gamma dt (h - eps)``. On the robust barrier only the disc's growth
over the step, ``drop(e_j) - drop(e_(j-1))``, is to be won back (stress grid cells, seeds 0-1,
relaxed steps: ``combined`` ``dense10`` nominal 792 -> 632, ``wedge10`` 618 -> 500, ``delay4``
``paper_triangle`` chase_leader 154 -> 102).

A step that starts with a leader outside the safe set (``h < -eps gamma dt / (1 - gamma dt)``,
after a relaxed step or a leader reacquired beyond the border) cannot promise ``h >= 0`` from
the discrete condition as written, which then only asks ``h`` to recover at the rate
``gamma``: its bound is ``max(0, .)`` (``visform.safety.barrier.discrete_target_point``), so such a
step either brings ``h`` back to 0 or is RELAXED (issue 17: a coasting step after a relaxed
one, reported feasible, ended with ``h = -0.07``).

Extra rows (``filter(..., extra=(A, b, active))``; the shields' ``extra_rows``): any other
linear constraint on a follower's input, ``A u >= b`` (issue 17's collision rows), joins the
leaders' rows in every QP of the step, fixed over the linearisations and softened with them when
the QP is infeasible, but with priority: scaled by ``EXTRA_ROW_SCALE`` (same half-plane), their
squared slack weighs ``EXTRA_ROW_SCALE^2`` times a leader row's, so when both cannot hold the
relaxed input keeps robots apart before it keeps the leaders in view (the exact solver; a
qpsolvers backend, for cross-checks, weighs them alike: its interior point fails on the slack QP
so weighted). Rows marked ``yields`` (``extra=(A, b, active, yields)``: the barriers after
``visibility`` in ``[barriers] priority``) stand below the leaders' instead, strictly: when the
QP is infeasible they give way first, each kept as far as the rows above it allow
(``qp_kernel.qp_point_yielding``), and a step on which only they gave way is OPTIMAL with the
leaders' rows met (the exact solver; the qpsolvers backends weigh them as any extra row).
The discrete condition's safeguard only backs off towards points that meet them, so a
feasible step's input always meets every extra row but the yielding ones.

Input the filter cannot use. Arrays of the wrong shape or of a non-numeric dtype are a
``ValueError`` naming the expected shape, before any compiled code reads them. A follower whose
proposed action is not finite, or whose observation is not finite or lies outside the
observation space (``visform_env.core.observation_bounds``: a pixel beyond the image cannot
come from the camera), gets status ``INVALID`` and the braking input ``(0, 0)`` clipped to its box
(the actuator bounds, within the rate box of a follower that leads another),
no rows and zero slack and barriers; its frame reaches the tracker as a frame without
detections (as a dropped frame would). The other followers are unaffected.

The compiled kernels are in ``visform.safety.filter_kernels``. Over 400 lines: about a hundred are
this derivation of the contract; the rest is the one class, its result and its input checks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from visform.safety.barrier import continuous_row_point
from visform.safety.estimation import (
    TE_AGE,
    TE_RX,
    TE_VX,
    TF_TRACKED,
    TF_VVALID,
    FollowerModel,
    LeaderTracker,
    Track,
    decode_flat,
    track_of,
)
from visform.safety.filter_kernels import (
    ACTED,
    COASTING,
    F_DISCRETE,
    F_RECOVERING,
    MAX_EXTRA_ROWS,
    O_ACTION,
    O_ACTION_NOMINAL,
    O_ACTIVE,
    O_COASTING,
    O_DELTA,
    O_H_EST,
    O_H_PRED,
    O_INNOV,
    O_LOST,
    O_ROWS,
    O_SLACK,
    O_STATUS,
    O_U_NOMINAL,
    O_U_SAFE,
    O_VIOLATED,
    O_VVALID,
    OPTIMAL,
    OUT_BYTES,
    P_A,
    P_A_M,
    P_A_N,
    P_B,
    P_FEATURE_HEIGHT,
    P_FTOL,
    QP_TOL,
    S_ACCEL,
    S_BEARING,
    S_BEARING_KNOWN,
    S_BREAK_AGE,
    S_PREV_AGE,
    S_PREV_U,
    S_SIGHTING,
    S_SPEED,
    S_VEL_AGE,
    S_WIDTH,
    W_A,
    W_HP,
    W_R,
    W_RHS,
    W_U_NOM,
    W_WIDTH,
    W_WV,
    any_lost,
    condition_many,
    filter_flags,
    filter_kernel,
    filter_params,
    following_leaders_many,
    linearise_many,
    post_many,
    pre_many,
    rate_box_many,
    safeguard_finish_many,
    settle_bearings,
    setup_many,
)
from visform.safety.qp import QPStatus, solve_cbf_qp, validate_solver
from visform_env.config import ScenarioConfig, ShieldConfig
from visform_env.contract import follower_leader_bound
from visform_env.core import OBS_DIM, SLOT_FEATURES, observation_bounds
from visform_env.jit import await_ahead, chunk_count, compile_ahead, njit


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
    assumption_violated: np.ndarray  # (...,) outside [contract]: an innovation, a leader's jump
    active: np.ndarray  # (...,) where the shield acted (``shield_active``)
    action_nominal: np.ndarray  # (..., 2) float32: u_nominal as a normalised action


def filter_result(**fields: np.ndarray) -> FilterResult:
    """``FilterResult(**fields)`` without the frozen dataclass's ``__init__``, which sets each
    of the 16 fields through ``object.__setattr__`` (3.5 us a step against 0.8 us so): the same
    instance, its ``__dict__`` filled at once."""
    res = object.__new__(FilterResult)
    res.__dict__.update(fields)
    return res


def shield_active(delta: np.ndarray, status: np.ndarray) -> np.ndarray:
    """Where the shield acted: it changed the input, its QP was not feasible, or it ran its
    recovery for a lost leader (a coasting step with the input unchanged is not acting)."""
    return (delta > ACTED) | ((status != OPTIMAL) & (status != COASTING))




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
        validate_solver(self.options.solver, None)
        # the following leaders' bound, as set or the delay's default (``visform_env.contract``)
        self.follower_leader_accel = follower_leader_bound(config, self.options)
        self.model = FollowerModel.from_config(config)
        self.k = config.barrier.k
        self.batch_shape = tuple(batch_shape)
        f = config.formation_graph
        if not self.batch_shape or self.batch_shape[-1] != len(f.followers):
            raise ValueError(
                f"SafetyFilter: batch_shape must end in the number of followers "
                f"({len(f.followers)}), got {self.batch_shape}"
            )
        self.lb = self.model.lower
        self.ub = self.model.upper
        self.intr_true = config.camera.intrinsics()
        self._box = (*(float(x) for x in self.lb), *(float(x) for x in self.ub))
        contract = self.contract = config.resolved_contract
        # the bound on each slot's leader acceleration: the scripted leader's, or that of a
        # leader that is itself a follower (whose next move no camera predicts)
        follows = np.array([[f.slot_mask[i, s] and f.slot_leaders[i, s] != f.leader
                             for s in range(2)] for i in range(len(f.followers))])  # fmt: skip
        accel = np.where(follows, self.follower_leader_accel, contract.leader_accel)
        n = self._n = math.prod(self.batch_shape)
        lead = self.batch_shape[:-1]
        # what the filter keeps per follower between steps, one block with named slots
        # (``filter_kernels.STATE_SLOTS``): the ages, the last input, each leader's last
        # estimated bearing (turned with the follower since; recovery) and a detection's
        # ``(x, y, omega)`` until its bearing is worked out (``filter_kernels._bearing_of``;
        # NaN: none pending), the contract's bounds per slot (constants), the frames since each
        # following leader last broke its bound (module docstring)
        st = self._state = np.zeros((n, S_WIDTH))
        for at in (S_PREV_AGE, S_VEL_AGE, S_BREAK_AGE):
            st[:, at : at + 2] = np.inf
        st[:, S_SIGHTING : S_SIGHTING + 6] = np.nan
        st[:, S_ACCEL : S_ACCEL + 2] = np.broadcast_to(accel, lead + accel.shape).reshape(n, 2)
        # the bound on each slot's leader speed when its velocity is not yet known (a following
        # leader: the robots' speed limit)
        st[:, S_SPEED : S_SPEED + 2] = np.broadcast_to(
            np.where(follows, max(abs(self.lb[0]), abs(self.ub[0])), contract.leader_speed),
            lead + accel.shape).reshape(n, 2)  # fmt: skip
        # the tracker keeps each velocity estimate within that bound (issue 23: a pixel of
        # noise at range made the two-frame difference report 70-100 m/s)
        self.tracker = LeaderTracker.from_config(
            config, self.batch_shape,
            max_speed=st[:, S_SPEED : S_SPEED + 2].reshape(self.batch_shape + (2,)))
        # each slot's leader as a follower index of the same copy (-1: the scripted leader or
        # no leader)
        index = {robot: k for k, robot in enumerate(f.followers)}
        self._lead = np.array([[index.get(int(f.slot_leaders[i, s]), -1) if follows[i, s] else -1
                                for s in range(2)] for i in range(len(f.followers))],
                              np.intp).reshape(-1, 2)  # fmt: skip
        # the followers that lead another follower: their QP box is the rate box around their
        # last input (``filter_kernels.rate_box_point``) that keeps the bound their followers'
        # rows assume (module docstring, "The shield enforces its following leaders' bound")
        leads = np.zeros(len(f.followers), bool)
        leads[self._lead[self._lead >= 0]] = True
        self._leads = np.broadcast_to(leads, self.batch_shape).reshape(n).copy()
        self._box_work = np.empty((n, 4))
        # the check needs the camera's frames and a follower that leads another
        self._check_following = self.options.observe == "camera" and bool((self._lead >= 0).any())
        self._chunks = chunk_count(n)
        # a miss of the exact condition below ftol (the linearisation's curvature error) is
        # accepted; were it accepted every step, h would settle ftol / (cbf_rate dt) below the
        # margin, so ftol keeps that at half the margin
        opt, dt = self.options, self.model.dt
        ftol = 0.5 * opt.margin * min(1.0, opt.cbf_rate * dt) + QP_TOL
        missed = float(contract.missed_frames)
        self._params = filter_params(opt, contract, self.model.intr.params, dt, self._box, ftol,
                                     missed)  # fmt: skip
        self._params_truth = filter_params(opt, contract, self.intr_true.params, dt, self._box,
                                           ftol, math.inf)  # fmt: skip
        self._flags = filter_flags(opt, self.k, opt.observe == "camera")
        self._no_extra = (np.zeros((n, 0, 2)), np.zeros((n, 0)), np.zeros((n, 0), np.bool_),
                          np.zeros((n, 0), np.bool_))  # fmt: skip
        self._bad = np.empty(n, np.bool_)  # the followers with unusable input (``_checked``)
        # the decoded frame and the tracker's output blocks, reused between calls (the result's
        # block is fresh every call)
        self._frame = (np.empty((n, 2, 2)), np.empty((n, 2), np.bool_), np.empty((n, 2)),
                       np.empty((n, 2)))  # fmt: skip
        self._track = LeaderTracker.outputs(n)
        self._untracked(np.ones(n, bool))
        self._no_cov = np.zeros((n, 2, 4, 4))  # observe = "ground_truth": no estimation error
        self._work = np.empty((n, W_WIDTH))  # the step's scratch (``WORK_SLOTS``)

    def _slot(self, at: int) -> np.ndarray:
        """The state block's two slots from ``at``, ``(n, 2)`` (a view)."""
        return self._state[:, at : at + 2]

    @property
    def _sighting(self) -> np.ndarray:
        """Each slot's pending detection ``(x, y, omega)`` (NaN x: none), ``(n, 2, 3)`` (a view)."""
        return self._state[:, S_SIGHTING : S_SIGHTING + 6].reshape(self._n, 2, 3)

    @property
    def input_box(self) -> np.ndarray:
        """Each follower's QP box of the last step (of this step, read from inside the filter's
        call by a callable ``extra``; the actuator box before the first step), ``(*batch_shape,
        4)`` = ``(v_lo, omega_lo, v_hi, omega_hi)``: the actuator bounds, within the rate box
        around its last input for a follower that leads another
        (``filter_kernels.rate_box_point``). Hard, as the actuator bounds: a relaxed QP softens
        the leaders' rows first, then the extra rows, never it."""
        return self._box_work.reshape(self.batch_shape + (4,)).copy()

    #: ``contract_state``'s keys and their slots in the state block
    _CONTRACT_STATE = {"_bearing": S_BEARING, "_bearing_known": S_BEARING_KNOWN,
                       "_prev_age": S_PREV_AGE, "_vel_age": S_VEL_AGE, "_prev_u": S_PREV_U,
                       "_break_age": S_BREAK_AGE}  # fmt: skip

    def contract_state(self) -> dict[str, np.ndarray]:
        """A copy of what the filter keeps between steps besides its tracker: the leaders' last
        bearings (recovery), the ages and last input (unseen displacement, innovations), the
        frames since each following leader broke its bound."""
        # pending bearings worked out first (the same bits as later), so the bearings are all
        # a snapshot needs of them
        settle_bearings(self._state, self.model.dt)
        out = {k: self._slot(at).copy() for k, at in self._CONTRACT_STATE.items()}
        out["_bearing_known"] = out["_bearing_known"] != 0.0
        return out

    def set_contract_state(self, state: dict[str, np.ndarray]) -> None:
        for k, at in self._CONTRACT_STATE.items():
            if k == "_break_age" and k not in state:  # a snapshot from before the check
                self._slot(at)[:] = np.inf
                continue
            self._slot(at)[:] = np.asarray(state[k], np.float64).reshape(self._n, 2)
        self._sighting[:] = np.nan  # the snapshot's bearings are worked out

    def _untracked(self, m: np.ndarray) -> None:
        """``track_estimates`` of the followers ``m`` (flat) says nothing is tracked (a fresh
        filter or a reset, before its first frame), and their ``input_box`` is the actuator
        box (the rate box needs a last input)."""
        est, P, flags = self._track
        est[m], P[m], flags[m] = 0.0, 0.0, False
        est[m, :, TE_AGE] = np.inf
        self._box_work[m] = self._box  # and ``input_box`` the actuator box until then

    def reset(self, mask: np.ndarray | None = None) -> None:
        self.tracker.reset(mask)
        if mask is None:
            m = np.ones(self._n, bool)
        else:
            m = np.asarray(mask, bool)
            m = np.broadcast_to(m.reshape(m.shape + (1,) * (len(self.batch_shape) - m.ndim)),
                                self.batch_shape).reshape(self._n)  # fmt: skip
        self._untracked(m)
        st = self._state
        for at, value in ((S_BEARING, 0.0), (S_BEARING_KNOWN, 0.0), (S_PREV_AGE, np.inf),
                          (S_VEL_AGE, np.inf), (S_PREV_U, 0.0), (S_BREAK_AGE, np.inf)):
            st[m, at : at + 2] = value
        st[m, S_SIGHTING : S_SIGHTING + 6] = np.nan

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
        ``LOST``), the innovations and whether the step left the contract (``assumption_violated``:
        an innovation beyond it, or a following leader beyond its acceleration bound).
        Each call advances the leader tracks by one frame, so call it once per env
        step, in order, and ``reset`` where the env resets. ``truth`` and ``visible`` are for
        ``observe = "ground_truth"`` only (see the class docstring). Both shield wrappers
        (``visform.safety.shield``) drive the filter through this call alone. Arrays of another
        shape or a non-numeric dtype are a ``ValueError``; a follower with a non-finite action
        or an observation outside the observation space gets status ``INVALID`` and the braking
        input (see the module docstring), the others are unaffected.

        ``extra = (A, b, active)``, shapes ``(*batch_shape, K, 2)``, ``(*batch_shape, K)``,
        ``(*batch_shape, K)`` bool with ``K <= MAX_EXTRA_ROWS``, adds to each follower's QP the
        linear rows ``A[..., k, :] . u >= b[..., k]`` on its input ``u = (v, omega)`` where
        ``active``: fixed over the linearisations, softened with the CBF rows when the QP is
        infeasible (status RELAXED), and met by the returned input whenever the status is
        OPTIMAL, COASTING or LOST (the discrete condition's safeguard stays within them). None:
        no extra rows, at no cost. Extra rows do not appear in the result's ``slack``. A fourth
        array ``yields`` (bool, as ``active``) marks rows below the leaders' in the softening
        order: when the QP is infeasible they give way first, strictly (each kept as far as the
        rows above it allow, ``qp_kernel.qp_point_yielding``), and a step on which only they
        gave way is OPTIMAL (exact solver; the qpsolvers backends weigh every row alike).
        ``extra`` may also be a callable returning those arrays (or None), called once after
        this frame has entered the leader tracks and the step's QP boxes are set: rows that read the
        shield's own estimates (``track_estimates``, ``input_box``) instead of a copy of them.
        """
        proposed = action
        obs, action, bad = self._checked(obs, action, truth, visible)
        self._advance(obs)  # the frame into the tracks, and the step's QP boxes
        extra = self._extra_rows(extra() if callable(extra) else extra)
        res, out = self._filter(obs, action, truth, visible, extra)
        if bad is not None:
            self._brake(res, bad, proposed)
        if self._check_following:
            o, ob = out.view(np.float64), out.view(np.bool_)
            following_leaders_many(
                o[:, O_U_SAFE : O_U_SAFE + 2], self._frame[3], self._lead, self.batch_shape[-1],
                self._slot(S_ACCEL), self.model.dt, float(self.contract.delay_frames),
                self._slot(S_VEL_AGE), ob[:, O_ROWS : O_ROWS + 2], ob[:, O_VVALID : O_VVALID + 2],
                self._slot(S_BREAK_AGE), ob[:, O_VIOLATED],
            )  # fmt: skip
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
        bad = self._bad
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
        """The caller's extra rows as flat contiguous arrays ``(n, K, 2), (n, K), (n, K),
        (n, K)`` (the last: ``yields``, all False unless given), or None; a ``ValueError`` for
        anything else."""
        if extra is None:
            return None
        if not isinstance(extra, (tuple, list)) or len(extra) not in (3, 4):
            raise ValueError("filter: extra must be (A, b, active), (A, b, active, yields) or None")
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
        yields = np.zeros(active.shape, np.bool_) if len(extra) == 3 else np.asarray(extra[3])
        if yields.shape != bs + (K,) or yields.dtype != np.bool_:
            raise ValueError(f"filter: extra yields must be bool of shape {bs + (K,)}, got "
                             f"{yields.dtype} {yields.shape}")  # fmt: skip
        bad = active & ~(np.isfinite(np.asarray(A, float)).all(axis=-1)
                         & np.isfinite(np.asarray(b, float)))  # fmt: skip
        if bad.any():  # a non-finite row would be dropped silently by the QP
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"filter: extra row {where} (batch index + row) is active but not "
                             "finite (A or b is nan/inf); give finite rows or mark it inactive")
        return (_c(A, np.float64).reshape(n, K, 2), _c(b, np.float64).reshape(n, K),
                _c(active, np.bool_).reshape(n, K), _c(yields, np.bool_).reshape(n, K))  # fmt: skip

    def _brake(self, res: FilterResult, bad: np.ndarray, proposed) -> None:
        """The documented answer to unusable input, for the followers ``bad`` (``proposed``:
        the actions as given, reported as ``u_nominal``). The braking input is ``(0, 0)``
        clipped to the follower's QP box of the step: a follower that leads another brakes
        within its rate box, so its followers' contract holds through it."""
        box = self._box_work[bad]
        brake = np.clip(0.0, box[:, :2], box[:, 2:])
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

    def _advance(self, obs: np.ndarray) -> None:
        """The step's first half, before any extra row is asked for: the checked frame decoded
        and folded into the leader tracks (``track_estimates``), and each follower's QP box set
        (``input_box``; the box's entries are the same in ``_params`` and ``_params_truth``)."""
        pixel, seen, desired, u_last = self._frame  # buffers reused between calls
        decode_flat(obs.reshape(self._n, OBS_DIM), self.model, pixel, seen, desired, u_last)
        self.tracker.update_flat(pixel, seen, desired > 0, u_last, self._track)
        rate_box_many(u_last, self._leads, self._params, self.follower_leader_accel,
                      self._box_work)  # fmt: skip

    def track_estimates(self) -> Track:
        """The leader tracks' estimates after the newest frame (``LeaderTracker.update``'s
        ``Track``, batch shape ``batch_shape``): what the filter's rows read this step, for a
        barrier that needs the leaders' estimates (``visform.safety.collision`` with range
        sensing) without a second tracker. Views of the filter's buffers, valid until its next
        call; before the first call after ``reset`` nothing is tracked."""
        return track_of(self._track, self.batch_shape)

    def _filter(self, obs, action, truth, visible, extra) -> tuple[FilterResult, np.ndarray]:
        """The filter on checked input: ``(result, out)``, ``out`` the step's output block
        (``filter_kernels.OUT_BYTES`` per follower) whose views the result's fields are."""
        opt, n = self.options, self._n
        _, _, desired, u_last = self._frame  # decoded by ``_advance``
        slot_mask = desired > 0
        est, P, tfl = self._track
        if opt.observe == "ground_truth":
            if truth is None or visible is None:
                raise ValueError("observe='ground_truth' needs the true state: pass truth, visible")
            # the true state in place of the estimates (the tracker's own blocks stay its)
            est, tfl, P = est.copy(), tfl.copy(), self._no_cov
            est[:, :, TE_RX : TE_RX + 2] = np.asarray(truth[0], np.float64).reshape(n, 2, 2)
            est[:, :, TE_VX : TE_VX + 2] = np.asarray(truth[1], np.float64).reshape(n, 2, 2)
            tfl[:, :, TF_TRACKED] = np.asarray(visible, bool).reshape(n, 2) & slot_mask
            tfl[:, :, TF_VVALID] = tfl[:, :, TF_TRACKED]
            prm = self._params_truth
        else:
            prm = self._params
        # with recovery, a follower with a lost leader gets the recovery proposal, and then
        # every follower's proposal is clipped to the box and its correction measured with hypot
        # from the policy's proposal (as the filter always did); a row while the contract
        # covers the gap since the last detection (``filter_kernels._rows_in``)
        flags = self._flags
        flags[F_RECOVERING] = bool(opt.recovery) and any_lost(est, tfl, slot_mask, prm)
        action = _c(action, np.float64).reshape(n, 2)
        work, state = self._work, self._state
        out = np.empty((n, OUT_BYTES), np.uint8)  # the step's results, fresh every call
        ex_A, ex_b, ex_act, ex_yield = self._no_extra if extra is None else extra
        box = self._box_work  # each follower's QP box (rate box where it leads another)
        if opt.solver == "exact":
            self._exact(est, tfl, P, slot_mask, u_last, action, (ex_A, ex_b, ex_act, ex_yield),
                        prm, out)  # fmt: skip
        else:
            pre_many(prm, flags, est, tfl, slot_mask, action, state, work, out)
            setup_many(est, tfl, u_last, prm, flags, work, out)
            g, st = self._general_qp(P, prm, flags, box, ex_A, ex_b, ex_act, out)
            safeguard_finish_many(work, P, out, g, st, prm, flags)
            post_many(prm, flags, est, tfl, slot_mask, u_last, state, work, out)
        return result_of_block(out, self.batch_shape), out

    def _exact(self, est, tfl, P, slot_mask, u_last, action, extra, prm, out) -> None:
        """The exact filter kernel on the step's blocks (``_filter``; ``compile_filter`` calls
        it with the same types, so that its compiled code is this call's)."""
        if _AHEAD_PENDING:  # a cold cache: the kernel may be compiling in a second process
            _AHEAD_PENDING.clear()
            await_ahead("filter")
        ex_A, ex_b, ex_act, ex_yield = extra
        args = (est, tfl, P, slot_mask, u_last, action, self._box_work, ex_A, ex_b, ex_act,
                ex_yield, prm, self._flags, self._state, self._work, out)  # fmt: skip
        filter_kernel(ex_b.shape[1])(*args, self._chunks)

    def compile_exact(self) -> None:
        """Run the exact filter kernel once on this filter's own blocks, all zero (no leader
        wanted, nothing tracked), with the types of ``filter``'s call, so that its compiled
        code (on the disk cache) is what a real step calls; this filter's state is reset
        after. ``compile_filter`` is this on a one-follower filter."""
        n = self._n
        est, P, tfl = self._track
        est[:], P[:], tfl[:] = 0.0, 0.0, False
        desired, u_last = self._frame[2], self._frame[3]
        desired[:], u_last[:] = 0.0, 0.0
        action = _c(np.zeros((n, 2)), np.float64)
        self._exact(est, tfl, P, desired > 0, u_last, action, self._no_extra, self._params,
                    np.zeros((n, OUT_BYTES), np.uint8))  # fmt: skip
        self.reset()

    def _general_qp(self, P, prm, flags, box, ex_A, ex_b, ex_act, out):
        """The linearisation loop of ``_filter_kernel`` with a qpsolvers backend (slow; for
        cross-checks): the same steps, the QP solved in Python."""
        opt, n, work = self.options, self._n, self._work
        o, ob = out.view(np.float64), out.view(np.bool_)
        u, slack = o[:, O_U_SAFE : O_U_SAFE + 2], o[:, O_SLACK : O_SLACK + 2]
        act = ob[:, O_ROWS : O_ROWS + 2]
        A, rhs = work[:, W_A : W_A + 4].reshape(n, 2, 2), work[:, W_RHS : W_RHS + 2]
        r, wv = work[:, W_R : W_R + 4].reshape(n, 2, 2), work[:, W_WV : W_WV + 4].reshape(n, 2, 2)
        u_nom, hp = work[:, W_U_NOM : W_U_NOM + 2], work[:, W_HP : W_HP + 2]
        slack[:] = 0.0
        g, st = np.full(n, -np.inf), np.zeros(n, np.int8)
        ftol = prm[P_FTOL]

        def solve(idx):
            # the extra rows unscaled: Clarabel fails on the slack QP with their priority's
            # weights (EXTRA_ROW_SCALE; module docstring), so its relaxed inputs weigh all alike
            rows = np.concatenate([A[idx], ex_A[idx]], axis=1)
            bs = np.concatenate([rhs[idx], ex_b[idx]], axis=1)
            mask = np.concatenate([act[idx], ex_act[idx]], axis=1)
            res = solve_cbf_qp(u_nom[idx], rows, bs, box[idx, :2], box[idx, 2:], row_mask=mask,
                               solver=opt.solver, slack_weight=opt.slack_weight)  # fmt: skip
            return res.u, res.status, res.slack[:, :2]

        if not flags[F_DISCRETE]:
            idx = np.arange(n)
            cam = (prm[P_A_M], prm[P_A_N], prm[P_FEATURE_HEIGHT], prm[P_A], prm[P_B])
            for i in idx:
                for s in range(2):
                    A[i, s, 0], A[i, s, 1], rhs[i, s], _ = continuous_row_point(
                        r[i, s, 0], r[i, s, 1], wv[i, s, 0], wv[i, s, 1], *cam, self.k,
                        opt.cbf_rate, opt.margin)  # fmt: skip
            u[:], st[:], slack[:] = solve(idx)
            hp[:] = 0.0
            return g, st
        # the nominal itself meets the exact condition: it is the optimum (as in the kernel)
        nominal = np.clip(u_nom, box[:, :2], box[:, 2:])
        condition_many(work, P, out, nominal, prm, flags, ex_A, ex_b, ex_act, g)
        idle = g >= 0.0
        u[idle] = nominal[idle]
        todo = np.flatnonzero(~idle)
        for it in range(opt.iterations + 1):
            linearise_many(todo, work, P, out, prm, flags, ex_A, ex_b, ex_act, g)
            if it > 0:
                todo = todo[(g[todo] < -ftol) & (st[todo] == 0)]
            if it == opt.iterations or todo.size == 0:
                break
            new_u, st[todo], slack[todo] = solve(todo)
            moved = np.any(new_u != u[todo], axis=-1)
            u[todo] = new_u
            todo = todo[moved]
        return g, st


#: ``compile_ahead``'s code for the filter: the serial kernel for two-row QPs (what a single
#: env's or a small batch's first shielded step calls), compiled in a second process
COMPILE_FILTER = "from visform.safety.filter import compile_filter; compile_filter()"
#: whether a ``compile_filter_ahead`` process may still run (one list for all filters)
_AHEAD_PENDING: list[bool] = []


def compile_filter() -> None:
    """Compile (or load from the disk cache) the exact filter's serial kernel for two-row QPs
    with the types of a real step (``SafetyFilter.compile_exact`` on one follower of
    paper_single). Nothing else compiles first (the tracker and the env's kernels are not
    called), so a second process running it (``compile_filter_ahead``) spends its time on the
    filter alone."""
    from visform_env.scenario import load_scenario

    SafetyFilter(load_scenario("paper_single"), (1, 1)).compile_exact()


def compile_filter_ahead() -> bool:
    """On a cold cache, start compiling the exact filter in a second process
    (``jit.compile_ahead``): a first command that compiles other kernels first (the env's, the
    tracker's) finds the filter, 13 of its 21 s of compiling, done or under way on the other
    core. The first filter call waits for that process, then loads the kernel. Returns
    whether it started."""
    started = compile_ahead("filter", COMPILE_FILTER)
    if started:
        _AHEAD_PENDING.append(True)
    return started


#: Each ``FilterResult`` field as a slot of the output block: ``(dtype, offset, width)``, the
#: offset in units of the dtype (``filter_kernels.OUT64_SLOTS``, ``OUT32_SLOTS``, ``OUT8_SLOTS``);
#: width 1 is a per-follower field, 2 one per leader slot (or per input component)
RESULT_SLOTS = {
    "action": (np.float32, O_ACTION, 2), "u_nominal": (np.float64, O_U_NOMINAL, 2),
    "u_safe": (np.float64, O_U_SAFE, 2), "delta": (np.float64, O_DELTA, 1),
    "status": (np.int8, O_STATUS, 1), "slack": (np.float64, O_SLACK, 2),
    "rows": (np.bool_, O_ROWS, 2), "barrier_est": (np.float64, O_H_EST, 2),
    "barrier_pred": (np.float64, O_H_PRED, 2), "velocity_valid": (np.bool_, O_VVALID, 2),
    "coasting": (np.bool_, O_COASTING, 2), "lost": (np.bool_, O_LOST, 2),
    "innovation": (np.float64, O_INNOV, 2), "assumption_violated": (np.bool_, O_VIOLATED, 1),
    "active": (np.bool_, O_ACTIVE, 1), "action_nominal": (np.float32, O_ACTION_NOMINAL, 2),
}  # fmt: skip


#: The output block's record: each ``RESULT_SLOTS`` field at its byte offset, so that a field
#: is one numpy indexing (``_result``), not a typed view, a slice and a reshape
_OUT_RECORD = np.dtype({
    "names": list(RESULT_SLOTS),
    "formats": [dt if width == 1 else (dt, (width,)) for dt, _, width in RESULT_SLOTS.values()],
    "offsets": [at * np.dtype(dt).itemsize for dt, at, _ in RESULT_SLOTS.values()],
    "itemsize": OUT_BYTES,
})  # fmt: skip


def result_of_block(out: np.ndarray, shape: tuple[int, ...]) -> FilterResult:
    """The ``FilterResult`` whose fields are views of the output block ``out`` (``(n,
    OUT_BYTES)`` bytes; ``RESULT_SLOTS``) with the batch ``shape``: the block as records
    (``_OUT_RECORD``), each field a record field (16 views in a third of the time of typed
    views sliced and reshaped: the single env's step builds them every call)."""
    rec = out.view(_OUT_RECORD).reshape(shape)
    res = object.__new__(FilterResult)  # as ``filter_result``, without the keyword dict
    fields = res.__dict__
    for name in _RESULT_NAMES:
        fields[name] = rec[name]
    return res


_RESULT_NAMES = tuple(RESULT_SLOTS)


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
    if arr.dtype in (np.float32, np.float64):  # float32 stays (a copy costs)
        return arr
    return arr.astype(np.float64)  # ints, bools, float16 (the kernels take float32/64 only)


