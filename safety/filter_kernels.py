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
    barrier_grad_point,
    continuous_row_point,
    discrete_condition_terms,
    discrete_row_terms,
    discrete_target_point,
)
from visform.safety.qp import QPStatus
from visform.safety.qp_kernel import qp_point, qp_point_few, workspace
from visform_env.camera import CameraParams, pixel_jacobian_point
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
#: before it lets robots collide (a soft lexicographic priority: collisions first).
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
    var = contract.pixel_variance  # its one owner: the tracker reads the same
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
def linearise_one(i, r, wv, P, V, act, target, u, prm, A, rhs, hp, best, ex_A, ex_b, ex_act):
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
def condition_one(i, r, wv, P, V, act, target, ux, uy, prm, hp):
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
def safeguard_one(i, r, wv, P, V, act, target, u, g, st, best, prm, hp, slack):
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
            if condition_one(i, r, wv, P, V, act, target, vx, vy, prm, hp) >= 0.0:
                hi = mid
            else:
                lo = mid
        ux, uy = ux + hi * (bx - ux), uy + hi * (by - uy)
    else:
        ux, uy, st = bx, by, 1
    u[i, 0], u[i, 1] = ux, uy
    condition_one(i, r, wv, P, V, act, target, ux, uy, prm, hp)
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
def unseen_displacement(j, w, known, a, speed, dt):
    """The bound (m) on how far a leader may end up from where the constant-velocity
    prediction puts it, ``j`` frames after its last detection, with a velocity estimate taken
    ``w`` frames before that detection: ``a dt^2 j (j + 1 + 2 w) / 2`` (``visform.safety.filter``,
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
def _bearing_of(i, s, bearing, sighting, dt):
    """Slot ``s``'s last estimated bearing (rad, wrapped), turned with the follower since: a
    detection leaves ``sighting[i, s]`` = its ``(x, y)`` and the follower's turn rate over that
    step, and the bearing is worked out from it here, on the first step that needs it (a lost
    leader's recovery, a step without a row), with the arithmetic of every step in turn
    (``atan2(y, x) - omega dt``, wrapped): the same bits as updating it each step, without the
    two arctangents and a sine and cosine per leader on the steps that see it."""
    x = sighting[i, s, 0]
    if x == x:  # pending (NaN: nothing new since the bearing was last worked out)
        b = math.atan2(sighting[i, s, 1], x) - sighting[i, s, 2] * dt
        bearing[i, s] = math.atan2(math.sin(b), math.cos(b))
        sighting[i, s, 0] = math.nan
    return bearing[i, s]


@njit
def settle_bearings(bearing: np.ndarray, sighting: np.ndarray, dt: float) -> None:
    """Work out every pending bearing (``_bearing_of``) in place, ``(N, 2)`` and ``(N, 2, 3)``."""
    for i in range(bearing.shape[0]):
        for s in range(2):
            _bearing_of(i, s, bearing, sighting, dt)


@njit(inline="always")
def _pre_one(i, prm, recovering, rows_in, vknown, action, u_prop, age, measured, slot_mask,
             innov_px, accel, speed, vel_age, prev_age, prev_u, bearing, bearing_known, sighting, V,
             w_innov, u_nom):  # fmt: skip
    """The proposed input ``u_prop`` (the action clipped and mapped), ages, the
    unseen-displacement bound ``V`` (m) and the QP's proposal ``u_nom``."""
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
            d = unseen_displacement(1.0 + prm[P_DELAY_FRAMES] + age[i, s],
                                     vel_age[i, s] - age[i, s], vknown[i, s], accel[i, s],
                                     speed[i, s], dt)  # fmt: skip
            V[i, s] = d
    ux, uy = u_prop[i, 0], u_prop[i, 1]
    if recovering:
        ux = min(max(ux, prm[P_LBX]), prm[P_UBX])
        uy = min(max(uy, prm[P_LBY]), prm[P_UBY])
        for s in range(2):  # the first lost leader is the one looked for
            if slot_mask[i, s] and not rows_in[i, s]:
                # stop translating, turn towards its last estimated bearing (unknown: left)
                rate = prm[P_RECOVERY_TURN_RATE]
                b = _bearing_of(i, s, bearing, sighting, dt) if bearing_known[i, s] else math.inf
                ux = min(max(0.0, prm[P_LBX]), prm[P_UBX])
                uy = min(max(min(max(RECOVERY_GAIN * b, -rate), rate), prm[P_LBY]), prm[P_UBY])
                break
    u_nom[i, 0], u_nom[i, 1] = ux, uy


@njit(inline="always")
def _innovation_allowance(i, s, prm, r, u_last, w, age, prev_u, accel, speed):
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
    x, y = r[i, s, 0], r[i, s, 1]
    j00, j01, j10 = pixel_jacobian_point(x, y, prm[P_A_M], prm[P_A_N], prm[P_FEATURE_HEIGHT])
    jn = math.sqrt(j00 * j00 + j01 * j01 + j10 * j10 + 0.0)
    g = age + 1.0
    e = INNOVATION_CURVATURE * unseen_displacement(g, w, True, accel, speed, dt)
    g = g if math.isfinite(g) else 1.0
    du0, du1 = abs(u_last[i, 0] - prev_u[i, 0]), abs(u_last[i, 1] - prev_u[i, 1])
    cal = prm[P_FOCAL_ERROR] * (du0 + math.sqrt(2.0) * math.hypot(x, y) * du1) * dt * g
    noise = INNOVATION_SIGMAS * math.sqrt(prm[P_PIXEL_VARIANCE] * ((1.0 + g) ** 2 + g**2 + 1.0))
    return jn * (e + cal) + noise + INNOVATION_FLOOR


@njit(inline="always")
def _post_one(i, prm, recovering, rel, u_prop, u_last, r, act, w_innov, age, measured,
              slot_mask, innov_px, accel, speed, vel_age, prev_age, prev_u, bearing,
              bearing_known, sighting, u, status, delta, innov, violated, coasting, lost, active,
              a_nom):  # fmt: skip
    """Statuses, innovations and the contract check, where the shield acted, the proposal as
    an action; then what the next step needs: each leader's bearing (turned by the follower's
    own turn over this step; from a detection, pending: ``_bearing_of``), the ages, the input."""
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
                i, s, prm, r, u_last, w_innov[i, s], prev_age[i, s], prev_u, accel[i, s],
                speed[i, s])  # fmt: skip
    violated[i] = bad
    if status[i] == OPTIMAL:
        if any_lost:
            status[i] = LOST
        elif any_coasting:
            status[i] = COASTING
    active[i] = delta[i] > ACTED or (status[i] != OPTIMAL and status[i] != COASTING)
    a_nom[i, 0] = input_to_action_point(u_prop[i, 0], prm[P_LBX], prm[P_UBX])
    a_nom[i, 1] = input_to_action_point(u_prop[i, 1], prm[P_LBY], prm[P_UBY])
    for s in range(2):
        if act[i, s]:  # its bearing from this detection, worked out when needed
            sighting[i, s, 0], sighting[i, s, 1] = rel[i, s, 0], rel[i, s, 1]
            sighting[i, s, 2] = u[i, 1]
            bearing_known[i, s] = True
        else:
            b = _bearing_of(i, s, bearing, sighting, prm[P_DT]) - u[i, 1] * prm[P_DT]
            bearing[i, s] = math.atan2(math.sin(b), math.cos(b))  # wrapped
        prev_age[i, s] = age[i, s]
    prev_u[i, 0], prev_u[i, 1] = u_last[i, 0], u_last[i, 1]


@njit
def pre_many(prm, recovering, rows_in, vknown, action, u_prop, age, measured, slot_mask, innov_px,
             accel, speed, vel_age, prev_age, prev_u, bearing, bearing_known, sighting, V, w_innov,
             u_nom):  # fmt: skip
    for i in range(u_prop.shape[0]):
        _pre_one(i, prm, recovering, rows_in, vknown, action, u_prop, age, measured, slot_mask,
                 innov_px, accel, speed, vel_age, prev_age, prev_u, bearing, bearing_known,
                 sighting, V, w_innov, u_nom)  # fmt: skip


@njit
def post_many(prm, recovering, rel, u_prop, u_last, r, act, w_innov, age, measured, slot_mask,
              innov_px, accel, speed, vel_age, prev_age, prev_u, bearing, bearing_known, sighting,
              u, status, slack, h_est, h_pred, vvalid, action, delta, innov, violated, coasting,
              lost, active, a_nom):  # fmt: skip
    for i in range(u.shape[0]):
        _post_one(i, prm, recovering, rel, u_prop, u_last, r, act, w_innov, age, measured,
                  slot_mask, innov_px, accel, speed, vel_age, prev_age, prev_u, bearing,
                  bearing_known, sighting, u, status, delta, innov, violated, coasting, lost,
                  active, a_nom)  # fmt: skip


@njit
def _filter_span(lo, hi, rel, vel, P, rows_in, vvalid_in, proposed, u_prop, u_last, box, ex_A,
                 ex_b, ex_act, prm, recovering, age, measured, slot_mask, innov_px, accel, speed,
                 vel_age, prev_age, prev_u, bearing, bearing_known, sighting, V, w_innov, u_nom, r,
                 wv, act, target, A, rhs, hp, best, u, status, slack, h_est, h_pred, vvalid,
                 action, delta, innov, violated, coasting, lost, active, a_nom):  # fmt: skip
    """eq. (13) for the followers ``lo..hi-1`` with the exact QP and the contract's
    bookkeeping, all steps fused in one pass per follower; see ``SafetyFilter``. ``prm``:
    ``filter_params``; each QP has the two leader rows and the K extra rows. (Arrays
    positional: numba's parallel loops take them so; the scalars are the one bundle ``prm``.)
    The arrays are borrowed (``jit.borrowed``): the step's inlined helpers copy them."""
    rel, vel, P, rows_in = borrowed(rel), borrowed(vel), borrowed(P), borrowed(rows_in)
    vvalid_in, proposed, u_prop = borrowed(vvalid_in), borrowed(proposed), borrowed(u_prop)
    u_last, ex_A, ex_b, ex_act = borrowed(u_last), borrowed(ex_A), borrowed(ex_b), borrowed(ex_act)
    box = borrowed(box)
    prm, age, measured = borrowed(prm), borrowed(age), borrowed(measured)
    slot_mask, innov_px, accel = borrowed(slot_mask), borrowed(innov_px), borrowed(accel)
    speed, vel_age, prev_age = borrowed(speed), borrowed(vel_age), borrowed(prev_age)
    prev_u, bearing, bearing_known = borrowed(prev_u), borrowed(bearing), borrowed(bearing_known)
    sighting = borrowed(sighting)
    V, w_innov, u_nom, r = borrowed(V), borrowed(w_innov), borrowed(u_nom), borrowed(r)
    wv, act, target, A = borrowed(wv), borrowed(act), borrowed(target), borrowed(A)
    rhs, hp, best, u = borrowed(rhs), borrowed(hp), borrowed(best), borrowed(u)
    status, slack, h_est = borrowed(status), borrowed(slack), borrowed(h_est)
    h_pred, vvalid, action = borrowed(h_pred), borrowed(vvalid), borrowed(action)
    delta, innov, violated = borrowed(delta), borrowed(innov), borrowed(violated)
    coasting, lost, active = borrowed(coasting), borrowed(lost), borrowed(active)
    a_nom = borrowed(a_nom)
    m = 2 + ex_b.shape[1]
    a_m, a_n, hf, a, b, k = _camera(prm)
    discrete, iterations = prm[P_DISCRETE] != 0.0, int(prm[P_ITERATIONS])
    slack_weight, tol, ftol = prm[P_SLACK_WEIGHT], prm[P_TOL], prm[P_FTOL]
    cbf_rate, margin = prm[P_CBF_RATE], prm[P_MARGIN]
    Ai, bi, ai, si = np.empty((m, 2)), np.empty(m), np.empty(m, np.bool_), np.empty(m)
    work = workspace(m)
    for i in range(lo, hi):
        _pre_one(i, prm, recovering, rows_in, vvalid_in, proposed, u_prop, age, measured,
                 slot_mask, innov_px, accel, speed, vel_age, prev_age, prev_u, bearing,
                 bearing_known, sighting, V, w_innov, u_nom)  # fmt: skip
        _setup_one(i, rel, vel, rows_in, vvalid_in, u_last, prm, r, wv, act, target, h_est,
                   vvalid, u, best)  # fmt: skip
        un, wn = u_nom[i, 0], u_nom[i, 1]
        # the QP's box: the actuators', within the rate box of a follower that leads another
        lbx, lby, ubx, uby = box[i, 0], box[i, 1], box[i, 2], box[i, 3]
        for s in range(2):
            ai[s] = act[i, s]
        for j in range(m - 2):  # fixed over the linearisations
            # (scaled: the collision rows' priority in the relaxed QP, EXTRA_ROW_SCALE)
            Ai[2 + j, 0] = EXTRA_ROW_SCALE * ex_A[i, j, 0]
            Ai[2 + j, 1] = EXTRA_ROW_SCALE * ex_A[i, j, 1]
            bi[2 + j], ai[2 + j] = EXTRA_ROW_SCALE * ex_b[i, j], ex_act[i, j]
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
            g = condition_one(i, r, wv, P, V, act, target, cx, cy, prm, hp)
            if g >= 0.0 and _extra_ok(i, ex_A, ex_b, ex_act, cx, cy, tol):
                u[i, 0], u[i, 1] = cx, cy
                si[0] = si[1] = 0.0
                iters = -1
            else:
                iters = iterations
            for it in range(iters + 1):  # sequential linearisation of the condition
                g = linearise_one(i, r, wv, P, V, act, target, u, prm, A, rhs, hp, best,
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
            st = safeguard_one(i, r, wv, P, V, act, target, u, g, st, best, prm, hp, slack)
        _finish_one(i, u, u_nom, prm, act, h_est, hp, slack, status, st, delta, action,
                    h_pred)  # fmt: skip
        _post_one(i, prm, recovering, rel, u_prop, u_last, r, act, w_innov, age,
                  measured, slot_mask, innov_px, accel, speed, vel_age, prev_age, prev_u,
                  bearing, bearing_known, sighting, u, status, delta, innov, violated, coasting,
                  lost, active, a_nom)  # fmt: skip


@chunked(span=_filter_span)
def _filter_kernel(rel, vel, P, rows_in, vvalid_in, proposed, u_prop, u_last, box, ex_A, ex_b,
                   ex_act, prm, recovering, age, measured, slot_mask, innov_px, accel, speed,
                   vel_age, prev_age, prev_u, bearing, bearing_known, sighting, V, w_innov, u_nom,
                   r, wv, act, target, A, rhs, hp, best, u, status, slack, h_est, h_pred, vvalid,
                   action, delta, innov, violated, coasting, lost, active, a_nom,
                   nchunks):  # fmt: skip
    """``_filter_span`` over all N followers, split into ``nchunks`` chunks over the cores
    (followers are independent)."""
    n = u_nom.shape[0]
    for chunk in prange(nchunks):
        _filter_span(chunk * n // nchunks, (chunk + 1) * n // nchunks, rel, vel, P, rows_in,
                     vvalid_in, proposed, u_prop, u_last, box, ex_A, ex_b, ex_act, prm, recovering,
                     age, measured, slot_mask, innov_px, accel, speed, vel_age, prev_age, prev_u,
                     bearing, bearing_known, sighting, V, w_innov, u_nom, r, wv, act, target, A,
                     rhs, hp, best, u, status, slack, h_est, h_pred, vvalid, action, delta, innov,
                     violated, coasting, lost, active, a_nom)  # fmt: skip


# The exact filter for steps without extra rows (two-row QPs): the same kernel calling
# ``qp_point_few``, so a first run on such scenarios never compiles the many-row QP.
filter_span_few = njit(variant(_filter_span, "_few", qp_point=qp_point_few))
_filter_kernel_few = ChunkedKernel(
    variant(_filter_kernel, "_few", _filter_span=filter_span_few), span=filter_span_few
)


def filter_kernel(extra_rows: int) -> ChunkedKernel:
    """The exact filter kernel for QPs with ``extra_rows`` rows beyond the leaders' two."""
    return _filter_kernel if extra_rows else _filter_kernel_few


@njit
def setup_many(rel, vel, rows_in, vvalid_in, u_last, prm, r, wv, act, target, h_est, vvalid, u,
               best):  # fmt: skip
    for i in range(rel.shape[0]):
        _setup_one(i, rel, vel, rows_in, vvalid_in, u_last, prm, r, wv, act, target, h_est,
                   vvalid, u, best)  # fmt: skip


@njit
def linearise_many(idx, r, wv, P, V, act, target, u, prm, A, rhs, hp, best, ex_A, ex_b, ex_act,
                   g):  # fmt: skip
    for i in idx:
        g[i] = linearise_one(i, r, wv, P, V, act, target, u, prm, A, rhs, hp, best, ex_A, ex_b,
                             ex_act)  # fmt: skip


@njit
def condition_many(r, wv, P, V, act, target, u, prm, ex_A, ex_b, ex_act, hp, g):
    """The exact condition at ``u`` per follower, ``-inf`` where ``u`` misses an extra row."""
    for i in range(u.shape[0]):
        g[i] = condition_one(i, r, wv, P, V, act, target, u[i, 0], u[i, 1], prm, hp)
        if not _extra_ok(i, ex_A, ex_b, ex_act, u[i, 0], u[i, 1], prm[P_TOL]):
            g[i] = -math.inf


@njit
def safeguard_finish_many(r, wv, P, V, act, target, u, g, st, best, prm, hp, slack, u_nom,
                          h_est, status, delta, action, h_pred):  # fmt: skip
    for i in range(u.shape[0]):
        s_i = st[i]
        if prm[P_DISCRETE] != 0.0:
            s_i = safeguard_one(i, r, wv, P, V, act, target, u, g[i], s_i, best, prm, hp, slack)
        _finish_one(i, u, u_nom, prm, act, h_est, hp, slack, status, s_i, delta, action, h_pred)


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
    (``break_age <= delay + vel_age``: from the velocity's frame pair to the step's end) flags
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
            if rows[i, s] and vvalid[i, s] and break_age[i, s] <= delay + vel_age[i, s]:
                violated[i] = True
