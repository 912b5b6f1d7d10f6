"""The exact CBF-QP of eq. (13) for one follower, compiled: the kernel behind ``visform.safety.qp``.

``qp_point`` solves ``min ||u - u_nom||^2 s.t. A u >= b (active rows), lb <= u <= ub`` for two
inputs and any number of rows exactly, with the infeasibility policy of ``visform.safety.qp`` (rows
loosened by ``tol``, then softened with a slack of weight ``slack_weight``, bounds always
hard). See the module docstring of ``visform.safety.qp`` for the algorithms; this is their only
implementation. Longer than 400 lines because it holds both exact algorithms of each QP (the
enumeration for up to two rows, whose results the paper's reproduction pins, and the scalable
one for more) and they share their pieces.
"""

from __future__ import annotations

import math

import numpy as np

from visform_env.jit import njit, variant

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
# Up to this many rows the QPs are solved by enumerating candidates (the paper's two leaders:
# its results stay bit for bit); more rows row by row (hard) and by Newton's method (slack).
ENUMERATE_ROWS = 2
# Newton steps of the slack QP before it settles for the best point so far (rounding only),
# and how many of the first are taken in full without checking that they lower the cost (they
# mostly do, and the check costs as much as a fifth of a step; they may cycle, the later
# ones cannot).
NEWTON_STEPS = 64
PURE_NEWTON_STEPS = 2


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
def _unit_rows(work, m, loosen, scale):
    """Rows 3-7 of ``work`` from the rows in 0-2: the unit normal ``n_j`` (3, 4), the offset
    ``c_j`` of ``n_j . u >= c_j`` loosened by ``loosen`` (5; a degenerate row reads
    ``0 >= b_j - loosen``), minus the rounding slack a row may miss by (6), has a line (7)."""
    for j in range(m):
        nrm = math.sqrt(work[0, j] * work[0, j] + work[1, j] * work[1, j])
        ok = nrm > DEGENERATE_ROW_NORM
        work[7, j] = 1.0 if ok else 0.0
        inv = 1.0 / nrm if ok else 1.0
        work[5, j] = work[2, j] * inv - loosen
        work[6, j] = -ROUNDING_SLACK * (1.0 + abs(work[5, j]) + scale)
        inv = inv if ok else 0.0
        work[3, j], work[4, j] = work[0, j] * inv, work[1, j] * inv


@njit
def hard_qp(u0x, u0y, work, m, lbx, lby, ubx, uby, loosen):
    """Exact hard QP, every row loosened by the distance ``loosen``; returns
    ``(ux, uy, feasible)``. Rows 0-2 of ``work`` hold the rows' ``a_x, a_y, b``; rows 3-9 are
    scratch. Up to ``ENUMERATE_ROWS`` rows by candidate enumeration, more incrementally."""
    if m <= ENUMERATE_ROWS:
        return _hard_enumerate(u0x, u0y, work, m, lbx, lby, ubx, uby, loosen)
    return _hard_incremental(u0x, u0y, work, m, lbx, lby, ubx, uby, loosen)


@njit
def _hard_enumerate(u0x, u0y, work, m, lbx, lby, ubx, uby, loosen):
    """The hard QP by candidate enumeration (O(m^3)). (Plain indexing, no array views: views
    cost reference counting.)"""
    cx, cy = 0.5 * (lbx + ubx), 0.5 * (lby + uby)
    hx, hy = 0.5 * (ubx - lbx), 0.5 * (uby - lby)
    scale = abs(cx) + abs(cy) + hx + hy
    _unit_rows(work, m, loosen, scale)  # row j reads n_j . u >= c_j (a distance)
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
def _hard_incremental(u0x, u0y, work, m, lbx, lby, ubx, uby, loosen):
    """The hard QP row by row (O(m^2) at worst): the optimum over the box and the rows taken
    before row ``j`` either satisfies row ``j`` or moves onto its line, to the point of the line
    closest to u_nom within the box and those rows (an interval of the line parameter)."""
    cx, cy = 0.5 * (lbx + ubx), 0.5 * (lby + uby)
    hx, hy = 0.5 * (ubx - lbx), 0.5 * (uby - lby)
    scale = abs(cx) + abs(cy) + hx + hy
    _unit_rows(work, m, loosen, scale)
    work[9, 0] = 0.0  # how much further loosening is known to leave the polygon empty
    px, py = min(max(u0x, lbx), ubx), min(max(u0y, lby), uby)  # the optimum over the box
    # lines parametrised and the box widened as in _hard_enumerate
    hx = hx + 0.01 * ROUNDING_SLACK * (abs(cx) + hx)
    hy = hy + 0.01 * ROUNDING_SLACK * (abs(cy) + hy)
    ex, ey = u0x - cx, u0y - cy
    # the most violated row first (likely active at the optimum, so later rows tend to hold)
    first, worst = -1, 0.0
    for j in range(m):
        v = work[3, j] * px + work[4, j] * py - work[5, j] - work[6, j]
        if v < worst:
            first, worst = j, v
    if first < 0:
        return px, py, True  # the box projection satisfies every row
    for p in range(m):
        j = first if p == 0 else (p - 1 if p - 1 < first else p)  # rows in the order taken
        held = work[3, j] * px + work[4, j] * py - work[5, j]
        if p > 0 and held >= work[6, j]:
            continue  # row j holds at the optimum so far: it stays the optimum
        if work[7, j] == 0.0:  # a degenerate row that fails fails everywhere
            return px, py, False
        t = work[5, j] - work[3, j] * cx - work[4, j] * cy
        qx, qy = cx + t * work[3, j], cy + t * work[4, j]
        dx, dy = -work[4, j], work[3, j]
        lox, hix = _segment_interval(qx, dx, cx, hx)
        loy, hiy = _segment_interval(qy, dy, cy, hy)
        lo, hi = max(lox, loy), min(hix, hiy)
        # the rates at which the interval's ends move along the line (0: not linearly)
        rlo = abs(dx) if lox >= loy else abs(dy)
        rhi = abs(dx) if hix <= hiy else abs(dy)
        rlo, rhi = (rlo if rlo >= FLAT_DIRECTION else 0.0), (rhi if rhi >= FLAT_DIRECTION else 0.0)
        wlo, whi = lo, hi  # the interval with every row taken before loosened by its slack
        for q in range(p):  # row k on line j: g + s e >= 0
            k = first if q == 0 else (q - 1 if q - 1 < first else q)
            e = work[3, k] * dx + work[4, k] * dy
            g = work[3, k] * qx + work[4, k] * qy - work[5, k]
            if not abs(e) > PARALLEL_SIN:
                if g < work[6, k]:  # a parallel row excludes the whole line
                    return px, py, False
                continue
            inv = 1.0 / e
            v = (work[6, k] - g) * inv
            if e > 0.0:
                lo = max(lo, -g * inv)
                if v > wlo:
                    wlo, rlo = v, e
            else:
                hi = min(hi, -g * inv)
                if v < whi:
                    whi, rhi = v, -e
        if not wlo <= whi:  # the line misses the polygon of the box and rows before: empty
            # Loosening every row by L moves each end of the interval by at most 2 L / rate
            # and leaves the optimum so far outside row j while L < its violation: the
            # polygon stays empty (see visform.safety.qp); half of that bound is recorded
            if rlo > 0.0 and rhi > 0.0:
                spread = 0.25 * (wlo - whi) * rlo * rhi / (rlo + rhi)
                work[9, 0] = max(min(spread, 0.5 * (2.0 * work[6, j] - held)), 0.0)
            return px, py, False
        # the exact interval; if rounding emptied it, the points of the loosened one between
        # its ends (the slack is for deciding feasibility, not for moving along near-parallel
        # rows, as the enumeration does)
        lo, hi = (lo, hi) if lo <= hi else (max(wlo, hi), min(whi, lo))
        s = min(max(dx * ex + dy * ey, lo), hi)
        px, py = min(max(qx + s * dx, lbx), ubx), min(max(qy + s * dy, lby), uby)
    return px, py, True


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
    """Exact slack QP: ``min F(u) = ||u - u0||^2 + w sum_j max(0, b_j - a_j u)^2`` over the box,
    with ``w = slack_weight``. Rows 0-2 of ``work`` hold the rows, the others are scratch. Up to
    ``ENUMERATE_ROWS`` rows by enumerating the pieces, more by Newton's method over pieces."""
    if m <= ENUMERATE_ROWS:
        return _relaxed_enumerate(u0x, u0y, work, m, lbx, lby, ubx, uby, slack_weight)
    return _relaxed_newton(u0x, u0y, work, m, lbx, lby, ubx, uby, slack_weight)


@njit(inline="always")
def _piece_solve(work, nv, row, ox, oy, ex, ey, w):
    """The smooth piece ``Q_V(u) = ||u - u0||^2 + w sum_{j in V} (b_j - a_j . u)^2`` of the
    ``nv`` rows ``V`` listed in row 6 of ``work``: its minimiser over the plane, and
    ``1 + w sum a_x^2``, ``1 + w sum a_y^2`` (its curvature along each axis, for the edges).
    Computed as a step from a point ``o`` whose residuals ``r_j = b_j - a_j . o`` are in row
    ``row`` of ``work``, ``e = u0 - o``: ``H (u - o) = e + w sum_V r_j a_j`` with
    ``H = I + w sum_V a_j a_j^T``; the determinant and adjugate are expanded (Lagrange
    identity) to avoid cancellation."""
    sxx = syy = numx = numy = 0.0
    for p in range(nv):
        j = int(work[6, p])
        sxx += w * work[0, j] * work[0, j]
        syy += w * work[1, j] * work[1, j]
        numx += w * work[row, j] * work[0, j]
        numy += w * work[row, j] * work[1, j]
    det = 1.0 + sxx + syy
    for p in range(nv):
        i = int(work[6, p])
        for q in range(p + 1, nv):
            j = int(work[6, q])
            cross = work[0, i] * work[1, j] - work[1, i] * work[0, j]
            wc = w * w * cross
            det += wc * cross
            numx += wc * (work[row, i] * work[1, j] - work[row, j] * work[1, i])
            numy += wc * (work[row, j] * work[0, i] - work[row, i] * work[0, j])
    if ex != 0.0 or ey != 0.0:  # adj(H) e, row by row
        numx, numy = numx + ex, numy + ey
        for p in range(nv):
            j = int(work[6, p])
            t = w * (work[1, j] * ex - work[0, j] * ey)
            numx += work[1, j] * t
            numy -= work[0, j] * t
    return ox + numx / det, oy + numy / det, 1.0 + sxx, 1.0 + syy


@njit(inline="always")
def _piece_edge(work, nv, row, c, fixed, oc, of, ef, curv, w):
    """The minimiser over the free coordinate ``f`` of ``Q_V`` on the line ``u_c = fixed``
    (``c = 0``: x fixed; ``curv``: the curvature along ``f``), as a step from ``o`` (its
    residuals in row ``row``, ``ef = u0_f - o_f``)."""
    acc = ef
    for p in range(nv):
        j = int(work[6, p])
        acc += w * work[1 - c, j] * (work[row, j] - work[c, j] * (fixed - oc))
    return of + acc / curv


@njit(inline="always")
def _piece_edges(work, nv, k, cxx, cyy, u0x, u0y, lbx, lby, ubx, uby, w):
    """Columns ``k..k+3`` of rows 4, 5 of ``work``: the minimisers of ``Q_V`` over the box
    edges x = lbx, x = ubx, y = lby, y = uby, clipped into the box (``cxx``, ``cyy`` from
    ``_piece_solve``). With the interior minimiser, the box minimiser of ``Q_V`` is the one of
    least ``Q_V``; when the interior one is outside the box, the edge one of least ``Q_V``."""
    work[4, k], work[5, k] = lbx, _piece_edge(work, nv, 3, 0, lbx, u0x, u0y, 0.0, cyy, w)
    work[4, k + 1], work[5, k + 1] = ubx, _piece_edge(work, nv, 3, 0, ubx, u0x, u0y, 0.0, cyy, w)
    work[4, k + 2], work[5, k + 2] = _piece_edge(work, nv, 3, 1, lby, u0y, u0x, 0.0, cxx, w), lby
    work[4, k + 3], work[5, k + 3] = _piece_edge(work, nv, 3, 1, uby, u0y, u0x, 0.0, cxx, w), uby
    for i in range(k, k + 4):
        work[4, i], work[5, i] = min(max(work[4, i], lbx), ubx), min(max(work[5, i], lby), uby)


@njit(inline="always")
def _cost_change(work, m, px, py, bx, by, u0x, u0y, w):
    """``F(p) - F(b)`` free of the cancellation of subtracting the two costs (near-optimal
    points differ in ``F`` by less than its rounding)."""
    dx, dy = px - bx, py - by
    df = dx * (px + bx - 2.0 * u0x) + dy * (py + by - 2.0 * u0y)
    for j in range(m):
        step = work[0, j] * dx + work[1, j] * dy
        vb = work[2, j] - work[0, j] * bx - work[1, j] * by
        v = vb - step
        rb, r = max(vb, 0.0), max(v, 0.0)
        df += w * (-step if (v > 0.0 and vb > 0.0) else r - rb) * (r + rb)
    return df


@njit(inline="always")
def _relaxed_enumerate(u0x, u0y, work, m, lbx, lby, ubx, uby, slack_weight):
    """The slack QP by enumeration (``5 2^m`` candidates): every subset ``V`` of rows treated
    as violated x the active box face (interior or an edge; corners come from clipping); keeps
    the least true cost. Rows 3-6 are scratch, rows 4-5 of length ``5 * 2^m``."""
    for j in range(m):
        work[3, j] = work[2, j] - work[0, j] * u0x - work[1, j] * u0y  # residuals at u_nom
    nc = (1 << m) * 5
    for S in range(1 << m):
        nv = 0
        for j in range(m):
            if S >> j & 1:
                work[6, nv] = j
                nv += 1
        k = 5 * S
        ix, iy, cxx, cyy = _piece_solve(work, nv, 3, u0x, u0y, 0.0, 0.0, slack_weight)
        work[4, k], work[5, k] = min(max(ix, lbx), ubx), min(max(iy, lby), uby)
        _piece_edges(work, nv, k + 1, cxx, cyy, u0x, u0y, lbx, lby, ubx, uby, slack_weight)
    best, fbest = 0, math.inf
    for k in range(nc):
        dx, dy = work[4, k] - u0x, work[5, k] - u0y
        f = dx * dx + dy * dy
        for j in range(m):
            r = max(work[2, j] - work[0, j] * work[4, k] - work[1, j] * work[5, k], 0.0)
            f += slack_weight * r * r
        if f < fbest:
            best, fbest = k, f
    bx, by = work[4, best], work[5, best]
    best2, dbest = best, 0.0
    for k in range(nc):  # compared a second time through F(p) - F(best)
        df = _cost_change(work, m, work[4, k], work[5, k], bx, by, u0x, u0y, slack_weight)
        if df < dbest:
            best2, dbest = k, df
    return work[4, best2], work[5, best2]


@njit
def _relaxed_newton(u0x, u0y, work, m, lbx, lby, ubx, uby, w):
    """The slack QP by Newton's method over the pieces of F: from ``u`` (first ``clip(u0)``),
    ``V`` = the rows violated at ``u``, ``p`` = the box minimiser of ``Q_V``; ``p`` is the
    optimum if ``V`` is also its piece (the KKT conditions of F), else ``u`` moves to ``p`` if
    that lowers ``F``, or to the least ``F`` on the segment to ``p`` (exact line search). Row 7
    of ``work`` holds the residuals at ``u``, row 8 those at ``p``."""
    ux, uy = min(max(u0x, lbx), ubx), min(max(u0y, lby), uby)
    px, py = ux, uy
    at_p = False  # u is the last p: its residuals are in row 8
    for it in range(NEWTON_STEPS):
        nv = 0
        for j in range(m):
            r = work[8, j] if at_p else work[2, j] - work[0, j] * ux - work[1, j] * uy
            work[7, j] = r
            work[6, nv] = j
            nv += 1 if r > 0.0 else 0
        # (steps from u, in the box: exact to rounding even for a far-away u_nom)
        px, py, cxx, cyy = _piece_solve(work, nv, 7, ux, uy, u0x - ux, u0y - uy, w)
        # outside the box, the minimiser is on an edge that the plane's one lies beyond (from
        # any other edge a step towards it enters the box and lowers Q_V): the least Q_V there
        ex, ey, edge = px, py, False
        if px < lbx or px > ubx:
            ex = lbx if px < lbx else ubx
            ey = _piece_edge(work, nv, 7, 0, ex, ux, uy, u0y - uy, cyy, w)
            ey, edge = min(max(ey, lby), uby), True
        if py < lby or py > uby:
            qy = lby if py < lby else uby
            qx = _piece_edge(work, nv, 7, 1, qy, uy, ux, u0x - ux, cxx, w)
            qx = min(max(qx, lbx), ubx)
            if not edge or _piece_change(work, nv, qx, qy, ex, ey, u0x, u0y, w) < 0.0:
                ex, ey = qx, qy
        px, py = ex, ey
        optimal = True  # p's violated rows are V, up to rounding
        for j in range(m):
            r = work[2, j] - work[0, j] * px - work[1, j] * py
            work[8, j] = r
            if r < 0.0 if work[7, j] > 0.0 else r > 0.0:  # beyond rounding?
                size = abs(work[2, j]) + abs(work[0, j] * px) + abs(work[1, j] * py)
                optimal = optimal and abs(r) <= ROUNDING_SLACK * size
        if optimal:
            return px, py
        if it < PURE_NEWTON_STEPS or _cost_change(work, m, px, py, ux, uy, u0x, u0y, w) < 0.0:
            ux, uy, at_p = px, py, True  # the full Newton step (lowers F, after the first few)
            continue
        t = _line_search(work, m, ux, uy, px - ux, py - uy, u0x, u0y, w)
        nx = min(max(ux + t * (px - ux), lbx), ubx)
        ny = min(max(uy + t * (py - uy), lby), uby)
        if nx == ux and ny == uy:  # no progress left at this precision
            break
        ux, uy, at_p = nx, ny, False
    if _cost_change(work, m, px, py, ux, uy, u0x, u0y, w) < 0.0:
        return px, py
    return ux, uy


@njit(inline="always")
def _piece_change(work, nv, px, py, bx, by, u0x, u0y, w):
    """``Q_V(p) - Q_V(b)`` for the rows listed in row 6, free of cancellation."""
    dx, dy = px - bx, py - by
    dq = dx * (px + bx - 2.0 * u0x) + dy * (py + by - 2.0 * u0y)
    for p in range(nv):
        j = int(work[6, p])
        step = work[0, j] * dx + work[1, j] * dy
        vb = work[2, j] - work[0, j] * bx - work[1, j] * by
        dq -= w * step * (2.0 * vb - step)
    return dq


@njit(inline="always")
def _line_search(work, m, ux, uy, dx, dy, u0x, u0y, w):
    """The ``t`` in [0, 1] minimising ``phi(t) = F(u + t d)``, convex and piecewise quadratic:
    ``phi'/2 = alpha + beta t`` between the breakpoints ``t_j = r_j / g_j`` where a row changes
    sign (``r_j``: its residual at ``u``, row 7; ``g_j = a_j . d``), walked in order; a row with
    ``g_j > 0`` is violated before its breakpoint, one with ``g_j < 0`` after it. Rows 8, 9
    get ``g_j`` and ``t_j``."""
    beta0 = dx * dx + dy * dy
    if not beta0 > 0.0:
        return 0.0
    alpha0 = (ux - u0x) * dx + (uy - u0y) * dy
    for j in range(m):
        g = work[0, j] * dx + work[1, j] * dy
        work[8, j], work[9, j] = g, work[7, j] / g if g != 0.0 else math.inf
    t = 0.0
    for _ in range(m + 1):  # each pass passes a breakpoint
        alpha, beta, nxt = alpha0, beta0, 1.0
        for j in range(m):
            g, tj = work[8, j], work[9, j]
            if tj > t if g > 0.0 else (tj <= t if g < 0.0 else work[7, j] > 0.0):
                alpha -= w * work[7, j] * g
                beta += w * g * g
            if tj > t:
                nxt = min(nxt, tj)
        root = -alpha / beta
        if not root > t:  # (NaN only from overflow at absurd magnitudes)
            return t
        if root <= nxt or nxt >= 1.0:
            return min(root, 1.0)
        t = nxt
    return t


@njit
def workspace(m: int) -> np.ndarray:
    """Scratch space for ``qp_point`` with ``m`` rows (allocate once, reuse)."""
    return np.empty((10, max(m, 5 * (1 << min(m, ENUMERATE_ROWS)))))


@njit(inline="always")
def _load_rows(u0x, u0y, A, b, active, m, work) -> bool:
    """Rows 0-2 of ``work``: each active row's ``a_x, a_y, b``, an inactive one as ``(0, 0) . u
    >= -1`` (always met: no line, no slack); whether everything is within ``MAX_MAGNITUDE``."""
    finite = abs(u0x) <= MAX_MAGNITUDE and abs(u0y) <= MAX_MAGNITUDE
    for j in range(m):
        if active[j]:
            ax, ay, bj = A[j, 0], A[j, 1], b[j]
            finite = finite and (
                abs(ax) <= MAX_MAGNITUDE and abs(ay) <= MAX_MAGNITUDE and abs(bj) <= MAX_MAGNITUDE
            )
        else:
            ax, ay, bj = 0.0, 0.0, -1.0
        work[0, j], work[1, j], work[2, j] = ax, ay, bj
    return finite


@njit(inline="always")
def _hard_pass(u0x, u0y, work, m, lbx, lby, ubx, uby, tol):
    """The hard QP on the loaded rows, then, on an empty polygon, loosened by the distance
    ``tol`` (not when it is known to stay empty loosened by tol, or a row misses the box):
    ``(ux, uy, feasible)``."""
    ux, uy, ok = hard_qp(u0x, u0y, work, m, lbx, lby, ubx, uby, 0.0)
    if not ok and not (m > ENUMERATE_ROWS and work[9, 0] > tol) and not hopeless(
        work, m, lbx, lby, ubx, uby, tol
    ):
        ux, uy, ok = hard_qp(u0x, u0y, work, m, lbx, lby, ubx, uby, tol)
    return ux, uy, ok


@njit
def qp_point(u0x, u0y, A, b, active, lbx, lby, ubx, uby, slack_weight, tol, slack, work):
    """One CBF-QP: returns ``(ux, uy, status)`` and writes the per-row violation of the
    returned input into ``slack`` (0 for inactive rows). Never raises, never returns NaN.
    ``A (m, 2)``, ``b``/``active``/``slack (m,)``; ``work`` comes from ``workspace(m)``."""
    m = b.shape[0]
    finite = _load_rows(u0x, u0y, A, b, active, m, work)
    status = OPTIMAL
    ux = uy = math.nan
    if finite:
        ux, uy, ok = _hard_pass(u0x, u0y, work, m, lbx, lby, ubx, uby, tol)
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


#: Bisection steps for the most of a yielding row the rows above it allow
#: (``qp_point_yielding``): at most the 52 halvings of a double's mantissa.
YIELD_BISECTIONS = 52


@njit
def qp_point_yielding(u0x, u0y, A, b, active, yields, lbx, lby, ubx, uby, slack_weight, tol,
                      slack, work, keep, bsave):  # fmt: skip
    """``qp_point`` with the rows ``yields`` below the others in a strict order: they give way
    first when the QP is infeasible. Without a yielding active row, or when every row can
    hold, it is ``qp_point`` itself (the same bits). Otherwise, lexicographically:

    1. the other rows alone: if they are infeasible too, their relaxed QP is the answer (the
       yielding rows have no say: that QP's minimiser is unique) and the status RELAXED;
    2. else each yielding row ``a_j u >= b_j`` in turn (row order: the barriers' priority)
       is kept as far as the rows before it allow: ``b_j`` replaced by the largest ``t <= b_j``
       for which ``a_j u >= t`` still meets them, by bisection on ``t`` from its value at a
       point that meets them (feasibility is monotone in ``t``: the polygon shrinks as ``t``
       grows; each test a hard QP, not loosened), less the distance ``tol`` (so the polygon
       left is not a bare edge, which rounding loses), so the row misses by the least the
       higher rows permit (to ``tol``);
    3. the hard QP with the rows so cut, from ``u0``: OPTIMAL, since every row above the
       yielding ones holds (the leaders' and collision rows' promises stand; the yielding
       rows' is void for the step, their ``slack`` reported against their own ``b``).

    ``yields``, ``keep`` (scratch, bool) and ``bsave`` (scratch, float) are ``(m,)``; ``b`` and
    ``active`` are the caller's again on return."""
    ux, uy, status = qp_point(u0x, u0y, A, b, active, lbx, lby, ubx, uby, slack_weight, tol,
                              slack, work)  # fmt: skip
    m = b.shape[0]
    if status != RELAXED:
        return ux, uy, status
    lower = False
    for j in range(m):
        keep[j], bsave[j] = active[j], b[j]
        if active[j] and yields[j]:
            active[j] = False
            lower = True
    if not lower:
        return ux, uy, status
    vx, vy, st = qp_point(u0x, u0y, A, b, active, lbx, lby, ubx, uby, slack_weight, tol, slack,
                          work)  # fmt: skip
    if st == OPTIMAL:
        for j in range(m):
            if not (keep[j] and yields[j]):
                continue
            active[j] = True
            _load_rows(vx, vy, A, b, active, m, work)
            if not _hard_pass(vx, vy, work, m, lbx, lby, ubx, uby, tol)[2]:
                lo, hi = A[j, 0] * vx + A[j, 1] * vy, bsave[j]  # met at (vx, vy); missed
                for _ in range(YIELD_BISECTIONS):
                    mid = 0.5 * (lo + hi)
                    if not lo < mid < hi:
                        break
                    b[j] = mid
                    _load_rows(vx, vy, A, b, active, m, work)
                    # unloosened: the most itself, not the most of the rows loosened by tol
                    if hard_qp(vx, vy, work, m, lbx, lby, ubx, uby, 0.0)[2]:
                        lo = mid
                    else:
                        hi = mid
                # by the distance tol below the most (as the hard QP loosens an empty polygon):
                # at the most itself the polygon is a vertex or an edge, which rounding loses
                b[j] = lo - tol * math.sqrt(A[j, 0] * A[j, 0] + A[j, 1] * A[j, 1])
            px, py, sp = qp_point(u0x, u0y, A, b, active, lbx, lby, ubx, uby, slack_weight,
                                  tol, slack, work)  # fmt: skip
            if sp == OPTIMAL:
                vx, vy = px, py
            else:  # rounding at the cut: the point before this row, the row left out
                b[j], active[j] = bsave[j], False
    for j in range(m):  # the caller's rows back; the slack against them
        active[j], b[j] = keep[j], bsave[j]
        slack[j] = max(b[j] - A[j, 0] * vx - A[j, 1] * vy, 0.0) if active[j] else 0.0
    return vx, vy, st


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


#: ``qp_point`` for at most ``ENUMERATE_ROWS`` rows (the enumerations only, the same answers
#: bit for bit): the filter kernel's QP when a step has no extra rows, which so never
#: compiles the many-row algorithms (a fifth of a first run's compile time).
_hard_pass_few = njit(variant(_hard_pass, "_few", hard_qp=_hard_enumerate), inline="always")
qp_point_few = njit(variant(qp_point, "_few", _hard_pass=_hard_pass_few,
                            relaxed_qp=_relaxed_enumerate))  # fmt: skip
#: ``qp_point_yielding`` for at most ``ENUMERATE_ROWS`` rows (``qp_point_few``'s algorithms).
qp_point_yielding_few = njit(variant(qp_point_yielding, "_few", qp_point=qp_point_few,
                                     _hard_pass=_hard_pass_few,
                                     hard_qp=_hard_enumerate))  # fmt: skip
