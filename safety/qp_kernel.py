"""The exact CBF-QP of eq. (13) for one follower, compiled: the kernel behind ``safety.qp``.

``qp_point`` solves ``min ||u - u_nom||^2 s.t. A u >= b (active rows), lb <= u <= ub`` for two
inputs and a few rows exactly, with the infeasibility policy of ``safety.qp`` (rows loosened by
``tol``, then softened with a slack of weight ``slack_weight``, bounds always hard). See the
module docstring of ``safety.qp`` for the algorithm; this is its only implementation.
"""

from __future__ import annotations

import math

import numpy as np

from visform_env.jit import njit

OPTIMAL, RELAXED, INVALID = 0, 1, 2
# A row whose normal is shorter than this has no line: it holds iff b <= 0 (before loosening).
DEGENERATE_ROW_NORM = 1e-12
# |sin| of the angle between two unit normals below which the rows count as parallel.
PARALLEL_SIN = 1e-12
# A unit direction component below this does not move that coordinate along the box.
FLAT_DIRECTION = 1e-12
# A row holds at a candidate up to this rounding slack (relative to its offset and the box).
ROUNDING_SLACK = 1e-12
# Stand-in for an infinite line parameter; finite so no inf - inf can appear.
BIG = 1e300
# Inputs beyond this magnitude would overflow the arithmetic and count as non-finite.
MAX_MAGNITUDE = 1e100


@njit(inline="always")
def _segment_interval(q, d, centre, half):
    """Interval of s with |q + s d - centre| <= half, for one coordinate."""
    if abs(d) < FLAT_DIRECTION:  # the coordinate does not move along the line
        return (-BIG, BIG) if abs(centre - q) <= half else (BIG, -BIG)
    inv = 1.0 / d
    mid = (centre - q) * inv
    rad = half * abs(inv)
    return mid - rad, mid + rad


@njit(inline="always")
def hard_qp(u0x, u0y, work, m, lbx, lby, ubx, uby, loosen):
    """Exact hard QP by candidate enumeration, every row loosened by the distance ``loosen``;
    returns ``(ux, uy, feasible)``. Rows 0-2 of ``work`` hold the rows' ``a_x, a_y, b``; rows
    3-9 are scratch. (Plain indexing, no array views: views cost reference counting.)"""
    cx, cy = 0.5 * (lbx + ubx), 0.5 * (lby + uby)
    hx, hy = 0.5 * (ubx - lbx), 0.5 * (uby - lby)
    scale = abs(cx) + abs(cy) + hx + hy
    for j in range(m):  # unit normals: row j reads n_j . u >= c_j (a distance)
        nrm = math.sqrt(work[0, j] * work[0, j] + work[1, j] * work[1, j])
        ok = nrm > DEGENERATE_ROW_NORM
        work[7, j] = 1.0 if ok else 0.0
        inv = 1.0 / nrm if ok else 1.0
        work[5, j] = work[2, j] * inv - loosen  # degenerate rows: 0 >= b_j - loosen
        work[6, j] = -ROUNDING_SLACK * (1.0 + abs(work[5, j]) + scale)  # a row holds up to rounding
        inv = inv if ok else 0.0
        work[3, j], work[4, j] = work[0, j] * inv, work[1, j] * inv
    # costs relative to the box centre stay exact to rounding when u_nom is far away
    kx, ky = cx - 2.0 * u0x, cy - 2.0 * u0y

    bx, by = min(max(u0x, lbx), ubx), min(max(u0y, lby), uby)  # no row active
    feasible = True
    for j in range(m):
        feasible = feasible and work[3, j] * bx + work[4, j] * by - work[5, j] >= work[6, j]
    if feasible:  # the box projection satisfies every row: it is the optimum
        return bx, by, True
    best = math.inf

    # the point of line j inside the box closest to u_nom, parametrised from the line's point
    # nearest the box centre so it is computed at the box's scale; the box is widened by a
    # hundredth of the rounding slack so a line through a corner is not lost to rounding
    hx = hx + 0.01 * ROUNDING_SLACK * (abs(cx) + hx)
    hy = hy + 0.01 * ROUNDING_SLACK * (abs(cy) + hy)
    ex, ey = u0x - cx, u0y - cy
    for j in range(m):
        t = work[5, j] - work[3, j] * cx - work[4, j] * cy
        qx, qy = cx + t * work[3, j], cy + t * work[4, j]
        work[8, j], work[9, j] = qx, qy
        if work[7, j] == 0.0:
            continue
        dx, dy = -work[4, j], work[3, j]
        s0 = dx * ex + dy * ey
        lox, hix = _segment_interval(qx, dx, cx, hx)
        loy, hiy = _segment_interval(qy, dy, cy, hy)
        lo, hi = max(lox, loy), min(hix, hiy)
        if lo > hi:
            continue
        s = min(max(s0, lo), hi)
        px, py = min(max(qx + s * dx, lbx), ubx), min(max(qy + s * dy, lby), uby)
        ok = True
        for k in range(m):
            if k != j:  # row j holds: the clip moves the point by rounding only
                ok = ok and work[3, k] * px + work[4, k] * py - work[5, k] >= work[6, k]
        f = (px - cx) * (px + kx) + (py - cy) * (py + ky)
        if ok and f < best:
            bx, by, best = px, py, f

    # intersections of two rows, found along line i from its point nearest the box centre
    # (Cramer's rule would lose accuracy like 1/sin(angle) even inside the box)
    for i in range(m):
        for j in range(i + 1, m):
            det = work[3, i] * work[4, j] - work[4, i] * work[3, j]  # = n_j . d_i
            if not abs(det) > PARALLEL_SIN:
                continue
            s = (work[5, j] - work[3, j] * work[8, i] - work[4, j] * work[9, i]) / det
            px, py = work[8, i] - s * work[4, i], work[9, i] + s * work[3, i]
            if not (abs(px - cx) <= hx and abs(py - cy) <= hy):
                continue
            px, py = min(max(px, lbx), ubx), min(max(py, lby), uby)
            ok = True
            for k in range(m):
                if k != i and k != j:
                    ok = ok and work[3, k] * px + work[4, k] * py - work[5, k] >= work[6, k]
            f = (px - cx) * (px + kx) + (py - cy) * (py + ky)
            if ok and f < best:
                bx, by, best = px, py, f
    return bx, by, best < math.inf


@njit
def hopeless(work, m, lbx, lby, ubx, uby, loosen) -> bool:
    """Whether some row misses the whole box even loosened by ``loosen`` (then loosening
    cannot help; the same acceptance test as ``hard_qp``, with twice the slack)."""
    cx, cy = 0.5 * (lbx + ubx), 0.5 * (lby + uby)
    hx, hy = 0.5 * (ubx - lbx), 0.5 * (uby - lby)
    scale = abs(cx) + abs(cy) + hx + hy
    for j in range(m):
        nrm = math.sqrt(work[0, j] * work[0, j] + work[1, j] * work[1, j])
        live = nrm > DEGENERATE_ROW_NORM
        inv = 1.0 / nrm if live else 1.0
        c = work[2, j] * inv - loosen
        top = (work[0, j] * cx + work[1, j] * cy + abs(work[0, j]) * hx + abs(work[1, j]) * hy) * (
            inv if live else 0.0
        )
        if top - c < -2.0 * ROUNDING_SLACK * (1.0 + abs(c) + scale):
            return True
    return False


@njit
def relaxed_qp(u0x, u0y, work, m, lbx, lby, ubx, uby, slack_weight):
    """Exact slack QP: ``min ||u - u0||^2 + w sum_j max(0, b_j - a_j u)^2`` over the box, with
    ``w = slack_weight``.

    Enumerates the rows treated as violated (all subsets) x the active box face (interior or
    an edge; corners come from clamping), minimises each smooth piece in closed form, and
    keeps the least true cost (compared a second time through ``F(u) - F(best)``, since
    near-optimal candidates differ in ``F`` by less than its rounding). Rows 0-2 of ``work``
    hold the rows, rows 3-5 are scratch of length ``5 * 2^m``.
    """
    for j in range(m):
        work[3, j] = work[2, j] - work[0, j] * u0x - work[1, j] * u0y  # residuals at u_nom
    nc = (1 << m) * 5
    k = 0
    for S in range(1 << m):
        # piece: min ||u - u0||^2 + w sum_{j in S} (b_j - a_j . u)^2, i.e. H (u - u0) = g;
        # the determinant and adjugate are expanded (Lagrange identity) to avoid cancellation
        sxx = syy = numx = numy = 0.0
        for j in range(m):
            if S >> j & 1:
                sxx += slack_weight * work[0, j] * work[0, j]
                syy += slack_weight * work[1, j] * work[1, j]
                numx += slack_weight * work[3, j] * work[0, j]
                numy += slack_weight * work[3, j] * work[1, j]
        det = 1.0 + sxx + syy
        for i in range(m):
            for j in range(i + 1, m):
                if S >> i & 1 and S >> j & 1:
                    cross = work[0, i] * work[1, j] - work[1, i] * work[0, j]
                    wc = slack_weight * slack_weight * cross
                    det += wc * cross
                    numx += wc * (work[3, i] * work[1, j] - work[3, j] * work[1, i])
                    numy += wc * (work[3, j] * work[0, i] - work[3, i] * work[0, j])
        work[4, k], work[5, k] = u0x + numx / det, u0y + numy / det  # interior
        k += 1
        for fx in (lbx, ubx):  # an edge x = fx: minimise over y
            acc = 0.0
            for j in range(m):
                if S >> j & 1:
                    acc += slack_weight * work[1, j] * (work[3, j] - work[0, j] * (fx - u0x))
            work[4, k], work[5, k] = fx, u0y + acc / (1.0 + syy)
            k += 1
        for fy in (lby, uby):
            acc = 0.0
            for j in range(m):
                if S >> j & 1:
                    acc += slack_weight * work[0, j] * (work[3, j] - work[1, j] * (fy - u0y))
            work[4, k], work[5, k] = u0x + acc / (1.0 + sxx), fy
            k += 1
    best, fbest = 0, math.inf
    for k in range(nc):
        work[4, k], work[5, k] = min(max(work[4, k], lbx), ubx), min(max(work[5, k], lby), uby)
        dx, dy = work[4, k] - u0x, work[5, k] - u0y
        f = dx * dx + dy * dy
        for j in range(m):
            r = max(work[2, j] - work[0, j] * work[4, k] - work[1, j] * work[5, k], 0.0)
            f += slack_weight * r * r
        if f < fbest:
            best, fbest = k, f
    bx, by = work[4, best], work[5, best]
    best2, dbest = best, 0.0
    for k in range(nc):  # F(p) - F(best), free of cancellation
        dx, dy = work[4, k] - bx, work[5, k] - by
        df = dx * (work[4, k] + bx - 2.0 * u0x) + dy * (work[5, k] + by - 2.0 * u0y)
        for j in range(m):
            step = work[0, j] * dx + work[1, j] * dy
            vb = work[2, j] - work[0, j] * bx - work[1, j] * by
            v = vb - step
            rb, r = max(vb, 0.0), max(v, 0.0)
            df += slack_weight * (-step if (v > 0.0 and vb > 0.0) else r - rb) * (r + rb)
        if df < dbest:
            best2, dbest = k, df
    return work[4, best2], work[5, best2]


@njit
def workspace(m: int) -> np.ndarray:
    """Scratch space for ``qp_point`` with ``m`` rows (allocate once, reuse)."""
    return np.empty((10, max(m, 5 * (1 << m))))


@njit
def qp_point(u0x, u0y, A, b, active, lbx, lby, ubx, uby, slack_weight, tol, slack, work):
    """One CBF-QP: returns ``(ux, uy, status)`` and writes the per-row violation of the
    returned input into ``slack`` (0 for inactive rows). Never raises, never returns NaN.
    ``A (m, 2)``, ``b``/``active``/``slack (m,)``; ``work`` comes from ``workspace(m)``."""
    m = b.shape[0]
    finite = abs(u0x) <= MAX_MAGNITUDE and abs(u0y) <= MAX_MAGNITUDE
    for j in range(m):
        if active[j]:
            ax, ay, bj = A[j, 0], A[j, 1], b[j]
            finite = finite and (
                abs(ax) <= MAX_MAGNITUDE and abs(ay) <= MAX_MAGNITUDE and abs(bj) <= MAX_MAGNITUDE
            )
        else:  # (0, 0) . u >= -1: always satisfied, no line, no slack
            ax, ay, bj = 0.0, 0.0, -1.0
        work[0, j], work[1, j], work[2, j] = ax, ay, bj
    status = OPTIMAL
    ux = uy = math.nan
    if finite:
        ux, uy, ok = hard_qp(u0x, u0y, work, m, lbx, lby, ubx, uby, 0.0)
        # an empty polygon: loosen the rows by the distance tol, then soften them
        if not ok and not hopeless(work, m, lbx, lby, ubx, uby, tol):
            ux, uy, ok = hard_qp(u0x, u0y, work, m, lbx, lby, ubx, uby, tol)
        if not ok:
            status = RELAXED
            ux, uy = relaxed_qp(u0x, u0y, work, m, lbx, lby, ubx, uby, slack_weight)
        finite = math.isfinite(ux) and math.isfinite(uy)
        for j in range(m):
            slack[j] = max(work[2, j] - work[0, j] * ux - work[1, j] * uy, 0.0)
            finite = finite and math.isfinite(slack[j])
    if not finite:
        status = INVALID
        ux, uy = min(max(0.0, lbx), ubx), min(max(0.0, lby), uby)
        for j in range(m):
            slack[j] = 0.0
    return ux, uy, status


@njit
def qp_many(u0, A, b, active, lb, ub, slack_weight, tol, u, status, slack):
    """``qp_point`` for N instances: ``u0 (N, 2)``, ``A (N, m, 2)``, ``b``/``active (N, m)``,
    bounds ``(N, 2)``; outputs ``u (N, 2)``, ``status (N,)``, ``slack (N, m)``."""
    m = b.shape[1]
    work = workspace(m)
    Ai, bi, ai, si = np.empty((m, 2)), np.empty(m), np.empty(m, dtype=np.bool_), np.empty(m)
    for i in range(u0.shape[0]):
        for j in range(m):  # per-instance copies, not views (views cost reference counting)
            Ai[j, 0], Ai[j, 1], bi[j], ai[j] = A[i, j, 0], A[i, j, 1], b[i, j], active[i, j]
        u[i, 0], u[i, 1], status[i] = qp_point(
            u0[i, 0], u0[i, 1], Ai, bi, ai, lb[i, 0], lb[i, 1], ub[i, 0], ub[i, 1], slack_weight,
            tol, si, work,
        )  # fmt: skip
        for j in range(m):
            slack[i, j] = si[j]
