"""The safety filter's compiled kernels (``safety.filter``) and the bundles they take.

One follower's filter in three steps, each a scalar function over the batch arrays at index
``i`` (indexing, not views: views cost reference counting). The exact path fuses them with the
compiled QP in one parallel kernel; the qpsolvers path runs the same steps as batch kernels
around a Python QP call. The kernels take four named bundles, not positional lists:
``FilterParams`` (bound once when the filter is built), ``FilterInputs`` (one call's
estimates and proposals), ``FilterWork`` (per-follower working state: r, wv the leader
positions/velocities, act the rows, target the discrete condition's bound, best the safest
point seen (g, anchor)) and ``FilterOutputs``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from safety.barrier import (
    barrier_grad_point,
    continuous_row_point,
    discrete_condition_terms,
    discrete_row_terms,
    discrete_target_point,
)
from safety.qp_kernel import qp_point, workspace
from visform_env.camera import CameraParams
from visform_env.dynamics import input_to_action_point, step_terms
from visform_env.jit import njit, prange


class FilterParams(NamedTuple):
    """What the kernels read that is fixed when the filter is built. Names follow
    ``[shield]``; ``follower_leader_var`` ``(n, 2)`` is ``(1.5 follower_leader_accel dt^2)^2``
    on the slots whose leader is itself a follower (0 elsewhere, and with ``observe =
    "ground_truth"``), ``box`` the input bounds ``(v_min, omega_min, v_max, omega_max)``,
    ``tol`` the QP's row loosening and ``ftol`` the accepted miss of the exact condition."""

    cam: CameraParams
    k: int
    dt: float
    cbf_rate: float
    margin: float
    robust: float
    discrete: bool
    iterations: int
    slack_weight: float
    tol: float
    ftol: float
    box: tuple[float, float, float, float]
    follower_leader_var: np.ndarray


class FilterInputs(NamedTuple):
    """One call: per follower ``(n, ...)`` the estimates and the proposal."""

    rel: np.ndarray  # (n, 2, 2) leader positions in F_i
    vel: np.ndarray  # (n, 2, 2) leader velocities in F_i
    cov: np.ndarray  # (n, 2, 4, 4) covariance of (r, w)
    rows: np.ndarray  # (n, 2) a row is wanted for this slot
    vel_valid: np.ndarray  # (n, 2)
    u_nom: np.ndarray  # (n, 2) proposed (v, omega)
    u_last: np.ndarray  # (n, 2) last applied (v, omega)


class FilterWork(NamedTuple):
    """Working state per follower, reused between calls (``act`` is reported as ``rows``)."""

    r: np.ndarray  # (n, 2, 2)
    wv: np.ndarray  # (n, 2, 2)
    act: np.ndarray  # (n, 2) bool
    target: np.ndarray  # (n, 2)
    A: np.ndarray  # (n, 2, 2)
    rhs: np.ndarray  # (n, 2)
    hp: np.ndarray  # (n, 2) predicted barrier
    best: np.ndarray  # (n, 3)


class FilterOutputs(NamedTuple):
    u: np.ndarray  # (n, 2) safe (v, omega)
    status: np.ndarray  # (n,) int8
    slack: np.ndarray  # (n, 2)
    h_est: np.ndarray  # (n, 2)
    h_pred: np.ndarray  # (n, 2)
    vvalid: np.ndarray  # (n, 2) bool
    action: np.ndarray  # (n, 2) float32 normalised safe action
    delta: np.ndarray  # (n,)


@njit(inline="always")
def _setup_one(i, inp, prm, wk, out):
    """Sanitise the estimates, evaluate h and the discrete targets; start at the last input."""
    c, box = prm.cam, prm.box
    for s in range(2):
        x, y = inp.rel[i, s, 0], inp.rel[i, s, 1]
        wx, wy = inp.vel[i, s, 0], inp.vel[i, s, 1]
        fin = math.isfinite(wx) and math.isfinite(wy)
        if not fin:  # a broken estimate: assume a still leader, and report it
            wx = wy = 0.0
        # a row needs a finite point in front of the camera
        ok = inp.rows[i, s] and math.isfinite(x) and math.isfinite(y) and x > 0.0
        wk.act[i, s] = ok
        out.vvalid[i, s] = inp.vel_valid[i, s] and fin and ok
        if not ok:  # a placeholder in front of the camera keeps the row maths finite
            x, y = 1.0, 0.0
        wk.r[i, s, 0], wk.r[i, s, 1], wk.wv[i, s, 0], wk.wv[i, s, 1] = x, y, wx, wy
        out.h_est[i, s] = barrier_grad_point(x, y, c.a_m, c.a_n, c.feature_height, c.a, c.b,
                                             prm.k)[0]  # fmt: skip
        wk.target[i, s] = discrete_target_point(out.h_est[i, s], prm.cbf_rate, prm.dt, prm.margin)
    u, best = out.u, wk.best
    u[i, 0] = min(max(inp.u_last[i, 0], box[0]), box[2])
    u[i, 1] = min(max(inp.u_last[i, 1], box[1]), box[3])
    best[i, 0], best[i, 1], best[i, 2] = -math.inf, u[i, 0], u[i, 1]


@njit(inline="always")
def _linearise_one(i, inp, prm, wk, u):
    """The discrete condition's rows linearised at ``u[i]``; returns the exact condition there
    (at its linearisation point a row is exact) and keeps the best point in ``best``."""
    c, r, wv, best = prm.cam, wk.r, wk.wv, wk.best
    ux, uy = u[i, 0], u[i, 1]
    T = step_terms(ux, uy, prm.dt)  # shared by both rows
    g = math.inf
    for s in range(2):
        wk.A[i, s, 0], wk.A[i, s, 1], wk.rhs[i, s], wk.hp[i, s] = discrete_row_terms(
            r[i, s, 0], r[i, s, 1], wv[i, s, 0], wv[i, s, 1], ux, uy, wk.target[i, s], c.a_m,
            c.a_n, c.feature_height, c.a, c.b, prm.k, prm.dt, inp.cov[i, s],
            prm.follower_leader_var[i, s], prm.robust, T,
        )  # fmt: skip
        if wk.act[i, s]:
            g = min(g, wk.A[i, s, 0] * ux + wk.A[i, s, 1] * uy - wk.rhs[i, s])
    if g > best[i, 0]:
        best[i, 0], best[i, 1], best[i, 2] = g, ux, uy
    return g


@njit
def _condition_one(i, inp, prm, wk, ux, uy):
    """The exact one-step condition at ``u`` (least over the rows; ``inf`` without any);
    writes the predicted barriers into ``hp[i]``."""
    c, r, wv = prm.cam, wk.r, wk.wv
    g = math.inf
    T = step_terms(ux, uy, prm.dt)
    for s in range(2):
        gs, wk.hp[i, s] = discrete_condition_terms(
            r[i, s, 0], r[i, s, 1], wv[i, s, 0], wv[i, s, 1], wk.target[i, s], c.a_m, c.a_n,
            c.feature_height, c.a, c.b, prm.k, prm.dt, inp.cov[i, s],
            prm.follower_leader_var[i, s], prm.robust, T,
        )  # fmt: skip
        if wk.act[i, s]:
            g = min(g, gs)
    return g


@njit
def _safeguard_one(i, inp, prm, wk, out, g, st):
    """After the linearisations: if the solution misses the exact condition by more than
    ``ftol`` (the condition curves strongly near the image border and the linearisations did
    not converge onto it), back off along the segment towards the safest point linearised at,
    by bisection, to the nearest point where it holds; if no such point was seen keep the
    least violating one and report the step as relaxed. Returns the status."""
    if not (g < -prm.ftol and st == 0):
        return st
    u, best = out.u, wk.best
    ux, uy = u[i, 0], u[i, 1]
    bx, by = best[i, 1], best[i, 2]
    if best[i, 0] >= 0.0:
        lo, hi = 0.0, 1.0  # fraction of the way from u to the anchor
        for _ in range(16):  # to 1.5e-5 of the segment
            mid = 0.5 * (lo + hi)
            vx, vy = ux + mid * (bx - ux), uy + mid * (by - uy)
            if _condition_one(i, inp, prm, wk, vx, vy) >= 0.0:
                hi = mid
            else:
                lo = mid
        ux, uy = ux + hi * (bx - ux), uy + hi * (by - uy)
    else:
        ux, uy, st = bx, by, 1
    u[i, 0], u[i, 1] = ux, uy
    _condition_one(i, inp, prm, wk, ux, uy)
    c, r, wv = prm.cam, wk.r, wk.wv
    T = step_terms(ux, uy, prm.dt)
    for s in range(2):  # the reported slack: the exact condition's violation
        out.slack[i, s] = 0.0
        if st == 1 and wk.act[i, s]:
            out.slack[i, s] = max(0.0, -discrete_condition_terms(
                r[i, s, 0], r[i, s, 1], wv[i, s, 0], wv[i, s, 1], wk.target[i, s], c.a_m, c.a_n,
                c.feature_height, c.a, c.b, prm.k, prm.dt, inp.cov[i, s],
                prm.follower_leader_var[i, s], prm.robust, T)[0])  # fmt: skip
    return st


@njit(inline="always")
def _finish_one(i, inp, prm, wk, out, st):
    """Outputs of one follower: status, correction, the normalised action, masked reports."""
    u, u_nom, box = out.u, inp.u_nom, prm.box
    ux, uy = u[i, 0], u[i, 1]
    out.status[i] = st
    out.delta[i] = math.sqrt((ux - u_nom[i, 0]) ** 2 + (uy - u_nom[i, 1]) ** 2)
    # the normalised action the env applies (the inverse of its rescaling)
    out.action[i, 0] = min(max(input_to_action_point(ux, box[0], box[2]), -1.0), 1.0)
    out.action[i, 1] = min(max(input_to_action_point(uy, box[1], box[3]), -1.0), 1.0)
    for s in range(2):
        out.h_pred[i, s] = wk.hp[i, s] if wk.act[i, s] else 0.0
        if not wk.act[i, s]:
            out.slack[i, s] = 0.0
            out.h_est[i, s] = 0.0


@njit(inline="always")
def continuous_row_one(i, s, prm, wk):
    """eq. (13) as written for slot ``s`` of follower ``i``: ``(A0, A1, b, h)``."""
    c, r, wv = prm.cam, wk.r, wk.wv
    return continuous_row_point(r[i, s, 0], r[i, s, 1], wv[i, s, 0], wv[i, s, 1], c.a_m, c.a_n,
                                c.feature_height, c.a, c.b, prm.k, prm.cbf_rate,
                                prm.margin)  # fmt: skip


@njit
def filter_kernel(inp, prm, wk, out, nchunks):
    """eq. (13) for N followers with the exact QP, all steps fused; see ``SafetyFilter``.

    Followers are independent and split into ``nchunks`` chunks over the cores. Numba's
    parallel loops take only numbers and arrays (a bundle passed into one is refused, or worse),
    so this is the one place the bundles are taken apart: ``_filter_parallel`` receives their
    fields and rebuilds them per chunk."""
    c = prm.cam
    _filter_parallel(
        inp.rel, inp.vel, inp.cov, inp.rows, inp.vel_valid, inp.u_nom, inp.u_last,
        c.a_m, c.a_n, c.feature_height, c.a, c.b, prm.k, prm.dt, prm.cbf_rate, prm.margin,
        prm.robust, prm.discrete, prm.iterations, prm.slack_weight, prm.tol, prm.ftol,
        prm.box[0], prm.box[1], prm.box[2], prm.box[3], prm.follower_leader_var,
        wk.r, wk.wv, wk.act, wk.target, wk.A, wk.rhs, wk.hp, wk.best,
        out.u, out.status, out.slack, out.h_est, out.h_pred, out.vvalid, out.action, out.delta,
        nchunks,
    )  # fmt: skip


@njit(parallel=True)
def _filter_parallel(rel, vel, cov, rows, vel_valid, u_nom, u_last,
                     a_m, a_n, hf, a, b, k, dt, cbf_rate, margin, robust, discrete, iterations,
                     slack_weight, tol, ftol, lbx, lby, ubx, uby, follower_leader_var,
                     r, wv, act, target, A, rhs, hp, best,
                     u, status, slack, h_est, h_pred, vvalid, action, delta, nchunks):  # fmt: skip
    n = u_nom.shape[0]
    for chunk in prange(nchunks):
        inp = FilterInputs(rel, vel, cov, rows, vel_valid, u_nom, u_last)
        prm = FilterParams(CameraParams(a_m, a_n, hf, a, b), k, dt, cbf_rate, margin, robust,
                           discrete, iterations, slack_weight, tol, ftol, (lbx, lby, ubx, uby),
                           follower_leader_var)  # fmt: skip
        wk = FilterWork(r, wv, act, target, A, rhs, hp, best)
        out = FilterOutputs(u, status, slack, h_est, h_pred, vvalid, action, delta)
        _filter_chunk(chunk * n // nchunks, (chunk + 1) * n // nchunks, inp, prm, wk, out)


@njit
def _filter_chunk(lo, hi, inp, prm, wk, out):
    """Followers ``lo`` to ``hi - 1``."""
    lbx, lby, ubx, uby = prm.box[0], prm.box[1], prm.box[2], prm.box[3]
    w, tol, discrete, u = prm.slack_weight, prm.tol, prm.discrete, out.u
    Ai, bi, ai, si = np.empty((2, 2)), np.empty(2), np.empty(2, np.bool_), np.empty(2)
    work = workspace(2)
    for i in range(lo, hi):
        _setup_one(i, inp, prm, wk, out)
        un, wn = inp.u_nom[i, 0], inp.u_nom[i, 1]
        for s in range(2):
            ai[s] = wk.act[i, s]
        st = 0
        if not discrete:
            for s in range(2):
                Ai[s, 0], Ai[s, 1], bi[s], _ = continuous_row_one(i, s, prm, wk)
            u[i, 0], u[i, 1], st = qp_point(un, wn, Ai, bi, ai, lbx, lby, ubx, uby, w, tol,
                                            si, work)  # fmt: skip
            wk.hp[i, 0] = wk.hp[i, 1] = 0.0
        else:
            # the nominal itself meets the exact condition (the shield is idle): it is the
            # optimum, no QP needed
            cx, cy = min(max(un, lbx), ubx), min(max(wn, lby), uby)
            g = _condition_one(i, inp, prm, wk, cx, cy)
            if g >= 0.0:
                u[i, 0], u[i, 1] = cx, cy
                si[0] = si[1] = 0.0
                iters = -1
            else:
                iters = prm.iterations
            for it in range(iters + 1):  # sequential linearisation of the condition
                g = _linearise_one(i, inp, prm, wk, u)
                # done once a QP solution meets the exact condition, when the QP had to
                # relax, or when the budget is spent; g is then the condition at u
                if (it > 0 and (g >= -prm.ftol or st != 0)) or it == iters:
                    break
                for s in range(2):
                    Ai[s, 0], Ai[s, 1], bi[s] = wk.A[i, s, 0], wk.A[i, s, 1], wk.rhs[i, s]
                nux, nuy, st = qp_point(un, wn, Ai, bi, ai, lbx, lby, ubx, uby, w, tol, si,
                                        work)  # fmt: skip
                if nux == u[i, 0] and nuy == u[i, 1]:  # linearised at its own solution
                    break
                u[i, 0], u[i, 1] = nux, nuy
        for s in range(2):
            out.slack[i, s] = si[s]
        if discrete:
            st = _safeguard_one(i, inp, prm, wk, out, g, st)
        _finish_one(i, inp, prm, wk, out, st)


# --------------------------------------------------------------------------- the qpsolvers path


@njit
def setup_many(inp, prm, wk, out):
    for i in range(inp.rel.shape[0]):
        _setup_one(i, inp, prm, wk, out)


@njit
def linearise_many(idx, inp, prm, wk, out, g):
    for i in idx:
        g[i] = _linearise_one(i, inp, prm, wk, out.u)


@njit
def condition_many(inp, prm, wk, u, g):
    for i in range(u.shape[0]):
        g[i] = _condition_one(i, inp, prm, wk, u[i, 0], u[i, 1])


@njit
def continuous_rows_many(prm, wk):
    for i in range(wk.r.shape[0]):
        for s in range(2):
            wk.A[i, s, 0], wk.A[i, s, 1], wk.rhs[i, s], _ = continuous_row_one(i, s, prm, wk)


@njit
def safeguard_finish_many(inp, prm, wk, out, g, st):
    for i in range(out.u.shape[0]):
        s_i = st[i]
        if prm.discrete:
            s_i = _safeguard_one(i, inp, prm, wk, out, g[i], s_i)
        _finish_one(i, inp, prm, wk, out, s_i)
