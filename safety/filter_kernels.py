"""The safety filter's compiled kernels: one follower's step of
``visform.safety.filter.SafetyFilter`` (the contract's bookkeeping, the discrete condition's
sequential QP with its safeguard, the outputs) as scalar functions over the batch arrays, fused into
one parallel kernel for the exact QP, and run as batch kernels around a Python QP call for the
qpsolvers backends.

Over 400 lines because it is one job: the steps of one follower's filter, which the fused
kernel inlines into a single pass (split apart they would be a module per step of one loop).
The maths is in ``visform.safety.barrier`` and ``visform.safety.qp_kernel``; the derivations of the
tightening and the contract are in ``visform.safety.filter``'s docstring.
"""

from __future__ import annotations

import math

import numpy as np

from visform.safety.barrier import (
    BARRIER_FLOOR,
    barrier_point,
    continuous_row_point,
    discrete_condition_terms,
    discrete_row_terms,
    discrete_target_point,
    displacement_drop,
)
from visform.safety.estimation import (
    TE_AGE,
    TE_IX,
    TE_IY,
    TE_RX,
    TE_RY,
    TE_VX,
    TE_VY,
    TF_MEASURED,
    TF_TRACKED,
    TF_VVALID,
)
from visform.safety.qp import QPStatus
from visform.safety.qp_kernel import qp_point_yielding, qp_point_yielding_few, workspace
from visform_env.camera import CameraParams, pixel_jacobian_point, project_point
from visform_env.config import ShieldConfig
from visform_env.dynamics import action_to_input_point, input_to_action_point, step_terms
from visform_env.jit import ChunkedKernel, borrowed, chunked, njit, prange, variant

#: A correction (physical input units) above which the shield counts as having acted.
ACTED = 1e-9


# IntEnum members cost microseconds in an array compare
OPTIMAL, COASTING, LOST = int(QPStatus.OPTIMAL), int(QPStatus.COASTING), int(QPStatus.LOST)

#: The most extra rows a follower's QP takes (``SafetyFilter.filter``'s ``extra``): the relaxed
#: QP enumerates the subsets of its rows.
MAX_EXTRA_ROWS = 8
#: Extra rows (issue 17's collision rows) take priority over the leaders' view-keeping rows
#: when the QP is infeasible: each enters the QP scaled by this factor, which leaves its
#: half-plane (and so the hard QP) unchanged but weighs its squared slack ``EXTRA_ROW_SCALE^2
#: = 1e6`` times a leader row's in the relaxed QP, so the relaxed input gives up view-keeping
#: before it lets robots collide (a soft lexicographic priority: collisions first). Extra rows
#: marked ``yields`` are scaled alike but stand below the leaders' rows, strictly
#: (``qp_kernel.qp_point_yielding``).
EXTRA_ROW_SCALE = 1e3
#: Distance by which the QP loosens rows whose polygon is empty before softening them.
QP_TOL = 1e-9
#: Standard deviations of the pixel noise an innovation may reach within the contract.
INNOVATION_SIGMAS = 4.0
#: Factor on the unseen displacement in the innovation allowance: it maps ``e`` to pixels
#: through the pixel Jacobian, to first order, and this covers the projection's curvature over
#: it (a detector of broken assumptions: too small a factor flags steps the contract covers).
#: The shield's tightening needs no such factor (``barrier.disc_gradient_bound``).
INNOVATION_CURVATURE = 1.5
#: Innovation (px) always allowed: the float32 observation's rounding and the linearisation.
INNOVATION_FLOOR = 0.05
#: Recovery turn rate per radian of bearing (1/s), before the ``recovery_turn_rate`` clip.
RECOVERY_GAIN = 2.0
#: Reverse speed (m/s) of a recovery while the follower's other leader is still in view: backing
#: up turns every bearing towards the optical axis (a point at ``(x, y)`` in ``F_i`` goes to
#: ``(x + d, y)``), so a lost leader beside or behind it comes into view while the other stays
#: (issue 23: on ``dense10`` a follower sitting between its two leaders, 185 deg apart, had
#: the turn towards the lost one held back by the other's row for thousands of steps).
RECOVERY_BACK_SPEED = 0.3



# ----------------------------------------------------------------------------- blocks
# The filter's data in a few arrays with named slots (module constants, which numba compiles in
# as literals): two scalar bundles (float64 ``prm[P_*]``, int64 ``flags[F_*]``) and, per
# follower, one row of each block: ``state`` (float64, what the filter keeps between steps),
# ``work`` (float64, the step's scratch), ``out`` (the step's results, bytes viewed as float64,
# float32, int8 and bool slots: ``FilterResult``'s fields are views of it). The tracker's output
# blocks (``visform.safety.estimation.TRACK_OUT``, ``TRACK_FLAGS``) come in as they are. One
# array per role instead of 52 positional ones: numba type-checks each argument per call, and
# a new per-follower quantity is a slot, not a signature change in six kernels (arrays, not
# tuples: numba's parallel loops took tuples of arrays slower).


def _slots(prefix: str, names) -> dict[str, int]:
    """Offsets of the named slots ``(name, width)`` laid end to end, as ``PREFIX_NAME``; plus
    ``PREFIX_WIDTH``, the total."""
    out, at = {}, 0
    for name, width in names:
        out[f"{prefix}_{name.upper()}"] = at
        at += width
    out[f"{prefix}_WIDTH"] = at
    return out


#: The float64 scalars (``filter_params``): a slot per parameter, each named as its TOML field
#: (``[shield]``, ``[barrier]``, the camera's intrinsics ``CameraParams``) or, for the box,
#: ``lb``/``ub``'s components; ``missed_frames`` is inf with ``observe = "ground_truth"`` (its
#: rows are the true visibility's).
PARAM_NAMES = ("lbx", "lby", "ubx", "uby", *CameraParams._fields, "dt", "cbf_rate", "margin",
               "robust", "slack_weight", "tol", "ftol", "recovery_turn_rate", "delay_frames",
               "focal_error", "pixel_variance", "missed_frames")  # fmt: skip
(P_LBX, P_LBY, P_UBX, P_UBY, P_A_M, P_A_N, P_FEATURE_HEIGHT, P_A, P_B, P_DT, P_CBF_RATE,
 P_MARGIN, P_ROBUST, P_SLACK_WEIGHT, P_TOL, P_FTOL, P_RECOVERY_TURN_RATE, P_DELAY_FRAMES,
 P_FOCAL_ERROR, P_PIXEL_VARIANCE, P_MISSED_FRAMES) = range(len(PARAM_NAMES))  # fmt: skip
#: The integer scalars, typed (``filter_flags``): the barrier exponent ``k`` (its one owner
#: in the kernels: ``[barrier] k`` as an int, never through a float), the discrete condition
#: or not, the linearisations, whether rows come from the camera, whether a lost leader's
#: recovery runs this step (set per call).
FLAG_NAMES = ("k", "discrete", "iterations", "observe_camera", "recovering")
F_K, F_DISCRETE, F_ITERATIONS, F_OBSERVE_CAMERA, F_RECOVERING = range(len(FLAG_NAMES))

#: What the filter keeps per follower between steps (float64; two slots: one per leader slot):
#: the velocity estimate's age and the previous frame's detection age (frames), the last input,
#: each leader's last estimated bearing (rad) and whether there is one (1.0/0.0), a detection's
#: ``(x, y, omega)`` until its bearing is worked out (``_bearing_of``; NaN: none pending), the
#: contract's bound on each leader's acceleration and speed (constants), the frames since a
#: following leader last broke its bound (``following_leaders_many``).
STATE_SLOTS = (("vel_age", 2), ("prev_age", 2), ("prev_u", 2), ("bearing", 2),
               ("bearing_known", 2), ("sighting", 6), ("accel", 2), ("speed", 2),
               ("break_age", 2))  # fmt: skip
#: The step's scratch per follower (float64): the bound V (m) on each leader's unseen
#: displacement, the velocity estimate's age at the previous frame, the QP's proposal
#: (recovery applied), the sanitised leader positions and velocities, the discrete
#: condition's bounds, its linearised rows ``A u >= rhs``, the predicted barriers, the best
#: point linearised at ``(g, ux, uy)`` (the safeguard's anchor), the bound on each leader's
#: unseen displacement now, at the step's start (``v_now``: one frame fewer than ``v``).
WORK_SLOTS = (("v", 2), ("w_innov", 2), ("u_nom", 2), ("r", 4), ("wv", 4), ("target", 2),
              ("a", 4), ("rhs", 2), ("hp", 2), ("best", 3), ("v_now", 2))  # fmt: skip
#: The step's results per follower, in ``out``'s bytes: float64 slots (index into
#: ``out.view(float64)``), then float32 (into ``out.view(float32)``), then the status (int8) and
#: the flags (bool), both indexed into the bytes. ``FilterResult``'s fields are their views.
OUT64_SLOTS = (("u_safe", 2), ("u_nominal", 2), ("delta", 1), ("slack", 2), ("h_est", 2),
               ("h_pred", 2), ("innov", 2))  # fmt: skip
OUT32_SLOTS = (("action", 2), ("action_nominal", 2))
OUT8_SLOTS = (("status", 1), ("rows", 2), ("vvalid", 2), ("coasting", 2), ("lost", 2),
              ("violated", 1), ("active", 1))  # fmt: skip

# the slots' offsets, written out (for the readers and the linters) and checked against the
# layouts above at import (``_check_layout``)
(S_VEL_AGE, S_PREV_AGE, S_PREV_U, S_BEARING, S_BEARING_KNOWN, S_SIGHTING, S_ACCEL, S_SPEED,
 S_BREAK_AGE, S_WIDTH) = (0, 2, 4, 6, 8, 10, 16, 18, 20, 22)  # fmt: skip
(W_V, W_W_INNOV, W_U_NOM, W_R, W_WV, W_TARGET, W_A, W_RHS, W_HP, W_BEST, W_V_NOW,
 W_WIDTH) = (0, 2, 4, 6, 10, 14, 16, 20, 22, 24, 27, 29)  # fmt: skip
(O_U_SAFE, O_U_NOMINAL, O_DELTA, O_SLACK, O_H_EST, O_H_PRED, O_INNOV, O_ACTION, O_ACTION_NOMINAL,
 O_STATUS, O_ROWS, O_VVALID, O_COASTING, O_LOST, O_VIOLATED, O_ACTIVE) = (0, 2, 4, 5, 7, 9, 11, 26,
 28, 120, 121, 123, 125, 127, 129, 130)  # fmt: skip
#: Bytes per follower in the output block (a multiple of 8: every row's float64 slots align).
OUT_BYTES = 136


def _check_layout() -> None:
    """The written-out offsets are the layouts' (a slot added to a layout and not here fails at
    import, not as a silent overlap)."""
    o64, o32, o8 = _slots("O", OUT64_SLOTS), _slots("O", OUT32_SLOTS), _slots("O", OUT8_SLOTS)
    n64, n32, n8 = o64.pop("O_WIDTH"), o32.pop("O_WIDTH"), o8.pop("O_WIDTH")
    want = {**_slots("S", STATE_SLOTS), **_slots("W", WORK_SLOTS), **o64,
            **{k: v + 2 * n64 for k, v in o32.items()},  # float32: after the float64 slots
            **{k: v + 8 * n64 + 4 * n32 for k, v in o8.items()}}  # bytes: after both  # fmt: skip
    got = {k: globals()[k] for k in want}
    if got != want or OUT_BYTES != -(-(8 * n64 + 4 * n32 + n8) // 8) * 8:
        raise AssertionError(f"filter_kernels: slot offsets {got} differ from the layouts {want}")


_check_layout()


def filter_params(opt: ShieldConfig, contract, cam: CameraParams, dt: float, box, ftol: float,
                  missed_frames: float) -> np.ndarray:  # fmt: skip
    """The kernels' float64 bundle (``PARAM_NAMES``) for the shield options ``opt`` and the
    resolved ``[contract]`` (``pixel_variance``: the pixel noise's, rounding included)."""
    var = contract.pixel_variance  # its one owner: the tracker reads the same
    values = dict(zip(("lbx", "lby", "ubx", "uby"), box, strict=True), **cam._asdict(), dt=dt,
                  cbf_rate=opt.cbf_rate, margin=opt.margin, robust=opt.robust,
                  slack_weight=opt.slack_weight, tol=QP_TOL, ftol=ftol,
                  recovery_turn_rate=opt.recovery_turn_rate, delay_frames=contract.delay_frames,
                  focal_error=contract.focal_error, pixel_variance=var,
                  missed_frames=missed_frames)  # fmt: skip
    return np.array([values[name] for name in PARAM_NAMES], np.float64)


def filter_flags(opt: ShieldConfig, k: int, observe_camera: bool) -> np.ndarray:
    """The kernels' int64 bundle (``FLAG_NAMES``); ``recovering`` starts False."""
    if isinstance(k, bool) or int(k) != k:
        raise ValueError(f"barrier.k: expected an integer, got {k!r}")
    values = dict(k=int(k), discrete=opt.condition == "discrete", iterations=opt.iterations,
                  observe_camera=observe_camera, recovering=False)  # fmt: skip
    return np.array([values[name] for name in FLAG_NAMES], np.int64)


@njit(inline="always")
def _camera(prm, flags):
    """The barrier's camera and exponent: ``(a_m, a_n, feature_height, a, b, k)``."""
    return prm[P_A_M], prm[P_A_N], prm[P_FEATURE_HEIGHT], prm[P_A], prm[P_B], flags[F_K]


# ----------------------------------------------------------------------------- kernels
# One follower's filter in three steps, each a scalar function over the blocks at row ``i``
# (indexing, not views: views cost reference counting). The exact path fuses them with the
# compiled QP in one parallel kernel; the qpsolvers path runs the same steps as batch kernels
# around a Python QP call. Inputs: ``est``, ``tfl``, ``P`` (the tracker's output blocks, or the
# true state), ``slot_mask``, ``u_last`` (the decoded frame), ``action`` (the proposal), ``box``
# (each follower's QP box); ``ex_A, ex_b, ex_act`` are the caller's extra rows
# (``SafetyFilter.filter``), K = ``ex_b.shape[1]`` per follower (0: none).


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
def _rows_in(i, s, est, tfl, prm):
    """Whether slot ``s`` gives a row: tracked, and missed for at most ``missed_frames``."""
    return tfl[i, s, TF_TRACKED] and est[i, s, TE_AGE] <= prm[P_MISSED_FRAMES]


@njit
def any_lost(est, tfl, slot_mask, prm) -> bool:
    """Whether a follower has a leader it should track (``slot_mask``) that gives no row
    (``_rows_in``): the step's ``recovering`` flag, with ``shield.recovery``. One compiled pass
    instead of five numpy operations (a sixth of the single env's filter call). The arrays are
    borrowed (``jit.borrowed``): each inlined ``_rows_in`` would otherwise count references,
    22x slower than numpy at B = 4096."""
    est, tfl, slot_mask, prm = borrowed(est), borrowed(tfl), borrowed(slot_mask), borrowed(prm)
    for i in range(est.shape[0]):
        for s in range(2):
            if slot_mask[i, s] and not _rows_in(i, s, est, tfl, prm):
                return True
    return False


@njit(inline="always")
def _setup_one(i, est, tfl, u_last, prm, flags, work, out, o, o32):
    """Sanitise the estimates, evaluate h and the discrete targets; start at the last input."""
    a_m, a_n, hf, a, b, k = _camera(prm, flags)
    dt, cbf_rate, margin = prm[P_DT], prm[P_CBF_RATE], prm[P_MARGIN]
    for s in range(2):
        x, y = est[i, s, TE_RX], est[i, s, TE_RY]
        wx, wy = est[i, s, TE_VX], est[i, s, TE_VY]
        fin = math.isfinite(wx) and math.isfinite(wy)
        if not fin:  # a broken estimate: assume a still leader, and report it
            wx = wy = 0.0
        # a row needs a finite point in front of the camera
        ok = _rows_in(i, s, est, tfl, prm) and math.isfinite(x) and math.isfinite(y) and x > 0.0
        out[i, O_ROWS + s] = ok
        out[i, O_VVALID + s] = tfl[i, s, TF_VVALID] and fin and ok
        if not ok:  # a placeholder in front of the camera keeps the row maths finite
            x, y = 1.0, 0.0
        work[i, W_R + 2 * s], work[i, W_R + 2 * s + 1] = x, y
        work[i, W_WV + 2 * s], work[i, W_WV + 2 * s + 1] = wx, wy
        # h alone (``barrier_grad_point``'s first value, without the gradient nothing reads)
        m_px, n_px, front = project_point(x, y, a_m, a_n, hf)
        h = barrier_point(m_px, n_px, a, b, k) if front else BARRIER_FLOOR
        o[i, O_H_EST + s] = h
        # the discrete condition on the robust barrier, the least h over where the leader may
        # be: the prediction's tightening bounds h(r_k+1) from below, so the target starts from
        # the same bound on h(r_k) (``visform.safety.filter``, "The discrete condition on the
        # robust barrier"; from the estimate itself the condition asked every step to win back
        # the whole tightening, infeasible once it passed cbf_rate dt (h - margin)); never
        # below h = 0's target while the estimate is inside (margin cbf_rate dt > ftol: the
        # accepted linearisation miss still ends above 0), nor above the estimate's own
        h_rob = h - displacement_drop(h, x, y, work[i, W_V_NOW + s], a_m, a_n, hf, a, b, k)
        work[i, W_TARGET + s] = discrete_target_point(max(h_rob, min(h, 0.0)), cbf_rate, dt,
                                                      margin)  # fmt: skip
    o[i, O_U_SAFE] = min(max(u_last[i, 0], prm[P_LBX]), prm[P_UBX])
    o[i, O_U_SAFE + 1] = min(max(u_last[i, 1], prm[P_LBY]), prm[P_UBY])
    work[i, W_BEST], work[i, W_BEST + 1], work[i, W_BEST + 2] = (
        -math.inf, o[i, O_U_SAFE], o[i, O_U_SAFE + 1])  # fmt: skip


@njit(inline="always")
def linearise_one(i, work, P, out, o, o32, prm, flags, ex_A, ex_b, ex_act):
    """The discrete condition's rows linearised at ``u[i]``; returns the exact condition there
    (at its linearisation point a row is exact) and keeps in ``best`` the best point that meets
    the extra rows (the safeguard's anchor: its segment to a QP solution meets them too)."""
    a_m, a_n, hf, a, b, k = _camera(prm, flags)
    dt, robust = prm[P_DT], prm[P_ROBUST]
    ux, uy = o[i, O_U_SAFE], o[i, O_U_SAFE + 1]
    T = step_terms(ux, uy, dt)  # shared by both rows
    g = math.inf
    for s in range(2):
        j = W_A + 2 * s
        work[i, j], work[i, j + 1], work[i, W_RHS + s], work[i, W_HP + s] = discrete_row_terms(
            work[i, W_R + 2 * s], work[i, W_R + 2 * s + 1], work[i, W_WV + 2 * s],
            work[i, W_WV + 2 * s + 1], ux, uy, work[i, W_TARGET + s], a_m, a_n, hf, a, b, k, dt,
            P[i, s], work[i, W_V + s], robust, T,
        )  # fmt: skip
        if out[i, O_ROWS + s]:
            g = min(g, work[i, j] * ux + work[i, j + 1] * uy - work[i, W_RHS + s])
    if g > work[i, W_BEST] and _extra_ok(i, ex_A, ex_b, ex_act, ux, uy, prm[P_TOL]):
        work[i, W_BEST], work[i, W_BEST + 1], work[i, W_BEST + 2] = g, ux, uy
    return g


@njit
def condition_one(i, work, P, out, ux, uy, prm, flags):
    """The exact one-step condition at ``u`` (least over the rows; ``inf`` without any);
    writes the predicted barriers into ``work``'s ``hp``."""
    a_m, a_n, hf, a, b, k = _camera(prm, flags)
    dt, robust = prm[P_DT], prm[P_ROBUST]
    g = math.inf
    T = step_terms(ux, uy, dt)
    for s in range(2):
        gs, work[i, W_HP + s] = discrete_condition_terms(
            work[i, W_R + 2 * s], work[i, W_R + 2 * s + 1], work[i, W_WV + 2 * s],
            work[i, W_WV + 2 * s + 1], work[i, W_TARGET + s], a_m, a_n, hf, a, b, k, dt,
            P[i, s], work[i, W_V + s], robust, T,
        )  # fmt: skip
        if out[i, O_ROWS + s]:
            g = min(g, gs)
    return g


@njit
def safeguard_one(i, work, P, out, o, o32, g, st, prm, flags):
    """After the linearisations: if the solution misses the exact condition by more than
    ``ftol`` (the condition curves strongly near the image border and the linearisations did
    not converge onto it), back off along the segment towards the safest point linearised at,
    by bisection, to the nearest point where it holds; if no such point was seen keep the
    least violating one and report the step as relaxed. Returns the status. (Both ends of the
    segment meet the extra rows, so every point on it does: they are half-planes.)"""
    if not (g < -prm[P_FTOL] and st == 0):
        return st
    ux, uy = o[i, O_U_SAFE], o[i, O_U_SAFE + 1]
    bx, by = work[i, W_BEST + 1], work[i, W_BEST + 2]
    if work[i, W_BEST] >= 0.0:
        lo, hi = 0.0, 1.0  # fraction of the way from u to the anchor
        for _ in range(16):  # to 1.5e-5 of the segment
            mid = 0.5 * (lo + hi)
            vx, vy = ux + mid * (bx - ux), uy + mid * (by - uy)
            if condition_one(i, work, P, out, vx, vy, prm, flags) >= 0.0:
                hi = mid
            else:
                lo = mid
        ux, uy = ux + hi * (bx - ux), uy + hi * (by - uy)
    else:
        ux, uy, st = bx, by, 1
    o[i, O_U_SAFE], o[i, O_U_SAFE + 1] = ux, uy
    condition_one(i, work, P, out, ux, uy, prm, flags)
    a_m, a_n, hf, a, b, k = _camera(prm, flags)
    dt, robust = prm[P_DT], prm[P_ROBUST]
    T = step_terms(ux, uy, dt)
    for s in range(2):  # the reported slack: the exact condition's violation
        o[i, O_SLACK + s] = 0.0
        if st == 1 and out[i, O_ROWS + s]:
            o[i, O_SLACK + s] = max(0.0, -discrete_condition_terms(
                work[i, W_R + 2 * s], work[i, W_R + 2 * s + 1], work[i, W_WV + 2 * s],
                work[i, W_WV + 2 * s + 1], work[i, W_TARGET + s], a_m, a_n, hf, a, b, k, dt,
                P[i, s], work[i, W_V + s], robust, T)[0])  # fmt: skip
    return st


@njit(inline="always")
def _finish_one(i, work, out, o, o32, prm, st):
    """Outputs of one follower: status, correction, the normalised action, masked reports."""
    ux, uy = o[i, O_U_SAFE], o[i, O_U_SAFE + 1]
    out[i, O_STATUS] = st
    o[i, O_DELTA] = math.sqrt((ux - work[i, W_U_NOM]) ** 2 + (uy - work[i, W_U_NOM + 1]) ** 2)
    # the normalised action the env applies (the inverse of its rescaling)
    o32[i, O_ACTION] = min(max(input_to_action_point(ux, prm[P_LBX], prm[P_UBX]), -1.0), 1.0)
    o32[i, O_ACTION + 1] = min(max(input_to_action_point(uy, prm[P_LBY], prm[P_UBY]), -1.0),
                               1.0)  # fmt: skip
    for s in range(2):
        row = out[i, O_ROWS + s] != 0
        o[i, O_H_PRED + s] = work[i, W_HP + s] if row else 0.0
        if not row:
            o[i, O_SLACK + s] = 0.0
            o[i, O_H_EST + s] = 0.0


# The contract's bookkeeping around each follower's QP (module docstring, "The tightening" and
# "Outside the contract"): before it, the velocity estimates' ages, the bound V on each
# leader's unseen displacement and the recovery proposal; after it, the statuses, the
# innovations against what the contract allows, and the state the next step needs.


@njit(inline="always")
def unseen_displacement(j, w, known, a, speed, dt):
    """The bound (m) on how far a leader may end up from where the constant-velocity
    prediction puts it, ``j`` frames after its last detection, with a velocity estimate taken
    ``w`` frames before that detection (``(g - 1) / 2`` for the mean over a gap of ``g``
    frames): ``a dt^2 j (j + 1 + 2 w) / 2`` (``visform.safety.filter``,
    "The tightening derived from them"; exact, no factor: ``barrier.disc_gradient_bound``
    carries the barrier's curvature over it); a leader
    whose velocity is not known yet (``known`` False, predicted still) ``v_max dt j + a (j
    dt)^2 / 2``. A ``j`` or ``w`` that is not finite (no track) counts as 1 or 0."""
    j = j if math.isfinite(j) else 1.0
    w = max(w, 0.0) if math.isfinite(w) else 0.0
    if known:
        return 0.5 * a * dt**2 * j * (j + 1.0 + 2.0 * w)
    return speed * dt * j + 0.5 * a * (j * dt) ** 2


@njit(inline="always")
def _bearing_of(i, s, state, dt):
    """Slot ``s``'s last estimated bearing (rad, wrapped), turned with the follower since: a
    detection leaves the ``sighting`` slots = its ``(x, y)`` and the follower's turn rate over
    that step, and the bearing is worked out from it here, on the first step that needs it (a
    lost leader's recovery, a step without a row), with the arithmetic of every step in turn
    (``atan2(y, x) - omega dt``, wrapped): the same bits as updating it each step, without the
    two arctangents and a sine and cosine per leader on the steps that see it."""
    j = S_SIGHTING + 3 * s
    x = state[i, j]
    if x == x:  # pending (NaN: nothing new since the bearing was last worked out)
        b = math.atan2(state[i, j + 1], x) - state[i, j + 2] * dt
        state[i, S_BEARING + s] = math.atan2(math.sin(b), math.cos(b))
        state[i, j] = math.nan
    return state[i, S_BEARING + s]


@njit
def settle_bearings(state: np.ndarray, dt: float) -> None:
    """Work out every pending bearing (``_bearing_of``) of the state block, in place."""
    for i in range(state.shape[0]):
        for s in range(2):
            _bearing_of(i, s, state, dt)


@njit(inline="always")
def _pre_one(i, prm, flags, est, tfl, slot_mask, action, state, work, out, o, o32):
    """The proposed input (the action clipped and mapped, ``out``'s ``u_nominal``), ages, the
    unseen-displacement bound ``V`` (m) and the QP's proposal ``u_nom``."""
    dt = prm[P_DT]
    ux = o[i, O_U_NOMINAL] = action_to_input_point(action[i, 0], prm[P_LBX], prm[P_UBX])
    uy = o[i, O_U_NOMINAL + 1] = action_to_input_point(action[i, 1], prm[P_LBY], prm[P_UBY])
    for s in range(2):
        age = est[i, s, TE_AGE]
        old = state[i, S_VEL_AGE + s]
        prev = state[i, S_PREV_AGE + s]
        work[i, W_W_INNOV + s] = old - prev  # the previous frame's, for its innovation
        # every detection of a track refreshes the velocity: right after a detection the
        # two-frame difference (W = 0), after g - 1 = prev missed frames the mean over the gap,
        # as old as a two-frame difference (g - 1) / 2 frames old (``estimation.
        # gap_velocity_point``)
        if tfl[i, s, TF_MEASURED] and math.isfinite(prev):
            state[i, S_VEL_AGE + s] = 0.5 * prev
        else:
            state[i, S_VEL_AGE + s] = old + 1.0 if math.isfinite(age) else math.inf
        work[i, W_V + s] = work[i, W_V_NOW + s] = 0.0
        if flags[F_OBSERVE_CAMERA]:
            # at the step's end, 1 + D + age frames after the detection, and now, D + age
            # (where the current estimate may be wrong by: the discrete target's h, _setup_one)
            for at, j in ((W_V, 1.0), (W_V_NOW, 0.0)):
                work[i, at + s] = unseen_displacement(
                    j + prm[P_DELAY_FRAMES] + age, state[i, S_VEL_AGE + s] - age,
                    tfl[i, s, TF_VVALID], state[i, S_ACCEL + s], state[i, S_SPEED + s],
                    dt)  # fmt: skip
    if flags[F_RECOVERING]:
        ux = min(max(ux, prm[P_LBX]), prm[P_UBX])
        uy = min(max(uy, prm[P_LBY]), prm[P_UBY])
        for s in range(2):  # the first lost leader is the one looked for
            if slot_mask[i, s] and not _rows_in(i, s, est, tfl, prm):
                # stop translating (or back up), turn towards its last estimated bearing
                # (unknown: left)
                rate = prm[P_RECOVERY_TURN_RATE]
                known = state[i, S_BEARING_KNOWN + s] != 0.0
                b = _bearing_of(i, s, state, dt) if known else math.inf
                # (between its leaders: back up while the other one keeps its row)
                o = 1 - s
                back = slot_mask[i, o] and _rows_in(i, o, est, tfl, prm)
                ux = min(max(-RECOVERY_BACK_SPEED if back else 0.0, prm[P_LBX]), prm[P_UBX])
                uy = min(max(min(max(RECOVERY_GAIN * b, -rate), rate), prm[P_LBY]), prm[P_UBY])
                break
    work[i, W_U_NOM], work[i, W_U_NOM + 1] = ux, uy


@njit(inline="always")
def _innovation_allowance(i, s, prm, work, state, u_last, w, age):
    """The largest innovation (px) the contract allows a detection of slot ``s`` after a gap
    of ``g`` frames (the previous frame's age + 1; ``prm``: the camera mode's bundle, with the
    filter's own intrinsics): the
    leader's unpredictable displacement over the gap (``unseen_displacement``) through the
    pixel Jacobian, ``INNOVATION_SIGMAS`` standard deviations of the pixel noise (rounding
    included) carried through the two-frame prediction (``(1 + g)^2 + g^2 + 1`` variances),
    and the calibration error's share: a focal length off by ``eps`` misplaces the follower's
    own motion by up to ``eps (|dv| + sqrt(2) |r| |d omega|) dt`` per frame where its input
    changed by ``du``."""
    dt = prm[P_DT]
    x, y = work[i, W_R + 2 * s], work[i, W_R + 2 * s + 1]
    j00, j01, j10 = pixel_jacobian_point(x, y, prm[P_A_M], prm[P_A_N], prm[P_FEATURE_HEIGHT])
    jn = math.sqrt(j00 * j00 + j01 * j01 + j10 * j10 + 0.0)
    g = age + 1.0
    e = INNOVATION_CURVATURE * unseen_displacement(g, w, True, state[i, S_ACCEL + s],
                                                   state[i, S_SPEED + s], dt)  # fmt: skip
    g = g if math.isfinite(g) else 1.0
    du0 = abs(u_last[i, 0] - state[i, S_PREV_U])
    du1 = abs(u_last[i, 1] - state[i, S_PREV_U + 1])
    cal = prm[P_FOCAL_ERROR] * (du0 + math.sqrt(2.0) * math.hypot(x, y) * du1) * dt * g
    noise = INNOVATION_SIGMAS * math.sqrt(prm[P_PIXEL_VARIANCE] * ((1.0 + g) ** 2 + g**2 + 1.0))
    return jn * (e + cal) + noise + INNOVATION_FLOOR


@njit(inline="always")
def _post_one(i, prm, flags, est, tfl, slot_mask, u_last, state, work, out, o, o32):
    """Statuses, innovations and the contract check, where the shield acted, the proposal as
    an action; then what the next step needs: each leader's bearing (turned by the follower's
    own turn over this step; from a detection, pending: ``_bearing_of``), the ages, the input."""
    if flags[F_RECOVERING]:  # the correction is measured from the policy's proposal
        o[i, O_DELTA] = math.hypot(o[i, O_U_SAFE] - o[i, O_U_NOMINAL],
                                   o[i, O_U_SAFE + 1] - o[i, O_U_NOMINAL + 1])  # fmt: skip
    any_coasting = any_lost = bad = False
    for s in range(2):
        row = out[i, O_ROWS + s] != 0
        lost = slot_mask[i, s] and not row
        coasting = row and not tfl[i, s, TF_MEASURED]
        out[i, O_LOST + s], out[i, O_COASTING + s] = lost, coasting
        any_lost, any_coasting = any_lost or lost, any_coasting or coasting
        innov = o[i, O_INNOV + s] = math.hypot(est[i, s, TE_IX], est[i, s, TE_IY])
        # (no prediction, a NaN innovation, exceeds nothing: its allowance is not needed)
        if flags[F_OBSERVE_CAMERA] and innov == innov:
            bad = bad or innov > _innovation_allowance(
                i, s, prm, work, state, u_last, work[i, W_W_INNOV + s],
                state[i, S_PREV_AGE + s])  # fmt: skip
    out[i, O_VIOLATED] = bad
    status = out[i, O_STATUS]
    if status == OPTIMAL:
        if any_lost:
            status = out[i, O_STATUS] = LOST
        elif any_coasting:
            status = out[i, O_STATUS] = COASTING
    out[i, O_ACTIVE] = o[i, O_DELTA] > ACTED or (status != OPTIMAL and status != COASTING)
    o32[i, O_ACTION_NOMINAL] = input_to_action_point(o[i, O_U_NOMINAL], prm[P_LBX], prm[P_UBX])
    o32[i, O_ACTION_NOMINAL + 1] = input_to_action_point(o[i, O_U_NOMINAL + 1], prm[P_LBY],
                                                         prm[P_UBY])  # fmt: skip
    for s in range(2):
        if out[i, O_ROWS + s]:  # its bearing from this detection, worked out when needed
            j = S_SIGHTING + 3 * s
            state[i, j], state[i, j + 1] = est[i, s, TE_RX], est[i, s, TE_RY]
            state[i, j + 2] = o[i, O_U_SAFE + 1]
            state[i, S_BEARING_KNOWN + s] = 1.0
        else:
            b = _bearing_of(i, s, state, prm[P_DT]) - o[i, O_U_SAFE + 1] * prm[P_DT]
            state[i, S_BEARING + s] = math.atan2(math.sin(b), math.cos(b))  # wrapped
        state[i, S_PREV_AGE + s] = est[i, s, TE_AGE]
    state[i, S_PREV_U], state[i, S_PREV_U + 1] = u_last[i, 0], u_last[i, 1]


@njit
def pre_many(prm, flags, est, tfl, slot_mask, action, state, work, out):
    o, o32 = out.view(np.float64), out.view(np.float32)
    for i in range(state.shape[0]):
        _pre_one(i, prm, flags, est, tfl, slot_mask, action, state, work, out, o, o32)


@njit
def post_many(prm, flags, est, tfl, slot_mask, u_last, state, work, out):
    o, o32 = out.view(np.float64), out.view(np.float32)
    for i in range(state.shape[0]):
        _post_one(i, prm, flags, est, tfl, slot_mask, u_last, state, work, out, o, o32)


@njit
def _filter_span(lo, hi, est, tfl, P, slot_mask, u_last, action, box, ex_A, ex_b, ex_act,
                 ex_yield, prm, flags, state, work, out):  # fmt: skip
    """eq. (13) for the followers ``lo..hi-1`` with the exact QP and the contract's
    bookkeeping, all steps fused in one pass per follower; see ``SafetyFilter``. ``prm``,
    ``flags``: ``filter_params``, ``filter_flags``; each QP has the two leader rows and the K
    extra rows, of which those ``ex_yield`` marks give way before the leader rows when the QP
    is infeasible (``qp_kernel.qp_point_yielding``; the others after them, scaled by
    ``EXTRA_ROW_SCALE``); ``state``, ``work``, ``out``: the blocks (``STATE_SLOTS``, ``WORK_SLOTS``,
    ``OUT_BYTES``). The arrays are borrowed (``jit.borrowed``): the step's inlined helpers
    copy them."""
    est, tfl, P, slot_mask = borrowed(est), borrowed(tfl), borrowed(P), borrowed(slot_mask)
    u_last, action, box = borrowed(u_last), borrowed(action), borrowed(box)
    ex_A, ex_b, ex_act = borrowed(ex_A), borrowed(ex_b), borrowed(ex_act)
    ex_yield = borrowed(ex_yield)
    prm, flags, state = borrowed(prm), borrowed(flags), borrowed(state)
    work, out = borrowed(work), borrowed(out)
    o, o32 = out.view(np.float64), out.view(np.float32)  # out's typed slots, made once
    m = 2 + ex_b.shape[1]
    a_m, a_n, hf, a, b, k = _camera(prm, flags)
    discrete, iterations = flags[F_DISCRETE] != 0, flags[F_ITERATIONS]
    slack_weight, tol, ftol = prm[P_SLACK_WEIGHT], prm[P_TOL], prm[P_FTOL]
    cbf_rate, margin = prm[P_CBF_RATE], prm[P_MARGIN]
    Ai, bi, ai, si = np.empty((m, 2)), np.empty(m), np.empty(m, np.bool_), np.empty(m)
    yi, keep, bsave = np.zeros(m, np.bool_), np.empty(m, np.bool_), np.empty(m)
    qw = workspace(m)
    for i in range(lo, hi):
        _pre_one(i, prm, flags, est, tfl, slot_mask, action, state, work, out, o, o32)
        _setup_one(i, est, tfl, u_last, prm, flags, work, out, o, o32)
        un, wn = work[i, W_U_NOM], work[i, W_U_NOM + 1]
        # the QP's box: the actuators', within the rate box of a follower that leads another
        lbx, lby, ubx, uby = box[i, 0], box[i, 1], box[i, 2], box[i, 3]
        for s in range(2):
            ai[s] = out[i, O_ROWS + s] != 0
        for j in range(m - 2):  # fixed over the linearisations
            # (scaled: the collision rows' priority in the relaxed QP, EXTRA_ROW_SCALE)
            Ai[2 + j, 0] = EXTRA_ROW_SCALE * ex_A[i, j, 0]
            Ai[2 + j, 1] = EXTRA_ROW_SCALE * ex_A[i, j, 1]
            bi[2 + j], ai[2 + j] = EXTRA_ROW_SCALE * ex_b[i, j], ex_act[i, j]
            yi[2 + j] = ex_yield[i, j]
        st = 0
        if not discrete:
            for s in range(2):
                Ai[s, 0], Ai[s, 1], bi[s], _ = continuous_row_point(
                    work[i, W_R + 2 * s], work[i, W_R + 2 * s + 1], work[i, W_WV + 2 * s],
                    work[i, W_WV + 2 * s + 1], a_m, a_n, hf, a, b, k, cbf_rate,
                    margin)  # fmt: skip
            o[i, O_U_SAFE], o[i, O_U_SAFE + 1], st = qp_point_yielding(
                un, wn, Ai, bi, ai, yi, lbx, lby, ubx, uby, slack_weight, tol, si, qw, keep,
                bsave)  # fmt: skip
            work[i, W_HP] = work[i, W_HP + 1] = 0.0
        else:
            # the nominal itself meets the exact condition (the shield is idle): it is the
            # optimum, no QP needed
            cx, cy = min(max(un, lbx), ubx), min(max(wn, lby), uby)
            g = condition_one(i, work, P, out, cx, cy, prm, flags)
            if g >= 0.0 and _extra_ok(i, ex_A, ex_b, ex_act, cx, cy, tol):
                o[i, O_U_SAFE], o[i, O_U_SAFE + 1] = cx, cy
                si[0] = si[1] = 0.0
                iters = -1
            else:
                iters = iterations
            for it in range(iters + 1):  # sequential linearisation of the condition
                g = linearise_one(i, work, P, out, o, o32, prm, flags, ex_A, ex_b, ex_act)
                # done once a QP solution meets the exact condition, when the QP had to
                # relax, or when the budget is spent; g is then the condition at u
                if (it > 0 and (g >= -ftol or st != 0)) or it == iters:
                    break
                for s in range(2):
                    Ai[s, 0], Ai[s, 1] = work[i, W_A + 2 * s], work[i, W_A + 2 * s + 1]
                    bi[s] = work[i, W_RHS + s]
                nux, nuy, st = qp_point_yielding(un, wn, Ai, bi, ai, yi, lbx, lby, ubx, uby,
                                                 slack_weight, tol, si, qw, keep,
                                                 bsave)  # fmt: skip
                if nux == o[i, O_U_SAFE] and nuy == o[i, O_U_SAFE + 1]:  # at its own solution
                    break
                o[i, O_U_SAFE], o[i, O_U_SAFE + 1] = nux, nuy
        for s in range(2):
            o[i, O_SLACK + s] = si[s]
        if discrete:
            st = safeguard_one(i, work, P, out, o, o32, g, st, prm, flags)
        _finish_one(i, work, out, o, o32, prm, st)
        _post_one(i, prm, flags, est, tfl, slot_mask, u_last, state, work, out, o, o32)


@chunked(span=_filter_span)
def _filter_kernel(est, tfl, P, slot_mask, u_last, action, box, ex_A, ex_b, ex_act, ex_yield,
                   prm, flags, state, work, out, nchunks):  # fmt: skip
    """``_filter_span`` over all N followers, split into ``nchunks`` chunks over the cores
    (followers are independent)."""
    n = est.shape[0]
    for chunk in prange(nchunks):
        _filter_span(chunk * n // nchunks, (chunk + 1) * n // nchunks, est, tfl, P, slot_mask,
                     u_last, action, box, ex_A, ex_b, ex_act, ex_yield, prm, flags, state, work,
                     out)  # fmt: skip


# The exact filter for steps without extra rows (two-row QPs): the same kernel calling
# ``qp_point_few``, so a first run on such scenarios never compiles the many-row QP.
filter_span_few = njit(variant(_filter_span, "_few", qp_point_yielding=qp_point_yielding_few))
_filter_kernel_few = ChunkedKernel(
    variant(_filter_kernel, "_few", _filter_span=filter_span_few), span=filter_span_few
)


def filter_kernel(extra_rows: int) -> ChunkedKernel:
    """The exact filter kernel for QPs with ``extra_rows`` rows beyond the leaders' two."""
    return _filter_kernel if extra_rows else _filter_kernel_few


@njit
def setup_many(est, tfl, u_last, prm, flags, work, out):
    o, o32 = out.view(np.float64), out.view(np.float32)
    for i in range(est.shape[0]):
        _setup_one(i, est, tfl, u_last, prm, flags, work, out, o, o32)


@njit
def linearise_many(idx, work, P, out, prm, flags, ex_A, ex_b, ex_act, g):
    o, o32 = out.view(np.float64), out.view(np.float32)
    for i in idx:
        g[i] = linearise_one(i, work, P, out, o, o32, prm, flags, ex_A, ex_b, ex_act)


@njit
def condition_many(work, P, out, u, prm, flags, ex_A, ex_b, ex_act, g):
    """The exact condition at ``u`` per follower, ``-inf`` where ``u`` misses an extra row."""
    for i in range(u.shape[0]):
        g[i] = condition_one(i, work, P, out, u[i, 0], u[i, 1], prm, flags)
        if not _extra_ok(i, ex_A, ex_b, ex_act, u[i, 0], u[i, 1], prm[P_TOL]):
            g[i] = -math.inf


@njit
def safeguard_finish_many(work, P, out, g, st, prm, flags):
    o, o32 = out.view(np.float64), out.view(np.float32)
    for i in range(out.shape[0]):
        s_i = st[i]
        if flags[F_DISCRETE]:
            s_i = safeguard_one(i, work, P, out, o, o32, g[i], s_i, prm, flags)
        _finish_one(i, work, out, o, o32, prm, s_i)


# ----------------------------------------------------------------------------- following leaders
# The contract bounds a following leader's acceleration (``shield.follower_leader_accel``),
# which no camera predicts; the shield applies that leader's input itself, so it checks the
# bound on the step it concerns (``visform.safety.filter``, "A following leader's bound").


@njit(inline="always")
def second_difference_point(v, omega, v_prev, omega_prev, dt):
    """``|p_{k+1} - 2 p_k + p_{k-1}|`` (m) of a unicycle's position that moved with
    ``(v_prev, omega_prev)`` over the last step and moves with ``(v, omega)`` over this one
    (eq. 1 exactly: each displacement is ``step_terms``' chord, the last one turned into this
    step's start frame by ``-omega_prev dt``)."""
    T, Tp = step_terms(v, omega, dt), step_terms(v_prev, omega_prev, dt)
    px = Tp.cos_phi * Tp.dx + Tp.sin_phi * Tp.dy
    py = -Tp.sin_phi * Tp.dx + Tp.cos_phi * Tp.dy
    return math.hypot(T.dx - px, T.dy - py)


#: Relative room the rate box leaves below ``follower_leader_accel dt^2`` (the float32 action
#: the env applies differs from the QP's input by ~1e-7 of the range).
RATE_BOX_ROOM = 1e-4


@njit(inline="always")
def rate_box_point(vp, wp, lbx, lby, ubx, uby, accel, dt):
    """The box ``(lbx, lby, ubx, uby)`` of inputs ``u = (v, omega)`` a follower that leads
    another may take after ``u_p = (vp, wp)`` so that its position's second difference
    (``second_difference_point``) stays within ``accel dt^2``, the bound its followers' rows
    assume (``visform.safety.filter``, "A following leader's bound"); intersected with the actuator
    box.

    Derivation. This step's displacement in its start frame is ``D(u) = v dt f(omega dt)`` with
    ``f(phi) = int_0^1 e^{i phi s} ds`` (eq. 1: ``step_terms``' chord), so ``|f| <= 1`` and
    ``|f'| <= int_0^1 s ds = 1/2``: ``|dD/dv| <= dt`` and ``|dD/domega| <= |v| dt^2 / 2``. The
    second difference is ``|D(u) - R(-omega_p dt) D(u_p)| <= d0 + |D(u) - D(u_p)|`` with
    ``d0 = |D(u_p) - R(-omega_p dt) D(u_p)|`` the steady turn's (exact, from
    ``second_difference_point(u_p, u_p)``; ``4 |v_p| sin^2(omega_p dt / 2) / |omega_p|``), and
    along the segment from ``u_p`` to ``u`` (mean value) ``|D(u) - D(u_p)| <= dt dv + (|v_p| +
    dv) dt^2 dw / 2`` for ``|v - v_p| <= dv``, ``|omega - omega_p| <= dw``. Any ``(dv, dw)`` with
    ``dt dv + (|v_p| + dv) dt^2 dw / 2 <= B = accel dt^2 (1 - RATE_BOX_ROOM) - d0`` keeps the
    bound; of two such choices the one allowing the larger ``dv`` is taken: ``dw`` the whole
    turn-rate range ``W`` (no turn-rate limit, ``dv = (B - |v_p| dt^2 W / 2) / (dt + dt^2 W /
    2)``) or the budget split evenly (``dv = B / (2 dt)``, ``dw = B / ((|v_p| + dv) dt^2)``).
    ``u_p`` is always inside (the box is never empty); ``B < 0`` (a steady turn beyond the bound,
    which ``visform_env.contract`` refuses for the robots' limits) leaves only ``u_p``."""
    vp, wp = min(max(vp, lbx), ubx), min(max(wp, lby), uby)
    d0 = second_difference_point(vp, wp, vp, wp, dt)
    budget = max(accel * dt * dt * (1.0 - RATE_BOX_ROOM) - d0, 0.0)
    W = uby - lby
    av = abs(vp)
    dv = budget / (2.0 * dt)
    dw = budget / ((av + dv) * dt * dt) if av + dv > 0.0 else W
    dv_free = (budget - av * dt * dt * W / 2.0) / (dt + dt * dt * W / 2.0)
    if dv_free >= dv:
        dv, dw = dv_free, W
    return (max(lbx, vp - dv), max(lby, wp - dw), min(ubx, vp + dv), min(uby, wp + dw))


@njit
def rate_box_many(u_last, leads, prm, accel, box):
    """Each follower's QP box ``(n, 4)``: ``rate_box_point`` around its last input where it leads
    another follower (``leads``) and ``accel > 0``, the actuator box elsewhere."""
    lbx, lby, ubx, uby, dt = prm[P_LBX], prm[P_LBY], prm[P_UBX], prm[P_UBY], prm[P_DT]
    for i in range(box.shape[0]):
        if leads[i] and accel > 0.0:
            box[i, 0], box[i, 1], box[i, 2], box[i, 3] = rate_box_point(
                u_last[i, 0], u_last[i, 1], lbx, lby, ubx, uby, accel, dt)  # fmt: skip
        else:
            box[i, 0], box[i, 1], box[i, 2], box[i, 3] = lbx, lby, ubx, uby


@njit
def following_leaders_many(u, u_last, lead, n_followers, accel, dt, delay, vel_age, rows,
                           vvalid, break_age, violated):  # fmt: skip
    """For every follower ``i`` and slot ``s`` whose leader is the follower ``lead[i % F, s]``
    of the same copy: that leader's second difference this step (its input ``u`` now, its
    ``u_last`` before) against the contract's ``accel dt^2``; ``break_age`` counts the frames
    since it was last exceeded. A row with a known velocity whose prediction spans such a frame
    (``break_age <= delay + 2 vel_age``: from the velocity's first frame to the step's end,
    with room to spare where it rests on no gap) flags
    the follower-step ``violated``: the guarantee's derivation does not apply to it."""
    for i in range(u.shape[0]):
        base = (i // n_followers) * n_followers
        for s in range(2):
            j = lead[i % n_followers, s]
            if j < 0:
                continue
            L = base + j
            d = second_difference_point(u[L, 0], u[L, 1], u_last[L, 0], u_last[L, 1], dt)
            bound = accel[i, s] * dt * dt
            if not d <= bound * (1.0 + 1e-6) + 1e-12:  # NaN counts as exceeded
                break_age[i, s] = 0.0
            else:
                break_age[i, s] += 1.0
            # (2 vel_age: the velocity's W = vel_age - age rests on the gap difference's
            # g - 1 = 2 W frames before the detection too; at most 2 vel_age - age of them)
            if rows[i, s] and vvalid[i, s] and break_age[i, s] <= delay + 2.0 * vel_age[i, s]:
                violated[i] = True
