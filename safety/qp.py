"""The CBF-QP safety filter, eq. (13), solved exactly (compiled) or through qpsolvers.

For every follower the filter returns the input ``u = (v, omega)`` closest to the nominal
input ``u_nom`` that satisfies the control-barrier-function rows of eq. (13) and the
actuator bounds::

    u* = argmin ||u - u_nom||^2   s.t.   A u >= b       (one row per leader, maskable)
                                        lb <= u <= ub  (actuator bounds, always hard)

Row ``j`` is ``L_G h_j . u >= -alpha(h_j) - dh_j/dt``. The problem has two variables and
one row per visible leader (two in the formations of the paper) plus any further rows a caller
adds (a collision row per neighbour, say), so ``solver="exact"`` solves it exactly (compiled,
``visform.safety.qp_kernel``), over any number of leading batch dimensions: by enumerating
candidates for up to two rows, and row by row (hard QP) and by Newton's method over pieces (relaxed
QP) for more, both exact and a few passes over the rows in practice. Any solver name in
``qpsolvers.available_solvers`` solves the same problems one at a time and is the reference
the exact solver is tested against.

Exact algorithm, up to two rows (hard QP). The feasible set is a convex polygon and the cost is
strictly convex, so the optimum ``u*`` is unique. By the KKT conditions ``u* - u_nom`` is a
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
feasible candidate of least cost; no feasible candidate means the polygon is empty. Rows are
first scaled to unit normals, so distances are in input space. Every candidate is clipped
into the box and is feasible if every active row holds there up to rounding slack (1e-12
relative to the size of the row offset and of the box). A row with ``||a_j|| <= 1e-12`` is
degenerate: it gives no line and holds iff ``b_j <= 0``. Parallel rows
(``|sin angle| <= 1e-12``) give no intersection; a line that misses the box gives no
candidate. Lines are parametrised from their point nearest the box centre and costs are
taken relative to it, so the arithmetic stays at the scale of the box even for a distant
``u_nom`` or an intersection of nearly parallel rows.

Exact algorithm, more rows (hard QP, row by row). The enumeration costs O(m^3); instead the
rows are added one at a time (as in Seidel's incremental linear programming). Let ``P_k`` be
the polygon of the box and the first ``k`` rows taken and ``x_k`` its optimum (``x_0`` the
box projection). If ``x_{k-1}`` satisfies row ``k`` it is also ``x_k``: it is the least cost
over a larger set and lies in the smaller one. If not, either ``P_k`` is empty or ``x_k`` lies
on row ``k``'s line: were it strictly inside the half-plane, the points of the segment from
``x_k`` towards ``x_{k-1}`` next to ``x_k`` would be in ``P_k`` (it is convex) and cheaper
(the cost is strictly convex and ``x_{k-1}`` is cheaper than ``x_k``). On the line
``u = q + s d`` the box and each earlier row are an interval of ``s`` and the cost is a
parabola in ``s`` with its vertex at ``s0 = d . (u_nom - q)``, so ``x_k`` is ``s0`` clamped to
the intersection of the intervals. If that intersection is empty, ``P_k`` is empty: a point
``y`` of ``P_k`` would make the segment from ``y`` to ``x_{k-1}`` (inside ``P_{k-1}``) cross
the line inside ``P_{k-1}``. A row costs O(1) when it holds and O(k) when it moves the
optimum, O(m^2) at worst; the row most violated at the box projection is taken first (it is
likely active at the optimum, so the later rows tend to hold). Unit normals, degenerate and
parallel rows, the line parametrisation and the rounding slack are as above; the slack only
decides whether an interval is empty, the optimum is clamped to the exact one (so the slack
never slides the optimum along two nearly parallel rows, which the enumeration's exact
intersections do not either).

Tolerance. If the polygon is empty, the same solver is run once more with every row loosened
by the distance ``feas_tol`` (``a_j . u >= b_j - feas_tol ||a_j||``; a degenerate row then
holds iff ``b_j <= feas_tol``). If that polygon is nonempty the status is ``OPTIMAL`` and
``u`` is its exact optimum, which violates the rows by at most ``feas_tol``; this keeps
rounding-level infeasibility (a row through a box corner, a CBF row at an actuator limit)
from flipping the status. The second run is skipped when it cannot succeed: when a row misses
the box even loosened, and (more than two rows) when the row-by-row run's proof of emptiness
survives the loosening. That proof is an empty interval ``[lo, hi]``, ``lo > hi``, on row
``k``'s line, with ``x_{k-1}`` outside row ``k``. Loosening every row by ``L`` moves the line by
``L`` and each end of the interval by at most ``2 L / rate`` (``rate``: how fast the row or box
side bounding that end moves along the line, ``|n_i . d|`` or ``|d_x|``, ``|d_y|``), and
keeps ``x_{k-1}`` outside row ``k`` while ``L`` is below its violation; so for
``L < (lo - hi) / (2 / rate_lo + 2 / rate_hi)`` the loosened polygon is empty too, by the same
argument. Half of that bound is compared with ``feas_tol``.

Infeasibility policy. If even the loosened polygon is empty, the CBF rows are softened and
the actuator bounds kept hard::

    min ||u - u_nom||^2 + slack_weight * sum_j s_j^2   s.t.  A u + s >= b,  s >= 0,
                                                           lb <= u <= ub

which is always feasible. The status is ``RELAXED`` and the reported ``slack`` is the row
violation ``max(0, b - A u)`` of the returned input (for every status). With the optimal
slack eliminated the cost is ``F(u) = ||u - u_nom||^2 + w sum_j max(0, b_j - a_j . u)^2``,
convex, piecewise quadratic and continuously differentiable. Where the rows with positive
violation ``r_j = b_j - a_j . u`` are the set ``V``, ``F`` equals the strictly convex
quadratic ``Q_V(u) = ||u - u_nom||^2 + w sum_{j in V} r_j^2``, and its gradient is
``Q_V``'s: a row with ``r_j = 0`` contributes neither value nor gradient, in or out of
``V``. So a point is the optimum iff it minimises ``Q_V`` over the box for ``V`` its own set
of violated rows (the KKT conditions of the two problems coincide there). The box minimiser
of ``Q_V`` is in closed form: the plane minimiser solves ``(I + w sum_V a_j a_j^T) (u - o) =
(u_nom - o) + w sum_V r_j(o) a_j`` for any point ``o`` (the 2x2 determinant and adjugate
expanded by Lagrange's identity, free of cancellation); the minimiser along a box edge is a
ratio, clamped to the edge; if the plane minimiser is outside the box, the box minimiser is on
an edge it lies beyond (from any other edge a step towards it enters the box and lowers
``Q_V``), the one of least ``Q_V`` if there are two.

For up to two rows the exact solver enumerates the set ``V`` (all ``2^m`` subsets) and the
active box face (interior or one of the four edges; corners arise from clamping), minimises
each ``Q_V`` on its face, clamps into the box, evaluates the true ``F`` and keeps the least
(comparing a second time through ``F(u) - F(best)``, since near-optimal candidates differ in
``F`` by less than its rounding). At the optimum the rows with positive violation and the
active box face form one of these pieces, so the optimum is a candidate.

For more rows (``2^m`` pieces would be hopeless at 16) it runs Newton's method over the
pieces: from ``u`` (first the box projection of ``u_nom``), ``V`` = the rows violated at ``u``
and ``p`` = the box minimiser of ``Q_V``, computed as a step from ``o = u`` so a far-away
``u_nom`` costs no accuracy. If the rows violated at ``p`` are ``V`` (each residual's sign up
to rounding, 1e-12 of its terms), ``p`` is the optimum and is returned. Otherwise ``d = p - u``
is a descent direction of ``F``: ``Q_V`` matches ``F`` to first order at ``u`` and is
strongly convex, so ``grad F(u) . d <= -2 ||d||^2``. The first two steps go to ``p``; later
ones go to ``p`` if ``F(p) < F(u)`` (computed as a difference without cancellation) and
otherwise to the exact minimiser of ``F`` on the segment, a convex piecewise quadratic in the
step length whose derivative is linear between the breakpoints where a row changes sign
(each changes once along a line; they are walked in order). From the third step on ``F``
decreases strictly at each one and the exact line search drives the steps to zero, so ``u``
approaches the optimum ``u*``; once every violated set lies between ``{r_j(u*) > 0}`` and
``{r_j(u*) >= 0}``, ``u*`` itself is the box minimiser of ``Q_V`` and is accepted: the
method ends after finitely many steps at the exact piece. Measured: 3.3 iterations (the last
one accepting) on average and 8 at most over 4096 infeasible 16-row instances (those of
``scripts/qp_speed.py``), 9 at most over 36 000 degenerate ones of 3-16 rows (those of
``tests/test_qp_kernel.py``); after 64 (never met) it returns the better of ``u`` and ``p``.

The qpsolvers path runs the same three stages (hard, loosened, slack QP in the variables
``(u, s)``), with the solver deciding feasibility.

Non-finite input. An instance with NaN, inf or a magnitude above ``MAX_MAGNITUDE`` (1e100,
beyond which the arithmetic could overflow) in ``u_nom`` or in an active row of ``A`` or
``b`` gets status ``INVALID`` and the braking action ``clip((0, 0), lb, ub)`` with zero slack;
the other instances of the batch are unaffected and the call does not raise. Masked rows
are ignored entirely, whatever they contain. Non-finite (or out-of-range) bounds or
``lb > ub`` are a configuration error and raise ``ValueError``.

(Over 400 lines because this docstring is where the exact algorithms are derived, once.)
"""

from __future__ import annotations

import enum
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import qpsolvers

from visform.safety.qp_kernel import DEGENERATE_ROW_NORM, MAX_MAGNITUDE, qp_many

Rows = list  # one component array per row (the qpsolvers path)

__all__ = ["MAX_MAGNITUDE", "QPStatus", "QPResult", "solve_cbf_qp"]


class QPStatus(enum.IntEnum):
    """Outcome of one CBF-QP, eq. (13), and of the step around it (``visform.safety.filter``): a
    step whose QP was feasible is ``COASTING`` when a leader's row rests on dead reckoning (missed
    in this frame) and ``LOST`` when a leader that should be tracked gave no row at all (the
    shield then runs its recovery; no guarantee holds for that leader). ``solve_cbf_qp`` itself
    returns only the first three."""

    OPTIMAL = 0  # hard QP feasible (possibly after loosening rows by feas_tol) and solved
    RELAXED = 1  # hard QP infeasible; CBF rows softened, bounds kept hard
    INVALID = 2  # non-finite (or > MAX_MAGNITUDE) input: braking clip((0, 0), lb, ub)
    COASTING = 3  # feasible; a leader's row from dead reckoning (not detected in this frame)
    LOST = 4  # feasible for the rows there are; a leader gave no row (recovery running)


#: The statuses of a step whose QP was feasible: the shield's guarantee applies to its rows.
FEASIBLE_STATUSES = (QPStatus.OPTIMAL, QPStatus.COASTING, QPStatus.LOST)


@dataclass(frozen=True)
class QPResult:
    """Solution of a batch of CBF-QPs, eq. (13)."""

    u: np.ndarray  # (..., 2) float64, finite, inside [lb, ub]
    status: np.ndarray  # (...,) int8 QPStatus values
    slack: np.ndarray  # (..., m) float64 >= 0, max(0, b - A u) of u (0 for masked rows)


# ---------------------------------------------------------------------------------------
# Input handling. The exact solver itself is ``visform.safety.qp_kernel`` (compiled).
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


def validate_solver(solver: str, solver_options: Mapping[str, Any] | None) -> None:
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
        solver: "exact" (compiled, batched) or a name in qpsolvers.available_solvers.
        slack_weight: weight w of the squared slacks in the relaxed QP.
        feas_tol: distance by which the rows are loosened when their polygon is empty.
        solver_options: keyword arguments passed to qpsolvers.solve_problem.

    Leading batch dimensions of all inputs broadcast against each other. See the module
    docstring for the algorithm and the infeasibility and non-finite-input policies.
    """
    validate_solver(solver, solver_options)
    if not 0 < slack_weight <= MAX_MAGNITUDE:
        raise ValueError(
            f"slack_weight must be finite, > 0 and <= {MAX_MAGNITUDE:g}, got {slack_weight!r}"
        )
    if not (math.isfinite(feas_tol) and feas_tol > 0):
        raise ValueError(f"feas_tol must be finite and > 0, got {feas_tol!r}")
    slack_weight, tol = float(slack_weight), float(feas_tol)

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

    if n == 0:
        _check_bounds(*np.broadcast_arrays(lb, ub))
        return QPResult(
            u=np.zeros(batch + (2,)),
            status=np.zeros(batch, dtype=np.int8),
            slack=np.zeros(batch + (m,)),
        )
    lb2 = np.ascontiguousarray(_batched(lb, batch + (2,)).reshape(n, 2))
    ub2 = np.ascontiguousarray(_batched(ub, batch + (2,)).reshape(n, 2))
    _check_bounds(lb2, ub2)
    u0 = np.ascontiguousarray(_batched(u_nom, batch + (2,)).reshape(n, 2))
    A2 = np.ascontiguousarray(_batched(A, batch + (m, 2)).reshape(n, m, 2))
    b2 = np.ascontiguousarray(_batched(b, batch + (m,)).reshape(n, m))
    mask = (
        np.ones((n, m), dtype=bool)
        if row_mask is None
        else np.ascontiguousarray(_batched(row_mask, batch + (m,)).reshape(n, m))
    )
    if solver == "exact":
        u, status, slack = np.empty((n, 2)), np.empty(n, dtype=np.int8), np.empty((n, m))
        qp_many(u0, A2, b2, mask, lb2, ub2, slack_weight, tol, u, status, slack)
    else:
        u, status, slack = _solve_general(
            u0, A2, b2, mask, lb2, ub2, slack_weight, tol, solver, dict(solver_options or {})
        )
    return QPResult(
        u=u.reshape(batch + (2,)),
        status=status.reshape(batch),
        slack=slack.reshape(batch + (m,)),
    )


def _solve_general(u0, A2, b2, mask, lb2, ub2, slack_weight, tol, solver, options):
    """The qpsolvers path with the exact path's input policy (masked rows ignored, non-finite
    instances INVALID with the braking action)."""
    n, m = b2.shape
    row_bad = ~(_within(A2).all(axis=-1) & _within(b2)) & mask
    invalid = ~_within(u0).all(axis=-1) | row_bad.any(axis=-1)
    active = mask & ~invalid[:, None]
    u0 = np.where(invalid[:, None], 0.0, u0)
    ax = [np.where(active[:, j], A2[:, j, 0], 0.0) for j in range(m)]
    ay = [np.where(active[:, j], A2[:, j, 1], 0.0) for j in range(m)]
    bb = [np.where(active[:, j], b2[:, j], -1.0) for j in range(m)]
    box = (lb2[:, 0], lb2[:, 1], ub2[:, 0], ub2[:, 1])
    with np.errstate(all="ignore"):  # absurd magnitudes are caught by the guard below
        ux, uy, relaxed = _solve_qpsolvers(
            u0[:, 0], u0[:, 1], ax, ay, bb, box, invalid, slack_weight, tol, solver, options
        )
        u = np.stack((ux, uy), axis=-1)
        slack = np.empty((n, m))
        for j in range(m):
            slack[:, j] = np.maximum(bb[j] - ax[j] * ux - ay[j] * uy, 0.0)
    status = relaxed.astype(np.int8)  # OPTIMAL = 0, RELAXED = 1
    bad = ~(np.isfinite(u).all(axis=-1) & np.isfinite(slack).all(axis=-1)) | invalid
    if bad.any():
        u[bad] = np.clip(0.0, lb2, ub2)[bad]
        slack[bad] = 0.0
        status[bad] = QPStatus.INVALID
    return u, status, slack


def _batched(x: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    return x if x.shape == shape else np.broadcast_to(x, shape)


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
    slack_weight: float,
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
    ux, uy = np.zeros(n), np.zeros(n)
    relaxed = np.zeros(n, dtype=bool)
    for i in np.flatnonzero(~skip):
        lb_i, ub_i = lbf[i], ubf[i]
        nrm = np.hypot(A[i, :, 0], A[i, :, 1])
        # A row that holds over the whole box cannot bind: dropping it leaves the QP (hard or
        # slack) and its optimum unchanged, and keeps Clarabel's equilibration from stalling
        # on a far row (a dense10 state with a row 122 m/s away ran into MaxIterations).
        binding = _can_bind(A[i], b[i], lb_i, ub_i)
        live = (nrm > DEGENERATE_ROW_NORM) & binding
        degenerate = (nrm <= DEGENERATE_ROW_NORM) & binding
        N = A[i, live] / nrm[live, None]
        G = mat(np.vstack([-N, box_rows]))
        c = b[i, live] / nrm[live]
        x = None
        # Hard QP over unit-normal rows n . u >= c, then with the rows loosened by feas_tol
        # (the stages of the exact path). Degenerate rows (incl. masked and invalid ones)
        # decide feasibility on their own.
        for loosen, which in ((0.0, "hard"), (tol, "loosened hard")):
            if x is None and np.all(b[i, degenerate] <= loosen):
                h = np.concatenate([loosen - c, ub_i, -lb_i])
                problem = qpsolvers.Problem(P_hard, -2.0 * u0[i], G, h)
                x = _run(problem, solver, options, i, which, allow_infeasible=True)
        if x is None:
            relaxed[i] = True
            # Variables (u, s): a_j . u + s_j >= b_j, s >= 0, lb <= u <= ub; rows that hold
            # over the whole box keep s_j = 0 at the optimum and are left out.
            Ai, bi = A[i, binding], b[i, binding]
            k = len(bi)
            eye = np.eye(k)
            G = np.zeros((2 * k + 4, 2 + k))
            G[:k, :2], G[:k, 2:] = -Ai, -eye
            G[k : 2 * k, 2:] = -eye
            G[2 * k :, :2] = box_rows
            h = np.concatenate([-bi, np.zeros(k), ub_i, -lb_i])
            q = np.concatenate([-2.0 * u0[i], np.zeros(k)])
            P = mat(np.diag(np.concatenate([[2.0, 2.0], np.full(k, 2.0 * slack_weight)])))
            problem = qpsolvers.Problem(P, q, mat(G), h)
            x = _run(problem, solver, options, i, "slack", allow_infeasible=False)
        ux[i] = min(max(x[0], lb_i[0]), ub_i[0])
        uy[i] = min(max(x[1], lb_i[1]), ub_i[1])
    return ux, uy, relaxed


def _can_bind(a: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """Rows ``a_j . u >= b_j`` that fail somewhere on the box ``lb <= u <= ub``: the least of
    ``a_j . u`` over the box is ``sum_k min(a_jk lb_k, a_jk ub_k)``; a row whose least is at
    least ``b_j`` holds everywhere on it, so it can neither bind nor need slack."""
    least = np.minimum(a * lb, a * ub).sum(axis=1)
    return ~(least >= b)  # NaN rows stay in: the solver reports them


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
