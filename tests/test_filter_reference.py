"""The compiled filter and tracker kernels against a pure-numpy reference (issue 28 item 4).

The reference below re-derives one step of ``SafetyFilter`` and of ``LeaderTracker`` from the
equations (the docstrings of ``visform.safety.filter``, ``barrier``, ``estimation``), vectorised
over the followers with numpy and nothing compiled: the barrier and its gradient through the
pinhole projection (eqs. 6, 12), the exact one-step prediction (eq. 1), the contract's
tightening (the unseen displacement through the disc gradient bound, ``robust`` standard
deviations of the predicted barrier), the innovation allowance, the recovery proposal, the
bearings, the statuses; and the tracker's two-frame difference, its smoothing and
extrapolation, the Kalman update and the latency compensation. The kernels run on inputs
captured from seeded shielded runs and on the same inputs perturbed at random with the edge
cases the kernels guard against (non-finite or behind-the-camera estimates, lost tracks,
actions beyond the box, missed frames).

Where the kernel solves QPs (the followers whose proposal misses the exact condition) the
reference checks what the filter promises instead of re-solving: the input inside its box,
the exact condition met within ``ftol`` on a feasible status, the predicted barrier being the
exact one at the input applied; the QP itself is tested against Clarabel in ``test_qp*.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

import visform.safety.estimation as est_mod
import visform.safety.filter as flt_mod
import visform.safety.filter_kernels as fk
from visform.safety.barrier import DISC_ARCS, TIGHTENING_CAP
from visform.safety.estimation import VEL_PRIOR_STD
from visform.safety.shield import BatchedSafetyShield
from visform_env.batched import BatchedFormationEnv
from visform_env.camera import MIN_DEPTH
from visform_env.image import BARRIER_FLOOR

NOISE = {"noise.pixel_std": 1.0, "noise.round_pixels": True, "noise.dropout": 0.2,
         "noise.delay_frames": 1, "noise.focal_scale": 1.03}  # fmt: skip


# ----------------------------------------------------------------------------- the reference
def np_step_terms(v, w, dt):
    """``dynamics.step_terms``: the chord of a step of constant ``(v, omega)`` and the turn."""
    phi = w * dt
    small = np.abs(phi) < 1e-3
    safe = np.where(small, 1.0, phi)
    sinc = np.where(small, 1 - phi**2 / 6 + phi**4 / 120, np.sin(safe) / safe)
    cosc = np.where(small, phi * (0.5 - phi**2 / 24 + phi**4 / 720), (1 - np.cos(safe)) / safe)
    return v * dt * sinc, v * dt * cosc, np.cos(phi), np.sin(phi)


def np_predict(x, y, wx, wy, v, w, dt):
    """eq. (1) relative: ``r+ = R(-phi) (r + w dt - dp(u))``."""
    dx, dy, c, s = np_step_terms(v, w, dt)
    qx, qy = x + wx * dt - dx, y + wy * dt - dy
    return c * qx + s * qy, -s * qx + c * qy


def np_barrier_grad(x, y, cam, k):
    """``(h, dh/dx, dh/dy)``: eq. (12) through eq. (6); behind the camera the floor, no gradient."""
    a_m, a_n, hf, a, b = cam
    front = x > MIN_DEPTH
    xs = np.where(front, x, 1.0)
    m, n = -a_m * y / xs, -a_n * hf / xs
    h = 1 - (m / a) ** k - (n / b) ** k
    gm, gn = -k / a * (m / a) ** (k - 1), -k / b * (n / b) ** (k - 1)
    dm_dx, dm_dy, dn_dx = a_m * y / xs**2, -a_m / xs, a_n * hf / xs**2
    gx, gy = gm * dm_dx + gn * dn_dx, gm * dm_dy
    return np.where(front, h, BARRIER_FLOOR), np.where(front, gx, 0.0), np.where(front, gy, 0.0)


@np.errstate(all="ignore")
def np_condition(r, wv, P, V, target, u, cam, k, dt, robust):
    """The exact discrete condition per slot ``(g, h(r+))`` at the inputs ``u (n, 2)``:
    ``h(r+) - target - robust sqrt(g F P F^T g) - drop``, ``drop`` the barrier's drop over the
    disc of radius ``V`` (``np_drop``)."""
    v, w = u[:, None, 0], u[:, None, 1]
    nx, ny = np_predict(r[..., 0], r[..., 1], wv[..., 0], wv[..., 1], v, w, dt)
    h, gx, gy = np_barrier_grad(nx, ny, cam, k)
    c, s = np.cos(w * dt), np.sin(w * dt)
    e, f = gx * c - gy * s, gx * s + gy * c
    fx = np.stack([e, f, e * dt, f * dt], axis=-1)
    var = np.einsum("nsi,nsij,nsj->ns", fx, P, fx)
    tight = robust * np.sqrt(np.maximum(var, 0.0))
    return h - target - tight - np_drop(h, nx, ny, V, cam, k), h


@np.errstate(all="ignore")
def np_drop(h, x, y, V, cam, k):
    """``barrier.displacement_drop`` from its docstring: ``min(V G, h - floor, cap)`` where
    ``V > 0``, ``G`` the gradient bound over the disc of radius ``V``, ``floor`` the least ``h``
    over the corners of ``DISC_ARCS`` arcs of its worst quarter circle."""
    a_m, a_n, hf, a, b = cam
    x0 = x - V
    M = a_m * (np.abs(y) + V) / x0 / a
    N = a_n * hf / x0 / b
    G = np.hypot(k * (M**k + N**k) / x0, k * a_m * M ** (k - 1) / (a * x0))
    G = np.where(x0 > MIN_DEPTH, G, np.inf)
    th = 0.5 * np.pi * np.arange(DISC_ARCS + 1) / DISC_ARCS
    xs = x[..., None] - V[..., None] * np.cos(th[:-1])  # each arc's least depth ...
    ys = np.abs(y)[..., None] + V[..., None] * np.sin(th[1:])  # ... and largest offset
    worst = ((a_m * ys / (a * xs)) ** k + (a_n * hf / (b * xs)) ** k).max(axis=-1)
    floor = np.where(x0 > MIN_DEPTH, 1.0 - worst, -np.inf)
    drop = np.minimum(np.minimum(V * G, h - floor), TIGHTENING_CAP)
    return np.where(V > 0, drop, 0.0)


def np_unseen(j, w, known, a, speed, dt):
    """``filter_kernels.unseen_displacement`` from its docstring."""
    j = np.where(np.isfinite(j), j, 1.0)
    w = np.where(np.isfinite(w), np.maximum(w, 0.0), 0.0)
    return np.where(known, 0.5 * a * dt**2 * j * (j + 1 + 2 * w),
                    speed * dt * j + 0.5 * a * (j * dt) ** 2)  # fmt: skip


def wrap(b):
    return np.arctan2(np.sin(b), np.cos(b))


@np.errstate(all="ignore")  # inf - inf and the like: NaN, as the kernels compute it
def reference_filter(inp: dict, prm: np.ndarray, flags: np.ndarray, state: np.ndarray) -> dict:
    """One filter step in numpy: the inputs and state in, the outputs, the new state (its
    bearings worked out) and ``idle`` (the followers whose proposal meets the exact condition)
    out. Where the kernel solved a QP only what does not depend on it is computed here."""
    P_ = {name: prm[i] for i, name in enumerate(fk.PARAM_NAMES)}
    F_ = {name: int(flags[i]) for i, name in enumerate(fk.FLAG_NAMES)}
    est, tfl, P, slot_mask = inp["est"], inp["tfl"], inp["P"], inp["slot_mask"]
    u_last, action, box = inp["u_last"], inp["action"], inp["box"]
    lo, hi = np.array([P_["lbx"], P_["lby"]]), np.array([P_["ubx"], P_["uby"]])
    cam = (P_["a_m"], P_["a_n"], P_["feature_height"], P_["a"], P_["b"])
    k, dt = F_["k"], P_["dt"]
    st = {name: state[:, at : at + w].copy() for name, w in fk.STATE_SLOTS
          for at in [getattr(fk, f"S_{name.upper()}")]}  # fmt: skip
    age, measured, tracked, vknown = est[..., 6], tfl[..., 0], tfl[..., 1], tfl[..., 2]
    # before the QP: the proposal, ages, V, recovery
    u_prop = lo + 0.5 * (np.clip(action, -1, 1) + 1) * (hi - lo)
    w_innov = st["vel_age"] - st["prev_age"]
    # a detection of a track refreshes the velocity: W = (g - 1) / 2 after g - 1 missed frames
    refresh = measured & np.isfinite(st["prev_age"])
    vel_age = np.where(refresh, 0.5 * np.where(refresh, st["prev_age"], 0.0),
                       np.where(np.isfinite(age), st["vel_age"] + 1.0, np.inf))  # fmt: skip
    V, V_now = np.zeros_like(age), np.zeros_like(age)
    if F_["observe_camera"]:
        V = np_unseen(1.0 + P_["delay_frames"] + age, vel_age - age, vknown, st["accel"],
                      st["speed"], dt)  # fmt: skip
        V_now = np_unseen(P_["delay_frames"] + age, vel_age - age, vknown, st["accel"],
                          st["speed"], dt)  # fmt: skip
    rows_in = tracked & (age <= P_["missed_frames"])
    # the bearings, updated every step (the kernel works them out when needed: the same bits)
    sx, sy, so = (st["sighting"][:, j::3] for j in range(3))
    pending = ~np.isnan(sx)
    bearing = np.where(pending, wrap(np.arctan2(sy, np.where(pending, sx, 1.0)) - so * dt),
                       st["bearing"])  # fmt: skip
    u_nom = u_prop.copy()
    if F_["recovering"]:
        u_nom = np.clip(u_prop, lo, hi)
        lost_now = slot_mask & ~rows_in
        first = np.where(lost_now[:, 0], 0, 1)
        any_lost = lost_now.any(axis=1)
        b = np.where(st["bearing_known"][np.arange(len(first)), first] != 0,
                     bearing[np.arange(len(first)), first], np.inf)  # fmt: skip
        rate = P_["recovery_turn_rate"]
        turn = np.clip(np.clip(fk.RECOVERY_GAIN * b, -rate, rate), lo[1], hi[1])
        # between its leaders (the other one still gives a row): back up instead of stopping
        idx = np.arange(len(first))
        back = slot_mask[idx, 1 - first] & rows_in[idx, 1 - first]
        speed = np.clip(np.where(back, -fk.RECOVERY_BACK_SPEED, 0.0), lo[0], hi[0])
        u_nom = np.where(any_lost[:, None], np.stack([speed, turn], -1), u_nom)
    # the rows
    x, y, wx, wy = est[..., 0], est[..., 1], est[..., 2], est[..., 3]
    fin = np.isfinite(wx) & np.isfinite(wy)
    wx, wy = np.where(fin, wx, 0.0), np.where(fin, wy, 0.0)
    with np.errstate(invalid="ignore"):
        rows = rows_in & np.isfinite(x) & np.isfinite(y) & (x > 0)
    vvalid = vknown & fin & rows
    r = np.stack([np.where(rows, x, 1.0), np.where(rows, y, 0.0)], -1)
    wv = np.stack([wx, wy], -1)
    h_est = np_barrier_grad(r[..., 0], r[..., 1], cam, k)[0]
    lam = max(0.0, 1 - P_["cbf_rate"] * dt)
    # the robust barrier's target: from the least h where the leader may be now
    h_rob = h_est - np_drop(h_est, r[..., 0], r[..., 1], V_now, cam, k)
    h_rob = np.maximum(h_rob, np.minimum(h_est, 0.0))  # never below h = 0's while inside
    target = np.maximum(0.0, P_["margin"] + lam * (h_rob - P_["margin"]))
    # the proposal clipped to the box: the optimum where it meets the exact condition
    cand = np.clip(u_nom, box[:, :2], box[:, 2:])
    g, _ = np_condition(r, wv, P, V, target, cand, cam, k, dt, P_["robust"])
    g = np.where(rows, g, np.inf).min(axis=1)
    ex_A, ex_b, ex_act = inp["ex_A"], inp["ex_b"], inp["ex_act"]
    lhs = np.einsum("nkc,nc->nk", ex_A, cand) - ex_b
    ok = ~ex_act | (lhs >= -P_["tol"] * (1 + np.abs(ex_A).sum(-1) + np.abs(ex_b)))
    idle = (g >= 0.0) & ok.all(axis=1) if F_["discrete"] else np.zeros(len(g), bool)
    # after the QP: what does not depend on it
    innov = np.hypot(est[..., 4], est[..., 5])
    violated = np.zeros(len(g), bool)
    if F_["observe_camera"]:
        a_m, a_n, hf = cam[:3]
        x2 = r[..., 0] ** 2
        j00, j01, j10 = a_m * r[..., 1] / x2, -a_m / r[..., 0], a_n * hf / x2
        jn = np.sqrt(j00**2 + j01**2 + j10**2)
        gap = st["prev_age"] + 1.0
        e = fk.INNOVATION_CURVATURE * np_unseen(gap, w_innov, True, st["accel"], st["speed"], dt)
        gap = np.where(np.isfinite(gap), gap, 1.0)
        du = np.abs(u_last - st["prev_u"])
        cal = P_["focal_error"] * (du[:, :1] + np.sqrt(2) * np.hypot(r[..., 0], r[..., 1])
                                   * du[:, 1:]) * dt * gap  # fmt: skip
        noise = fk.INNOVATION_SIGMAS * np.sqrt(P_["pixel_variance"]
                                               * ((1 + gap) ** 2 + gap**2 + 1))  # fmt: skip
        with np.errstate(invalid="ignore"):
            violated = (innov > jn * (e + cal) + noise + fk.INNOVATION_FLOOR).any(axis=1)
    new = dict(vel_age=vel_age, prev_age=age.copy(), prev_u=u_last.copy())
    return dict(u_nominal=u_prop, u_nom=u_nom, V=V, V_now=V_now, rows=rows, vvalid=vvalid,
                h_est=h_est, target=target, r=r, wv=wv, idle=idle, g=g, cand=cand, innovation=innov,
                violated=violated, lost=slot_mask & ~rows, coasting=rows & ~measured,
                action_nominal=(2 * (u_prop - lo) / (hi - lo) - 1).astype(np.float32),
                bearing=bearing, state=new)  # fmt: skip


def np_propagate(P, phi, dt, q):
    """``F P F^T + Q`` over one step (``dynamics.propagate_covariance``'s docstring): ``F =
    [[R, R dt], [0, R]]``, ``R = R(-phi)``, ``Q`` white acceleration of variance ``q``."""
    c, s = np.cos(phi), np.sin(phi)
    F = np.zeros(P.shape)
    R = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)
    F[..., :2, :2], F[..., 2:, 2:], F[..., :2, 2:] = R, R, R * dt
    Q = np.zeros((4, 4))
    Q[:2, :2], Q[:2, 2:] = np.eye(2) * q * dt**4 / 4, np.eye(2) * q * dt**3 / 2
    Q[2:, :2], Q[2:, 2:] = Q[:2, 2:], np.eye(2) * q * dt**2
    return F @ P @ np.swapaxes(F, -1, -2) + Q


def rotate(x, y, phi):
    return np.cos(phi) * x + np.sin(phi) * y, -np.sin(phi) * x + np.cos(phi) * y


@np.errstate(all="ignore")
def reference_track(frame, state, P, u_hist, fresh, prm, flags):
    """One tracker frame in numpy (``estimation.LeaderTracker``: the back-projection, the
    relative kinematics' prediction, the two-frame difference (over a gap: its mean velocity)
    with its smoothing or extrapolation, or the Kalman update, then the latency compensation):
    the new state and covariance, and the output blocks ``(est, P, flags)``."""
    T = {name: prm[i] for i, name in enumerate(est_mod.TRACK_PARAMS)}
    delay, kalman = int(flags[est_mod.TI_DELAY]), bool(flags[est_mod.TI_KALMAN])
    a_m, a_n, hf, dt = T["a_m"], T["a_n"], T["feature_height"], np.float64(T["dt"])
    lam, q, var, coast = T["smoothing"], T["accel_var"], T["pixel_var"], T["coast_frames"]
    u_hist = u_hist.copy()
    u_hist[1:] = u_hist[:-1].copy()
    u_hist[0] = np.where(fresh[:, None], 0.0, frame["u_last"])
    vm, wm = u_hist[delay, :, None, 0], u_hist[delay, :, None, 1]
    phi = wm * dt * np.ones((1, 2))
    st = state.copy()
    rx, ry, vx, vy, dx_, dy_, age, count, vv = (st[..., j] for j in range(9))
    vv = vv != 0
    pm, pn = frame["pixel"][..., 0], frame["pixel"][..., 1]
    mx = np.where(pn < 0, -a_n * hf / pn, 0.0)
    my = np.where(pn < 0, -pm * mx / a_m, 0.0)
    seen = frame["seen"] & (pn < 0) & np.isfinite(mx) & np.isfinite(my) & frame["slot_mask"]
    alive = (age < np.inf) & ~fresh[:, None]
    px, py = np_predict(rx, ry, vx, vy, vm, wm, dt)
    qx, qy = rotate(vx, vy, phi)
    dqx, dqy = rotate(dx_, dy_, phi)
    innov = np.full(age.shape + (2,), np.nan)
    pred = seen & alive & vv
    front = px > MIN_DEPTH
    im = np.where(front, -a_m * py / px - pm, np.inf)
    iN = np.where(front, -a_n * hf / px - pn, np.inf)
    innov[pred] = np.stack([im, iN], -1)[pred]
    Pp = np_propagate(P, phi, dt, q)
    dx_dn = mx * mx / (a_n * hf)
    dy_dm, dy_dn = -mx / a_m, -pm / a_m * dx_dn
    Rz = np.zeros(age.shape + (2, 2))
    Rz[..., 0, 0], Rz[..., 1, 1] = var * dx_dn**2, var * (dy_dm**2 + dy_dn**2)
    Rz[..., 0, 1] = Rz[..., 1, 0] = var * dx_dn * dy_dn
    prior = np.zeros(P.shape)
    prior[..., :2, :2] = Rz
    prior[..., 2, 2] = prior[..., 3, 3] = VEL_PRIOR_STD**2
    if kalman:
        upd, first = seen & alive, seen & ~alive
        S = Pp[..., :2, :2] + Rz
        K = Pp[..., :, :2] @ np.linalg.inv(np.where(upd[..., None, None], S, np.eye(2)))
        e = np.stack([mx - px, my - py], -1)
        xk = np.stack([px, py, qx, qy], -1) + (K @ e[..., None])[..., 0]
        Pk = Pp - K @ Pp[..., :2, :]
        nr = np.where(upd[..., None], xk, np.stack([px, py, qx, qy], -1))
        nr = np.where(first[..., None], np.stack([mx, my, 0 * mx, 0 * mx], -1), nr)
        Pn = np.where(upd[..., None, None], Pk, np.where(first[..., None, None], prior, Pp))
        nd = np.stack([dqx, dqy], -1)
        valid = alive & (count + seen >= 2)
    else:
        both = seen & alive  # this detection and the track's last, g frames apart
        coasting = alive & ~both
        g = np.where(both, age + 1.0, 1.0)
        # the leader's world velocity from its two positions and the follower's motion (the
        # inverse of the prediction, Sec. 3.2)
        ddx, ddy, c_, s_ = np_step_terms(vm, wm, dt)
        ex = np.cos(phi) * mx - np.sin(phi) * my + ddx - rx
        ey = np.sin(phi) * mx + np.cos(phi) * my + ddy - ry
        wx, wy = rotate(ex, ey, phi)
        wx, wy = wx / dt, wy / dt
        # after a gap: the mean velocity over it, the old estimate plus the coasted track's miss
        # over the gap's length (``estimation.gap_velocity_point``)
        gap = both & (age > 0.0)
        wx = np.where(gap, qx + (mx - px) / (g * dt), wx)
        wy = np.where(gap, qy + (my - py) / (g * dt), wy)
        nd = np.where(both[..., None], np.stack([wx, wy], -1), np.stack([dqx, dqy], -1))
        if lam > 0:
            wx = np.where(vv, lam * qx + (1 - lam) * wx, wx)
            wy = np.where(vv, lam * qy + (1 - lam) * wy, wy)
        elif lam < 0:  # EXTRAPOLATE
            wx, wy = np.where(vv, 2 * wx - dqx, wx), np.where(vv, 2 * wy - dqy, wy)
        nv = np.where(both[..., None], np.stack([wx, wy], -1),
                      np.where(coasting[..., None], np.stack([qx, qy], -1), 0.0))  # fmt: skip
        pos = np.where(seen[..., None], np.stack([mx, my], -1), np.stack([px, py], -1))
        nr = np.concatenate([pos, nv], -1)
        gdt = (g * dt)[..., None, None]
        dcov = np.concatenate([np.concatenate([Rz, Rz / gdt], -1),
                               np.concatenate([Rz / gdt, 2 * Rz / gdt**2], -1)], -2)  # fmt: skip
        Pn = np.where(seen[..., None, None], np.where(both[..., None, None], dcov, prior), Pp)
        valid = both | (coasting & vv)
    # the velocity projected onto the contract's speed disc, its covariance's velocity block
    # scaled to a trace of at most (2 vmax)^2 (``estimation.bound_speed_point``)
    vmax = st[..., est_mod.TS_VMAX]
    speed = np.hypot(nr[..., 2], nr[..., 3])
    nr[..., 2:] *= np.where(speed**2 > vmax**2, vmax / speed, 1.0)[..., None]
    tr = Pn[..., 2, 2] + Pn[..., 3, 3]
    d = np.ones(Pn.shape[:-1])
    d[..., 2:] = np.where(tr > 4 * vmax**2, 2 * vmax / np.sqrt(tr), 1.0)[..., None]
    Pn = d[..., :, None] * Pn * d[..., None, :]
    a = np.where(seen, 0.0, age + 1.0)
    tracked = (a < np.inf) & (a <= coast)
    keep = tracked[..., None]
    st[..., 0:4] = np.where(keep, nr, 0.0)
    st[..., 4:6] = np.where(keep, nd, 0.0)
    st[..., 6] = np.where(tracked, a, np.inf)
    st[..., 7] = np.where(tracked, count + seen, 0.0)
    st[..., 8] = valid & tracked
    Pnew = np.where(keep[..., None], 0.5 * (Pn + np.swapaxes(Pn, -1, -2)), 0.0)
    r_x, r_y, w_x, w_y, Pc = st[..., 0], st[..., 1], st[..., 2], st[..., 3], Pnew
    for j in range(delay - 1, -1, -1):  # latency: carried to now with the own inputs since
        v, w = u_hist[j, :, None, 0], u_hist[j, :, None, 1]
        nx, ny = np_predict(r_x, r_y, w_x, w_y, v, w, dt)
        r_x, r_y = np.where(tracked, nx, r_x), np.where(tracked, ny, r_y)
        w_x, w_y = rotate(w_x, w_y, w * dt)
        Pc = np_propagate(Pc, w * dt * np.ones((1, 2)), dt, q)
    out = np.stack([r_x, r_y, w_x, w_y, innov[..., 0], innov[..., 1], st[..., 6]], -1)
    fl = np.stack([seen, tracked, valid & tracked], -1)
    return st, Pnew, u_hist, (out, Pc, fl)


def capture_tracker(scenario: str, B: int, steps: int, overrides):
    """The tracker kernel's inputs before and outputs after each step of a seeded run."""
    caps = []
    kernel = est_mod.track_kernel

    def run(*args):
        before = [a.copy() if isinstance(a, np.ndarray) else a for a in args]
        kernel(*args)
        caps.append((before, [a.copy() if isinstance(a, np.ndarray) else a for a in args]))

    est_mod.track_kernel = run
    try:
        env = BatchedSafetyShield(BatchedFormationEnv(scenario, B, overrides=overrides))
        env.reset(seed=1)
        rng = np.random.default_rng(1)
        for _ in range(steps):
            env.step(rng.uniform(-1, 1, (B, env.n_followers, 2)))
    finally:
        est_mod.track_kernel = kernel
    return caps


@pytest.mark.parametrize("overrides", [
    NOISE, {**NOISE, "estimator.method": "kalman"}, {**NOISE, "estimator.smoothing": 0.3},
    {**NOISE, "estimator.method": "extrapolate", "noise.delay_frames": 2},
])  # fmt: skip
def test_the_compiled_tracker_matches_the_numpy_reference(overrides):
    caps = capture_tracker("paper_triangle", 16, 25, overrides)
    for before, after in caps:
        pixel, seen, slot_mask, u_last, state, P, u_hist, fresh, prm, flags = before[:10]
        frame = dict(pixel=pixel, seen=seen, slot_mask=slot_mask, u_last=u_last)
        st, Pn, uh, (out, Pc, fl) = reference_track(frame, state, P, u_hist, fresh, prm, flags)
        got_state, got_P, got_uh = after[4], after[5], after[6]
        got_out, got_Pc, got_fl = after[10], after[11], after[12]

        def close(x, y, what):
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-9, equal_nan=True, err_msg=what)

        close(got_state, st, "state")
        close(got_P, Pn, "covariance")
        close(got_uh, uh, "input history")
        close(got_out, out, "estimates")
        close(got_Pc, Pc, "covariance now")
        np.testing.assert_array_equal(got_fl, fl, "flags")
    assert len(caps) == 25 and sum(int(b[1].sum()) for b, _ in caps) > 16 * 25  # detections


# ----------------------------------------------------------------------------- captures
def capture(scenario: str, B: int, steps: int, overrides=None, shield=None, seed: int = 0):
    """The exact filter kernel's inputs and outputs at every step of a seeded shielded run
    with random actions: ``[(kernel, args, out, state_after)]``."""
    caps = []
    pick = flt_mod.filter_kernel

    def grab(extra):
        kernel = pick(extra)

        def run(*args):
            before = [a.copy() if isinstance(a, np.ndarray) else a for a in args]
            kernel(*args)
            caps.append((kernel, before, args[-2].copy(), args[-4].copy()))

        return run

    flt_mod.filter_kernel = grab
    try:
        env = BatchedSafetyShield(BatchedFormationEnv(scenario, B, overrides=overrides or {}),
                                  **(shield or {}))  # fmt: skip
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        for _ in range(steps):
            env.step(rng.uniform(-1.2, 1.2, (B, env.n_followers, 2)))
    finally:
        flt_mod.filter_kernel = pick
    return caps


ARGS = ("est", "tfl", "P", "slot_mask", "u_last", "action", "box", "ex_A", "ex_b", "ex_act",
        "ex_yield", "prm", "flags", "state", "work", "out")  # fmt: skip
PRM, FLAGS, STATE, WORK, OUT = (ARGS.index(k) for k in ("prm", "flags", "state", "work", "out"))


def perturb(args: list, rng: np.random.Generator) -> list:
    """The captured inputs with edge cases mixed in at random: non-finite and behind-the-camera
    estimates, tracks dropped or aged past the contract, non-finite innovations, actions
    beyond [-1, 1], bearings pending or unknown."""
    a = [x.copy() if isinstance(x, np.ndarray) else x for x in args]
    est, tfl, action, state = a[0], a[1], a[5], a[STATE]
    n = est.shape[0]
    pick = rng.random((n, 2)) < 0.05
    est[..., 2][pick] = np.nan  # a broken velocity
    pick = rng.random((n, 2)) < 0.05
    est[..., 0][pick] = rng.choice([-0.5, 0.0, np.inf, np.nan], pick.sum())  # x behind or broken
    pick = rng.random((n, 2)) < 0.05
    est[..., 6][pick] = rng.choice([3.0, 9.0, np.inf], pick.sum())  # a gap, beyond the contract
    pick = rng.random((n, 2)) < 0.05
    est[..., 4][pick] = rng.choice([np.inf, np.nan, 40.0], pick.sum())  # innovations
    tfl[rng.random(tfl.shape) < 0.05] ^= True
    action[:] = rng.uniform(-1.5, 1.5, action.shape)
    sight_x = state[:, fk.S_SIGHTING : fk.S_SIGHTING + 6 : 3]  # x NaN: no detection pending
    sight_x[rng.random((n, 2)) < 0.2] = np.nan
    known = state[:, fk.S_BEARING_KNOWN : fk.S_BEARING_KNOWN + 2]
    known[rng.random((n, 2)) < 0.2] = 0.0
    return a


def slot(block: np.ndarray, at: int, width: int = 2) -> np.ndarray:
    return block[:, at : at + width]


def check(kernel, args: list) -> int:
    """Run ``kernel`` on ``args`` (copies) and compare with the reference; the number of
    follower-steps compared."""
    a = [x.copy() if isinstance(x, np.ndarray) else x for x in args[: len(ARGS)]]
    inp = dict(zip(ARGS, a, strict=True))
    prm, flags, state0 = inp["prm"], inp["flags"], args[STATE].copy()
    ref = reference_filter(inp, prm, flags, state0)
    with np.errstate(all="ignore"):
        kernel(*a, 1)  # one chunk: the serial span
    out, state, work = a[OUT], a[STATE], a[WORK]
    o, o32, ob = out.view(np.float64), out.view(np.float32), out.view(np.bool_)
    status = out.view(np.int8)[:, fk.O_STATUS]
    eq = np.testing.assert_array_equal

    def close(x, y, what, rtol=1e-12):
        np.testing.assert_allclose(x, y, rtol=rtol, atol=1e-12, equal_nan=True, err_msg=what)

    eq(slot(ob, fk.O_ROWS), ref["rows"], "rows")
    eq(slot(ob, fk.O_VVALID), ref["vvalid"], "velocity_valid")
    eq(slot(ob, fk.O_LOST), ref["lost"], "lost")
    eq(slot(ob, fk.O_COASTING), ref["coasting"], "coasting")
    close(slot(o, fk.O_U_NOMINAL), ref["u_nominal"], "u_nominal")
    close(slot(work, fk.W_U_NOM), ref["u_nom"], "the QP's proposal (recovery)")
    close(slot(work, fk.W_V), ref["V"], "V")
    close(slot(work, fk.W_V_NOW), ref["V_now"], "V now")
    close(slot(work, fk.W_TARGET), ref["target"], "target", 1e-9)
    # a leader estimated inside keeps a target above the accepted miss ftol: an accepted step
    # still ends with h > 0 (the robust barrier's target, issue 23)
    inside = ref["rows"] & (ref["h_est"] >= 0.0)
    floor = prm[fk.P_MARGIN] * min(1.0, prm[fk.P_CBF_RATE] * prm[fk.P_DT])
    assert (slot(work, fk.W_TARGET)[inside] >= floor * (1 - 1e-12)).all()
    assert floor > prm[fk.P_FTOL] or not inside.any()
    close(slot(o, fk.O_H_EST), np.where(ref["rows"], ref["h_est"], 0.0), "barrier_est", 1e-9)
    close(slot(o, fk.O_INNOV), ref["innovation"], "innovation")
    eq(ob[:, fk.O_VIOLATED], ref["violated"], "assumption_violated")
    close(slot(o32, fk.O_ACTION_NOMINAL), ref["action_nominal"], "action_nominal", 1e-6)
    for name in ("vel_age", "prev_age", "prev_u"):
        close(slot(state, getattr(fk, f"S_{name.upper()}")), ref["state"][name], name)
    # the bearings: worked out on demand in the kernel, every step here
    fk.settle_bearings(state, prm[fk.P_DT])
    rows = ref["rows"]
    turned = wrap(ref["bearing"] - o[:, fk.O_U_SAFE + 1, None] * prm[fk.P_DT])
    seen_b = np.arctan2(ref["r"][..., 1], ref["r"][..., 0])  # a row's own detection
    want = np.where(rows, wrap(seen_b - o[:, fk.O_U_SAFE + 1, None] * prm[fk.P_DT]), turned)
    close(slot(state, fk.S_BEARING), want, "bearing", 1e-9)
    # the input: within its box, the proposal itself where that meets the exact condition
    u = slot(o, fk.O_U_SAFE)
    box = inp["box"]
    assert (u >= box[:, :2] - 1e-12).all() and (u <= box[:, 2:] + 1e-12).all()
    idle = ref["idle"] & (ref["g"] >= 1e-9)  # clear of the rounding between the two
    eq(u[idle], ref["cand"][idle], "u_safe of the idle followers")
    assert (status[idle] != 1).all()
    assert (slot(o, fk.O_SLACK)[idle] == 0).all()
    if flags[fk.F_DISCRETE]:
        # on a feasible status the exact condition holds within ftol at the input applied, and
        # the predicted barrier is the exact one there
        cam = tuple(prm[fk.P_A_M : fk.P_B + 1])
        g, hp = np_condition(ref["r"], ref["wv"], inp["P"], ref["V"], ref["target"], u, cam,
                             int(flags[fk.F_K]), prm[fk.P_DT], prm[fk.P_ROBUST])  # fmt: skip
        close(slot(o, fk.O_H_PRED), np.where(rows, hp, 0.0), "barrier_pred", 1e-9)
        feasible = (status == 0) | (status == 3) | (status == 4)
        gmin = np.where(rows, g, np.inf).min(axis=1)
        assert (gmin[feasible] >= -prm[fk.P_FTOL] - 1e-9).all()
    # what follows from the input
    lo, hi = prm[[fk.P_LBX, fk.P_LBY]], prm[[fk.P_UBX, fk.P_UBY]]
    close(slot(o32, fk.O_ACTION), np.clip(2 * (u - lo) / (hi - lo) - 1, -1, 1).astype(np.float32),
          "action", 1e-6)  # fmt: skip
    base = ref["u_nominal"] if flags[fk.F_RECOVERING] else ref["u_nom"]
    close(o[:, fk.O_DELTA], np.hypot(*(u - base).T), "delta", 1e-9)
    active = (o[:, fk.O_DELTA] > fk.ACTED) | ((status != 0) & (status != 3))
    eq(ob[:, fk.O_ACTIVE], active, "active")
    return len(u)


CASES = [
    ("paper_triangle", {}, {}),
    ("paper_triangle", NOISE, {}),
    ("paper_triangle", {**NOISE, "estimator.method": "kalman"}, {}),
    ("dense10", NOISE, {}),  # extra (collision) rows: the many-row kernel
    ("v5", NOISE, {"recovery": False}),
    ("paper_triangle", NOISE, {"observe": "ground_truth"}),
]


@pytest.mark.parametrize("scenario, overrides, shield", CASES)
def test_the_compiled_filter_matches_the_numpy_reference(scenario, overrides, shield):
    caps = capture(scenario, 16, 30, overrides, shield)
    rng = np.random.default_rng(7)
    compared = idle = 0
    for kernel, args, _, _ in caps[5:]:
        compared += check(kernel, args)
        compared += check(kernel, perturb(args, rng))
        inp = dict(zip(ARGS, args[: len(ARGS)], strict=True))
        idle += int(reference_filter(inp, args[PRM], args[FLAGS], args[STATE])["idle"].sum())
    assert compared >= 16 * 2 * 25  # every follower-step of 25 steps, as captured and perturbed
    assert 0 < idle < compared // 2  # both paths covered: idle followers and corrected ones
