"""The CBF-QP safety filter, eq. (13), solved exactly in closed form or through qpsolvers.

For every follower the filter returns the input ``u = (v, omega)`` closest to the nominal
input ``u_nom`` that satisfies the control-barrier-function rows of eq. (13) and the
actuator bounds::

    u* = argmin ||u - u_nom||^2   s.t.   A u >= b       (one row per leader, maskable)
                                        lb <= u <= ub  (actuator bounds, always hard)

Row ``j`` is ``L_G h_j . u >= -alpha(h_j) - dh_j/dt``. The problem has two variables and
one row per visible leader (at most two in the formations of the paper), so ``solver="exact"``
solves it in closed form, vectorised over any number of leading batch dimensions; any
solver name in ``qpsolvers.available_solvers`` solves the same problems one at a time and
is the reference the exact solver is tested against.

Exact algorithm (hard QP). The feasible set is a convex polygon and the cost is strictly
convex, so the optimum ``u*`` is unique. By the KKT conditions ``u* - u_nom`` is a
nonnegative combination of the normals of a linearly independent set ``S`` of constraints
active at ``u*`` (at most two in R^2), and ``u*`` minimises the cost over any set that
contains the feasible polygon, lies inside the affine hull of ``S`` and obeys the
constraints of ``S``. Going through the possible ``S``:

- ``S`` empty, one box face or a box corner: ``u* = clip(u_nom, lb, ub)``;
- ``S = {row j}`` or ``{row j, a box face}``: ``u*`` is the point of the segment
  ``{a_j . u = b_j} ∩ box`` closest to ``u_nom``, i.e. the projection of ``u_nom`` onto
  the line with its line parameter clamped to the segment;
- ``S = {row i, row j}``: ``u*`` is the intersection of the two lines.

So the optimum is among these ``1 + m + m(m-1)/2`` candidates (4 for two rows), and is the
feasible candidate of least cost; no feasible candidate means the hard QP is infeasible.
Rows are first scaled to unit normals so ``feas_tol`` is a distance in input space: every
candidate is clipped into the box and counts as feasible when no active row is violated by
more than ``feas_tol`` there. So ``OPTIMAL`` guarantees that; a problem infeasible by less
than ``feas_tol`` may come out either way (then ``RELAXED`` with a slack of that order). A row with
``||a_j|| <= 1e-12`` is degenerate: it gives no line, and it holds iff ``b_j <= feas_tol``.
Parallel rows (``|sin angle| <= 1e-12``) give no intersection; a line that misses the box
gives no candidate.

Infeasibility policy. If the hard QP is infeasible, the CBF rows are softened and the
actuator bounds kept hard::

    min ||u - u_nom||^2 + slack_weight * sum_j s_j^2   s.t.  A u + s >= b,  s >= 0,
                                                           lb <= u <= ub

which is always feasible. The status is ``RELAXED`` and the reported ``slack`` is the row
violation ``max(0, b - A u)`` of the returned input (for every status). With the optimal
slack eliminated the cost is ``F(u) = ||u - u_nom||^2 + w sum_j max(0, b_j - a_j . u)^2``,
convex, piecewise quadratic and continuously differentiable. The exact solver enumerates the
set ``V`` of rows treated as violated (all ``2^m`` subsets) and the active box face
(interior or one of the four edges; corners arise from clamping on an edge), minimises the
smooth quadratic of each piece on its face in closed form, clamps into the box, evaluates
the true ``F`` and keeps the least (comparing a second time through ``F(u) - F(best)``,
since near-optimal candidates differ in ``F`` by less than its rounding). At the optimum the
rows with positive violation and the active box face form one of these pieces, and rows with
zero violation contribute neither value nor gradient, so the optimum is a candidate. The
qpsolvers path solves the same problem in the variables ``(u, s)``.

Non-finite input. An instance with NaN, inf or a magnitude above ``MAX_MAGNITUDE`` (1e100,
beyond which the arithmetic could overflow) in ``u_nom`` or in an active row of ``A`` or
``b`` gets status ``INVALID`` and the braking action ``clip((0, 0), lb, ub)`` with zero slack;
the other instances of the batch are unaffected and the call does not raise. Masked rows
are ignored entirely, whatever they contain. Non-finite (or out-of-range) bounds or
``lb > ub`` are a configuration error and raise ``ValueError``.
"""

from __future__ import annotations

import enum
import functools
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from itertools import combinations
from typing import Any

import numpy as np
import qpsolvers

__all__ = ["MAX_MAGNITUDE", "QPStatus", "QPResult", "solve_cbf_qp"]

# A row whose normal is shorter than this has no line: it holds iff b <= feas_tol.
_DEGENERATE_ROW_NORM = 1e-12
# |sin| of the angle between two unit normals below which the rows count as parallel.
_PARALLEL_SIN = 1e-12
# A unit direction component below this does not move that coordinate along the box.
_FLAT_DIRECTION = 1e-12
# Relative rounding slack: a candidate satisfies a row up to this times the scale of the
# row and the box (the box itself is widened by a hundredth of it when cut by a line).
_ROUNDING_SLACK = 1e-12
# Stand-in for an infinite line parameter; finite so no inf - inf can appear.
_BIG = 1e300
# Inputs beyond this magnitude would overflow the arithmetic and count as non-finite.
MAX_MAGNITUDE = 1e100


class QPStatus(enum.IntEnum):
    """Outcome of one CBF-QP, eq. (13)."""

    OPTIMAL = 0  # hard QP feasible and solved
    RELAXED = 1  # hard QP infeasible; CBF rows softened, bounds kept hard
    INVALID = 2  # non-finite (or > MAX_MAGNITUDE) input: braking clip((0, 0), lb, ub)


@dataclass(frozen=True)
class QPResult:
    """Solution of a batch of CBF-QPs, eq. (13)."""

    u: np.ndarray  # (..., 2) float64, finite, inside [lb, ub]
    status: np.ndarray  # (...,) int8 QPStatus values
    slack: np.ndarray  # (..., m) float64 >= 0, max(0, b - A u) of u (0 for masked rows)


# ---------------------------------------------------------------------------------------
# Closed-form core. It is written once against a tiny set of operations so that the same
# code runs on numpy arrays (batches) and on Python floats (a single QP, where numpy's
# per-call overhead would dominate).
# ---------------------------------------------------------------------------------------


def _where_scalar(cond: Any, x: Any, y: Any) -> Any:
    return x if cond else y


@dataclass(frozen=True)
class _Ops:
    where: Callable[..., Any]
    minimum: Callable[..., Any]
    maximum: Callable[..., Any]
    sqrt: Callable[..., Any]
    any: Callable[..., bool]


_NUMPY_OPS = _Ops(np.where, np.minimum, np.maximum, np.sqrt, np.ndarray.any)
_SCALAR_OPS = _Ops(_where_scalar, min, max, math.sqrt, bool)

Rows = Sequence[Any]  # one component array (or float) per row


def _segment_interval(ops: _Ops, q: Any, d: Any, centre: Any, half: Any) -> tuple[Any, Any]:
    """Interval of s with |q + s d - centre| <= half, for one coordinate."""
    flat = abs(d) < _FLAT_DIRECTION
    inv = 1.0 / (d + flat)  # any nonzero stand-in where flat; overwritten below
    mid = (centre - q) * inv
    rad = half * abs(inv)
    if ops.any(flat):
        # The coordinate does not move along the line: all s or none.
        inside = abs(centre - q) <= half
        mid = ops.where(flat, 0.0, mid)
        rad = ops.where(flat, ops.where(inside, _BIG, -_BIG), rad)
    return mid - rad, mid + rad


def _hard_qp(
    ops: _Ops,
    u0x: Any,
    u0y: Any,
    ax: Rows,
    ay: Rows,
    b: Rows,
    box: tuple[Any, Any, Any, Any],
    loosen: float,
) -> tuple[Any, Any, Any]:
    """Exact hard QP by candidate enumeration, every row loosened by the distance
    ``loosen``; returns (ux, uy, feasible)."""
    lbx, lby, ubx, uby = box
    m = len(b)
    cx, cy = 0.5 * (lbx + ubx), 0.5 * (lby + uby)
    hx, hy = 0.5 * (ubx - lbx), 0.5 * (uby - lby)
    scale = abs(cx) + abs(cy) + hx + hy
    # Unit normals n_j and offsets c_j: row j reads n_j . u >= c_j (distance form), and
    # holds at a candidate up to rounding slack tau_j.
    nx, ny, c, tau, live = [], [], [], [], []
    for j in range(m):
        nrm = ops.sqrt(ax[j] * ax[j] + ay[j] * ay[j])
        ok = nrm > _DEGENERATE_ROW_NORM
        inv = 1.0 / ops.where(ok, nrm, 1.0)
        cj = b[j] * inv - loosen  # degenerate rows keep c = b - loosen: 0 >= b_j - loosen
        c.append(cj)
        tau.append(-_ROUNDING_SLACK * (1.0 + abs(cj) + scale))  # negated
        inv = inv * ok
        nx.append(ax[j] * inv)
        ny.append(ay[j] * inv)
        live.append(ok)

    def satisfies(j: int, px: Any, py: Any) -> Any:
        return nx[j] * px + ny[j] * py - c[j] >= tau[j]

    def clip_box(px: Any, py: Any) -> tuple[Any, Any]:
        return ops.minimum(ops.maximum(px, lbx), ubx), ops.minimum(ops.maximum(py, lby), uby)

    # Costs are taken relative to the box centre, ||p - u0||^2 - ||centre - u0||^2, which
    # keeps them exact to rounding even when u_nom is far from the box.
    kx, ky = cx - 2.0 * u0x, cy - 2.0 * u0y

    def cost(px: Any, py: Any) -> Any:
        return (px - cx) * (px + kx) + (py - cy) * (py + ky)

    # Candidate: clip(u_nom) (no row active).
    bx, by = clip_box(u0x, u0y)
    feasible = True
    for j in range(m):
        feasible = feasible & satisfies(j, bx, by)
    best = ops.where(feasible, cost(bx, by), math.inf)

    def keep(ok: Any, px: Any, py: Any) -> None:
        nonlocal bx, by, best
        f = cost(px, py)
        better = (f < best) & ok
        bx = ops.where(better, px, bx)
        by = ops.where(better, py, by)
        best = ops.where(better, f, best)

    # Candidates: the point of line j inside the box closest to u_nom. The line is
    # parametrised from its point nearest the box centre, so the candidate is computed at
    # the scale of the box whatever the scale of u_nom. The box is widened by a hundredth
    # of the rounding slack so that a line through a corner is not lost to rounding.
    hx = hx + 0.01 * _ROUNDING_SLACK * (abs(cx) + hx)
    hy = hy + 0.01 * _ROUNDING_SLACK * (abs(cy) + hy)
    ex, ey = u0x - cx, u0y - cy
    qxs, qys = [], []
    for j in range(m):
        t = c[j] - nx[j] * cx - ny[j] * cy
        qx, qy = cx + t * nx[j], cy + t * ny[j]  # nearest the centre
        qxs.append(qx)
        qys.append(qy)
        dx, dy = -ny[j], nx[j]  # unit direction of the line
        s0 = dx * ex + dy * ey  # projection of u_nom
        lox, hix = _segment_interval(ops, qx, dx, cx, hx)
        loy, hiy = _segment_interval(ops, qy, dy, cy, hy)
        lo, hi = ops.maximum(lox, loy), ops.minimum(hix, hiy)
        s = ops.minimum(ops.maximum(s0, lo), hi)
        px, py = clip_box(qx + s * dx, qy + s * dy)
        ok = live[j] & (lo <= hi)
        for k in range(m):
            if k != j:  # row j holds: the clip moves the point by rounding only
                ok = ok & satisfies(k, px, py)
        keep(ok, px, py)

    # Candidates: intersections of two rows, found along line i from its point q_i nearest
    # the box centre (rather than by Cramer's rule, whose rounding grows like 1/sin(angle)
    # even for an intersection inside the box).
    for i, j in combinations(range(m), 2):
        det = nx[i] * ny[j] - ny[i] * nx[j]  # = n_j . d_i
        ok = abs(det) > _PARALLEL_SIN
        s = (c[j] - nx[j] * qxs[i] - ny[j] * qys[i]) / ops.where(ok, det, 1.0)
        px, py = qxs[i] - s * ny[i], qys[i] + s * nx[i]
        ok = ok & (abs(px - cx) <= hx) & (abs(py - cy) <= hy)  # in the (widened) box
        px, py = clip_box(px, py)
        for k in range(m):
            if k != i and k != j:
                ok = ok & satisfies(k, px, py)
        keep(ok, px, py)

    return bx, by, best < math.inf


@functools.cache
def _subsets(m: int) -> np.ndarray:
    """(2^m, m) 0/1 matrix; row S marks the rows treated as violated."""
    ind = ((np.arange(1 << m)[:, None] >> np.arange(m)) & 1).astype(np.float64)
    ind.flags.writeable = False
    return ind


def _relaxed_qp(
    u0x: Any,
    u0y: Any,
    ax: Rows,
    ay: Rows,
    b: Rows,
    box: tuple[Any, Any, Any, Any],
    w: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact slack QP: min ||u - u0||^2 + w sum_j max(0, b_j - a_j u)^2 over the box.

    Vectorised over (box face, subset of violated rows, instance) for k instances; the
    rows are (k,) arrays. Infeasible instances are rare, so this runs on a subset of the
    batch and is written for numpy only.
    """
    lbx, lby, ubx, uby = box
    u0x, u0y = np.asarray(u0x, dtype=np.float64), np.asarray(u0y, dtype=np.float64)
    m = len(b)
    if m == 0:  # cannot be infeasible; kept for completeness
        return np.clip(u0x, lbx, ubx), np.clip(u0y, lby, uby)
    AX, AY, B = np.array(ax), np.array(ay), np.array(b)  # (m, k)
    E = B - AX * u0x - AY * u0y  # row residuals at u_nom
    # ind[S, j] = 1 if row j is treated as violated in subset S. Every piece is
    # min ||u - u0||^2 + w sum_{j in S} (b_j - a_j . u)^2, i.e. H (u - u0) = g with
    # H = I + w sum a_j a_j^T and g = w sum e_j a_j. Its determinant and adjugate are
    # expanded (Lagrange identity) so that no large terms cancel when w |a|^2 is large.
    ind = _subsets(m)
    sxx = ind @ (w * AX * AX)
    syy = ind @ (w * AY * AY)
    det = 1.0 + sxx + syy
    numx = ind @ (w * E * AX)
    numy = ind @ (w * E * AY)
    for i, j in combinations(range(m), 2):
        both = ind[:, i, None] * ind[:, j, None]
        cross = AX[i] * AY[j] - AY[i] * AX[j]
        wc = (w * w) * cross
        det = det + both * (wc * cross)
        numx = numx + both * (wc * (E[i] * AY[j] - E[j] * AY[i]))
        numy = numy + both * (wc * (E[j] * AX[i] - E[i] * AX[j]))
    shape = (5,) + det.shape
    px, py = np.empty(shape), np.empty(shape)
    px[0], py[0] = u0x + numx / det, u0y + numy / det  # interior
    # Edges: fix one coordinate at a bound, minimise over the other; corners come from the
    # clamp below.
    for k, fx in ((1, lbx), (2, ubx)):
        rho = E - AX * (fx - u0x)  # residuals at (fx, u0y)
        px[k], py[k] = fx, u0y + (ind @ (w * AY * rho)) / (1.0 + syy)
    for k, fy in ((3, lby), (4, uby)):
        rho = E - AY * (fy - u0y)
        px[k], py[k] = u0x + (ind @ (w * AX * rho)) / (1.0 + sxx), fy
    px = np.minimum(np.maximum(px, lbx), ubx).reshape(-1, det.shape[-1])
    py = np.minimum(np.maximum(py, lby), uby).reshape(-1, det.shape[-1])
    ex, ey = px - u0x, py - u0y
    f = ex * ex + ey * ey
    for j in range(m):
        r = np.maximum(b[j] - ax[j] * px - ay[j] * py, 0.0)
        f += w * (r * r)
    cols = np.arange(f.shape[-1])
    best = f.argmin(axis=0)
    bx, by = px[best, cols], py[best, cols]
    # F is large (~w b^2) while candidates near the optimum differ in F by ~|du|^2, below
    # its rounding: compare again through F(u) - F(best), free of cancellation.
    dx, dy = px - bx, py - by
    df = dx * (px + bx - 2.0 * u0x) + dy * (py + by - 2.0 * u0y)
    for j in range(m):
        step = ax[j] * dx + ay[j] * dy
        vb = b[j] - ax[j] * bx - ay[j] * by
        v = vb - step
        rb, r = np.maximum(vb, 0.0), np.maximum(v, 0.0)
        df += w * np.where((v > 0.0) & (vb > 0.0), -step, r - rb) * (r + rb)
    best = df.argmin(axis=0)
    return px[best, cols], py[best, cols]


# ---------------------------------------------------------------------------------------
# Input handling.
# ---------------------------------------------------------------------------------------


def _within(x: np.ndarray) -> np.ndarray:
    """Elementwise: finite and |x| <= MAX_MAGNITUDE (False for NaN)."""
    return np.abs(x) <= MAX_MAGNITUDE


def _check_bounds(lb: np.ndarray, ub: np.ndarray) -> None:
    finite = _within(lb) & _within(ub)
    if not finite.all():
        k = np.argwhere(~finite)[0]
        raise ValueError(
            f"lb and ub must be finite with magnitude <= {MAX_MAGNITUDE:g} (actuator bounds are "
            f"always hard); got lb={lb[tuple(k)]}, ub={ub[tuple(k)]} at index "
            f"{tuple(int(i) for i in k)}"
        )
    bad = lb > ub
    if bad.any():
        k = np.argwhere(bad)[0]
        raise ValueError(
            f"lb must be <= ub elementwise; got lb={lb[tuple(k)]} > ub={ub[tuple(k)]} at index "
            f"{tuple(int(i) for i in k)}"
        )


def _validate_solver(solver: str, solver_options: Mapping[str, Any] | None) -> None:
    if solver == "exact":
        if solver_options:
            raise ValueError(
                f"solver_options only apply to qpsolvers backends, got {dict(solver_options)} "
                "with solver='exact'"
            )
        return
    if solver not in qpsolvers.available_solvers:
        choices = ", ".join(repr(s) for s in ["exact", *qpsolvers.available_solvers])
        raise ValueError(f"unknown solver {solver!r}; expected one of {choices}")


def solve_cbf_qp(
    u_nom: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    row_mask: np.ndarray | None = None,
    *,
    solver: str = "exact",
    slack_weight: float = 1e4,
    feas_tol: float = 1e-9,
    solver_options: Mapping[str, Any] | None = None,
) -> QPResult:
    """Solve the CBF-QP of eq. (13) for a batch of followers.

    Args:
        u_nom: nominal inputs (v, omega), shape (..., 2).
        A: CBF rows L_G h_j, shape (..., m, 2); m may be 0.
        b: right-hand sides -alpha(h_j) - dh_j/dt, shape (..., m).
        lb, ub: finite actuator bounds broadcastable to (..., 2), lb <= ub.
        row_mask: bool (..., m), False drops the row (e.g. leader not seen); None keeps all.
        solver: "exact" (closed form, vectorised) or a name in qpsolvers.available_solvers.
        slack_weight: weight w of the squared slacks in the relaxed QP.
        feas_tol: distance by which a candidate may violate a (normalised) row or the box.
        solver_options: keyword arguments passed to qpsolvers.solve_problem.

    Leading batch dimensions of all inputs broadcast against each other. See the module
    docstring for the algorithm and the infeasibility and non-finite-input policies.
    """
    _validate_solver(solver, solver_options)
    if not 0 < slack_weight <= MAX_MAGNITUDE:
        raise ValueError(
            f"slack_weight must be finite, > 0 and <= {MAX_MAGNITUDE:g}, got {slack_weight!r}"
        )
    if not (math.isfinite(feas_tol) and feas_tol > 0):
        raise ValueError(f"feas_tol must be finite and > 0, got {feas_tol!r}")
    w, tol = float(slack_weight), float(feas_tol)

    u_nom = np.asarray(u_nom, dtype=np.float64)
    A = np.asarray(A, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    lb = np.asarray(lb, dtype=np.float64)
    ub = np.asarray(ub, dtype=np.float64)
    if u_nom.ndim < 1 or u_nom.shape[-1] != 2:
        raise ValueError(f"u_nom must have shape (..., 2), got {u_nom.shape}")
    if A.ndim < 2 or A.shape[-1] != 2:
        raise ValueError(f"A must have shape (..., m, 2), got {A.shape}")
    m = A.shape[-2]
    if b.ndim < 1 or b.shape[-1] != m:
        raise ValueError(f"b must have shape (..., m) with m={m} rows as in A, got {b.shape}")
    shapes = [u_nom.shape[:-1], A.shape[:-2], b.shape[:-1]]
    if row_mask is not None:
        row_mask = np.asarray(row_mask)
        if row_mask.dtype != np.bool_ or row_mask.ndim < 1 or row_mask.shape[-1] != m:
            raise ValueError(
                f"row_mask must be a bool array of shape (..., m) with m={m}, got dtype "
                f"{row_mask.dtype} and shape {row_mask.shape}"
            )
        shapes.append(row_mask.shape[:-1])
    for name, bound in (("lb", lb), ("ub", ub)):
        if bound.ndim >= 1 and bound.shape[-1] not in (1, 2):
            raise ValueError(f"{name} must be broadcastable to (..., 2), got shape {bound.shape}")
        shapes.append(bound.shape[:-1])
    try:
        batch = np.broadcast_shapes(*shapes)
    except ValueError:
        raise ValueError(
            "leading (batch) dimensions do not broadcast: u_nom "
            f"{u_nom.shape}, A {A.shape}, b {b.shape}, lb {lb.shape}, ub {ub.shape}"
            + ("" if row_mask is None else f", row_mask {row_mask.shape}")
        ) from None
    n = math.prod(batch)

    if solver == "exact" and n == 1:
        return _solve_single(u_nom, A, b, lb, ub, row_mask, batch, m, w, tol)

    if n == 0:
        _check_bounds(*np.broadcast_arrays(lb, ub))
        return QPResult(
            u=np.zeros(batch + (2,)),
            status=np.zeros(batch, dtype=np.int8),
            slack=np.zeros(batch + (m,)),
        )
    if lb.ndim <= 1 and ub.ndim <= 1:  # shared bounds: plain floats broadcast for free
        lbx, lby, ubx, uby = _shared_bounds(lb, ub)
        lb2 = np.array([lbx, lby])
        ub2 = np.array([ubx, uby])
    else:
        lb2 = _batched(lb, batch + (2,)).reshape(n, 2)
        ub2 = _batched(ub, batch + (2,)).reshape(n, 2)
        _check_bounds(lb2, ub2)
        lbx, lby, ubx, uby = lb2[:, 0], lb2[:, 1], ub2[:, 0], ub2[:, 1]
    box = (lbx, lby, ubx, uby)
    u0 = _batched(u_nom, batch + (2,)).reshape(n, 2)
    A2 = _batched(A, batch + (m, 2)).reshape(n, m, 2)
    b2 = _batched(b, batch + (m,)).reshape(n, m)
    mask = None if row_mask is None else _batched(row_mask, batch + (m,)).reshape(n, m)

    # Masked and invalid rows become (0, 0) . u >= -1: always satisfied, no line, no slack.
    # A max and a min in range prove every entry in range; otherwise find the culprits.
    invalid = None
    if not (_all_within(u0) and _all_within(A2) and _all_within(b2)):
        active = np.ones((n, m), dtype=bool) if mask is None else mask
        row_bad = ~(_within(A2).all(axis=-1) & _within(b2)) & active
        invalid = ~_within(u0).all(axis=-1) | row_bad.any(axis=-1)
        if invalid.any():
            mask = active & ~invalid[:, None]
            u0 = np.where(invalid[:, None], 0.0, u0)
        else:
            invalid = None  # only masked rows were out of range
    u0x, u0y = u0[:, 0], u0[:, 1]
    if mask is None:
        ax = [A2[:, j, 0] for j in range(m)]
        ay = [A2[:, j, 1] for j in range(m)]
        bb = [b2[:, j] for j in range(m)]
    else:
        ax = [np.where(mask[:, j], A2[:, j, 0], 0.0) for j in range(m)]
        ay = [np.where(mask[:, j], A2[:, j, 1], 0.0) for j in range(m)]
        bb = [np.where(mask[:, j], b2[:, j], -1.0) for j in range(m)]

    with np.errstate(all="ignore"):  # absurd magnitudes are caught by the guard below
        if solver == "exact":
            ux, uy, feasible = _hard_qp(_NUMPY_OPS, u0x, u0y, ax, ay, bb, box, 0.0)
            relaxed = ~feasible
            # The rare instances with an empty polygon: loosen the rows by feas_tol, and
            # if still empty soften them (each stage on the remaining subset only).
            for stage in ("loosened", "relaxed"):
                idx = np.flatnonzero(relaxed)
                if idx.size == 0:
                    break
                args = _subset(idx, u0x, u0y, ax, ay, bb, box)
                if stage == "loosened":
                    lx, ly, ok = _hard_qp(_NUMPY_OPS, *args, tol)
                    ux[idx], uy[idx] = lx, ly  # overwritten below where still infeasible
                    relaxed[idx] = ~ok
                else:
                    ux[idx], uy[idx] = _relaxed_qp(*args, w)
        else:
            skip = np.zeros(n, dtype=bool) if invalid is None else invalid
            ux, uy, relaxed = _solve_qpsolvers(
                u0x, u0y, ax, ay, bb, box, skip, w, tol, solver, dict(solver_options or {})
            )
        u = np.empty((n, 2))
        u[:, 0], u[:, 1] = ux, uy
        slack = np.empty((n, m))
        for j in range(m):
            slack[:, j] = np.maximum(bb[j] - ax[j] * ux - ay[j] * uy, 0.0)
        status = relaxed.astype(np.int8)  # OPTIMAL = 0, RELAXED = 1
        if not math.isfinite(float(u.sum()) + float(slack.sum())):
            bad = ~(np.isfinite(u).all(axis=-1) & np.isfinite(slack).all(axis=-1))
            invalid = bad if invalid is None else invalid | bad
    if invalid is not None and invalid.any():
        u[invalid] = np.clip(0.0, np.broadcast_to(lb2, (n, 2)), np.broadcast_to(ub2, (n, 2)))[
            invalid
        ]
        slack[invalid] = 0.0
        status[invalid] = QPStatus.INVALID
    return QPResult(
        u=u.reshape(batch + (2,)),
        status=status.reshape(batch),
        slack=slack.reshape(batch + (m,)),
    )


def _subset(idx: np.ndarray, u0x: Any, u0y: Any, ax: Rows, ay: Rows, bb: Rows, box: Any) -> tuple:
    """The instances idx of the component arrays (bounds may be shared floats)."""

    def sub(x: Any) -> Any:
        return x[idx] if np.ndim(x) else x

    return (
        u0x[idx],
        u0y[idx],
        [x[idx] for x in ax],
        [x[idx] for x in ay],
        [x[idx] for x in bb],
        tuple(sub(x) for x in box),
    )


def _all_within(x: np.ndarray) -> bool:
    # Two reductions and no temporary; NaN fails both comparisons.
    return x.size == 0 or bool(x.max() <= MAX_MAGNITUDE and x.min() >= -MAX_MAGNITUDE)


def _batched(x: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    return x if x.shape == shape else np.broadcast_to(x, shape)


def _shared_bounds(lb: np.ndarray, ub: np.ndarray) -> tuple[float, float, float, float]:
    """(lbx, lby, ubx, uby) as floats from bounds of shape (), (1,) or (2,), validated."""
    lo, hi = lb.ravel().tolist(), ub.ravel().tolist()
    lo, hi = (lo * 2 if len(lo) == 1 else lo), (hi * 2 if len(hi) == 1 else hi)
    for k in range(2):
        if not (abs(lo[k]) <= MAX_MAGNITUDE and abs(hi[k]) <= MAX_MAGNITUDE and lo[k] <= hi[k]):
            _check_bounds(np.asarray(lo), np.asarray(hi))
    return lo[0], lo[1], hi[0], hi[1]


def _solve_single(
    u_nom: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    row_mask: np.ndarray | None,
    batch: tuple[int, ...],
    m: int,
    w: float,
    tol: float,
) -> QPResult:
    """One exact QP on Python floats (same core as the batched path)."""
    box = _shared_bounds(lb, ub)
    u0x, u0y = u_nom.ravel().tolist()
    flat = A.ravel().tolist()
    ax, ay, bb = flat[0::2], flat[1::2], b.ravel().tolist()
    active = [True] * m if row_mask is None else row_mask.ravel().tolist()
    big = MAX_MAGNITUDE
    finite = abs(u0x) <= big and abs(u0y) <= big
    for j in range(m):
        if not active[j]:
            ax[j], ay[j], bb[j] = 0.0, 0.0, -1.0
        elif not (abs(ax[j]) <= big and abs(ay[j]) <= big and abs(bb[j]) <= big):
            finite = False
    status = QPStatus.OPTIMAL
    ux = uy = math.nan
    if finite:
        ux, uy, feasible = _hard_qp(_SCALAR_OPS, u0x, u0y, ax, ay, bb, box, 0.0)
        if not feasible:  # empty polygon: loosen the rows by feas_tol
            ux, uy, feasible = _hard_qp(_SCALAR_OPS, u0x, u0y, ax, ay, bb, box, tol)
        if not feasible:
            status = QPStatus.RELAXED
            with np.errstate(all="ignore"):  # absurd magnitudes are caught just below
                rx, ry = _relaxed_qp(
                    [u0x], [u0y], [[x] for x in ax], [[y] for y in ay], [[v] for v in bb], box, w
                )
            ux, uy = float(rx[0]), float(ry[0])
        slack = [max(bb[j] - ax[j] * ux - ay[j] * uy, 0.0) for j in range(m)]
        finite = math.isfinite(ux) and math.isfinite(uy) and all(map(math.isfinite, slack))
    if not finite:
        status = QPStatus.INVALID
        ux, uy = min(max(0.0, box[0]), box[2]), min(max(0.0, box[1]), box[3])
        slack = [0.0] * m
    return QPResult(
        u=np.array([ux, uy]).reshape(batch + (2,)),
        status=np.array(status, dtype=np.int8).reshape(batch),
        slack=np.array(slack, dtype=np.float64).reshape(batch + (m,)),
    )


# ---------------------------------------------------------------------------------------
# General path through qpsolvers, one instance at a time.
# ---------------------------------------------------------------------------------------


def _solve_qpsolvers(
    u0x: np.ndarray,
    u0y: np.ndarray,
    ax: Rows,
    ay: Rows,
    bb: Rows,
    box: tuple[Any, Any, Any, Any],
    skip: np.ndarray,
    w: float,
    tol: float,
    solver: str,
    options: dict[str, Any],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The same hard QP and slack QP as the exact path, solved by qpsolvers.

    Instances flagged in ``skip`` (invalid input) are not solved; their output is replaced
    by the caller.
    """
    n = len(skip)
    import scipy.sparse as spa  # a qpsolvers dependency

    dense = solver in qpsolvers.dense_solvers

    def mat(M: np.ndarray) -> Any:
        if dense:
            return M
        # Dense pattern straight into CSC: far cheaper than scipy's generic conversion.
        r, c = M.shape
        return spa.csc_matrix(
            (M.ravel(order="F"), np.tile(np.arange(r), c), np.arange(0, r * c + 1, r)),
            shape=(r, c),
        )

    m = len(bb)
    lbf = np.broadcast_to(np.stack(np.broadcast_arrays(*box[:2]), axis=-1), (n, 2))
    ubf = np.broadcast_to(np.stack(np.broadcast_arrays(*box[2:]), axis=-1), (n, 2))
    A = np.zeros((n, m, 2))
    b = np.zeros((n, m))
    for j in range(m):
        A[:, j, 0], A[:, j, 1], b[:, j] = ax[j], ay[j], bb[j]
    u0 = np.stack([u0x, u0y], axis=-1)
    box_rows = np.vstack([np.eye(2), -np.eye(2)])  # u <= ub, -u <= -lb
    P_hard = mat(2.0 * np.eye(2))
    P_slack = mat(np.diag(np.concatenate([[2.0, 2.0], np.full(m, 2.0 * w)])))
    ux, uy = np.zeros(n), np.zeros(n)
    relaxed = np.zeros(n, dtype=bool)
    for i in np.flatnonzero(~skip):
        lb_i, ub_i = lbf[i], ubf[i]
        nrm = np.hypot(A[i, :, 0], A[i, :, 1])
        live = nrm > _DEGENERATE_ROW_NORM
        N = A[i, live] / nrm[live, None]
        G = mat(np.vstack([-N, box_rows]))
        c = b[i, live] / nrm[live]
        x = None
        # Hard QP over unit-normal rows n . u >= c, then with the rows loosened by feas_tol
        # (the stages of the exact path). Degenerate rows (incl. masked and invalid ones)
        # decide feasibility on their own.
        for loosen, which in ((0.0, "hard"), (tol, "loosened hard")):
            if x is None and np.all(b[i, ~live] <= loosen):
                h = np.concatenate([loosen - c, ub_i, -lb_i])
                problem = qpsolvers.Problem(P_hard, -2.0 * u0[i], G, h)
                x = _run(problem, solver, options, i, which, allow_infeasible=True)
        if x is None:
            relaxed[i] = True
            # Variables (u, s): a_j . u + s_j >= b_j, s >= 0, lb <= u <= ub.
            eye = np.eye(m)
            G = np.zeros((2 * m + 4, 2 + m))
            G[:m, :2], G[:m, 2:] = -A[i], -eye
            G[m : 2 * m, 2:] = -eye
            G[2 * m :, :2] = box_rows
            h = np.concatenate([-b[i], np.zeros(m), ub_i, -lb_i])
            q = np.concatenate([-2.0 * u0[i], np.zeros(m)])
            problem = qpsolvers.Problem(P_slack, q, mat(G), h)
            x = _run(problem, solver, options, i, "slack", allow_infeasible=False)
        ux[i] = min(max(x[0], lb_i[0]), ub_i[0])
        uy[i] = min(max(x[1], lb_i[1]), ub_i[1])
    return ux, uy, relaxed


def _run(
    problem: Any, solver: str, options: dict[str, Any], i: int, which: str, allow_infeasible: bool
) -> np.ndarray | None:
    """Solve one problem; None if the solver reports it infeasible."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        solution = qpsolvers.solve_problem(problem, solver=solver, **options)
    if solution.found and solution.x is not None and np.all(np.isfinite(solution.x)):
        for warning in caught:  # warnings about a usable solution are the caller's business
            warnings.warn_explicit(
                warning.message, warning.category, warning.filename, warning.lineno
            )
        return np.asarray(solution.x, dtype=np.float64)
    status = solution.extras.get("status") if isinstance(solution.extras, dict) else None
    # Without a status we cannot tell infeasibility from failure; the slack QP then decides.
    if allow_infeasible and (status is None or "infeasible" in str(status).lower()):
        return None
    raise RuntimeError(
        f"{solver} failed on the {which} QP of instance {i} (status {status}); "
        "loosen solver_options or use solver='exact'"
    )
