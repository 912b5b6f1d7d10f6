"""Tests for the CBF-QP of eq. (13): the closed-form solver against qpsolvers/Clarabel,
against KKT conditions, and its batching, masking, invalid-input and error behaviour."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import FUZZ_SCALE
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog, nnls

from visform.safety.qp import QPResult, QPStatus, solve_cbf_qp

# Clarabel's defaults leave errors up to ~3e-5 where a bound is active with a near-zero
# multiplier. These bring it to <= 6e-7 on all but ~1 in 10^4 instances (see below);
# tol_gap_rel must be tiny because the slack QP's objective w s^2 is large. Tighter
# absolute tolerances (1e-12) make it stop with AlmostSolved/InsufficientProgress on a few
# in 10^3 slack QPs.
CLARABEL = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-13, "tol_feas": 1e-10, "tol_ktratio": 1e-10}
AGREE = 1e-6  # exact vs Clarabel, on u
BAND = 1e-6  # |feasibility margin| below which the hard-QP status is not compared
FEAS_TOL = 1e-9  # solve_cbf_qp's default
W = 1e4  # solve_cbf_qp's default slack weight

SETTINGS = settings(max_examples=12, deadline=None, database=None)


# ---------------------------------------------------------------------------------------
# Instance generation and independent references.
# ---------------------------------------------------------------------------------------


def _rotate(a: np.ndarray, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * a[:, 0] - s * a[:, 1], s * a[:, 0] + c * a[:, 1]], axis=-1)


def random_instances(rng: np.random.Generator, n: int, m: int):
    """Mixed instances: random, axis-aligned, near-degenerate and near-parallel rows."""
    centre = rng.normal(0.0, 1.0, (n, 2)) * (rng.random((n, 1)) < 0.5)
    half = 10.0 ** rng.uniform(-1.5, 0.5, (n, 2))
    lb, ub = centre - half, centre + half
    u0 = centre + half * rng.uniform(-2.5, 2.5, (n, 2))
    A = np.zeros((n, m, 2))
    b = np.zeros((n, m))
    anchor = centre + half * rng.uniform(-1.2, 1.2, (n, 2))  # rows pass near the box
    for j in range(m):
        kind = rng.integers(0, 5, n) if j == 0 else rng.integers(0, 7, n)
        a = rng.normal(size=(n, 2)) * 10.0 ** rng.uniform(-1, 1, (n, 1))
        axis = rng.integers(0, 2, n)
        a_axis = np.zeros((n, 2))
        a_axis[np.arange(n), axis] = rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(-1, 1, n)
        a = np.where((kind == 1)[:, None], a_axis, a)
        tiny = 10.0 ** rng.uniform(-7, -3, (n, 1))
        a = np.where((kind == 2)[:, None], a * tiny / np.linalg.norm(a, axis=1, keepdims=True), a)
        if j > 0:  # near-parallel or near-antiparallel to row 0
            angle = rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(-6, -2, n)
            flip = np.where(kind == 6, -1.0, 1.0)[:, None]
            scale = 10.0 ** rng.uniform(-1, 1, (n, 1))
            near = flip * scale * _rotate(A[:, 0], angle)
            a = np.where(np.isin(kind, (5, 6))[:, None], near, a)
        norm = np.linalg.norm(a, axis=1)
        offset = rng.normal(0.0, 0.3, n) * half.mean(axis=1) * (rng.random(n) < 0.8)
        b[:, j] = np.einsum("ij,ij->i", a, anchor) + norm * offset
        # Near-degenerate rows: half keep a scaled line near the box, half get an O(1)
        # right-hand side (trivially satisfied or hopeless).
        far = (kind == 2) & (rng.random(n) < 0.5)
        b[:, j] = np.where(far, rng.normal(0.0, 1.0, n), b[:, j])
        A[:, j] = a
    return u0, A, b, lb, ub


def feasibility_margin(A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray):
    """max over the box of min_j (a_j u - b_j) / ||a_j||, capped at 1 (1 when m = 0).

    The maximum of a concave piecewise-linear function over a box sits at a box corner, on
    the box boundary where two rows' distances are equal, or where three are; enumerated
    independently of the QP solver (and checked against linprog below).
    """
    n, m = b.shape
    nrm = np.linalg.norm(A, axis=-1)
    live = nrm > 1e-12
    safe = np.where(live, nrm, 1.0)
    N = np.where(live[..., None], A / safe[..., None], 0.0)
    # A zero row reads 0 >= b: its margin is -b (0 >= b - feas_tol once loosened).
    c = np.where(live, b / safe, b)

    def value(px, py):
        if m == 0:
            return np.ones_like(px)
        return np.minimum(1.0, np.min(N[..., 0] * px[:, None] + N[..., 1] * py[:, None] - c, 1))

    best = np.full(n, -np.inf)
    for cx, cy in itertools.product((lb[:, 0], ub[:, 0]), (lb[:, 1], ub[:, 1])):
        best = np.maximum(best, value(cx, cy))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for i, j in itertools.combinations(range(m), 2):
            d = N[:, i] - N[:, j]  # d . u = c_i - c_j: rows i and j at equal distance
            e = c[:, i] - c[:, j]
            for k, fixed in itertools.product((0, 1), (lb, ub)):
                other = 1 - k
                t = (e - d[:, k] * fixed[:, k]) / d[:, other]
                t = np.clip(np.nan_to_num(t, nan=lb[:, other]), lb[:, other], ub[:, other])
                p = [None, None]
                p[k], p[other] = fixed[:, k], t
                best = np.maximum(best, value(p[0], p[1]))
        for i, j, k in itertools.combinations(range(m), 3):
            M = np.stack([N[:, i] - N[:, j], N[:, i] - N[:, k]], axis=1)
            r = np.stack([c[:, i] - c[:, j], c[:, i] - c[:, k]], axis=1)
            det = np.linalg.det(M)
            ok = np.abs(det) > 1e-12
            p = np.linalg.solve(np.where(ok[:, None, None], M, np.eye(2)), r[..., None])[..., 0]
            p = np.clip(p, lb, ub)
            best = np.maximum(best, value(p[:, 0], p[:, 1]))
    return best


def relaxed_objective(u, u0, A, b, w=W):
    viol = np.maximum(b - np.einsum("...ij,...j->...i", A, u), 0.0)
    return np.sum((u - u0) ** 2, axis=-1) + w * np.sum(viol**2, axis=-1)


def kkt_residual_hard(u, u0, A, b, lb, ub, active_tol=2 * FEAS_TOL):
    """Stationarity residual of the hard QP at u with multipliers >= 0 (NNLS) on the
    constraints active at u; 0 iff the KKT conditions hold (the QP is convex). Rows count as
    active within the solver's tolerance band, since it may use that band."""
    cols = []
    for a, bj in zip(A, b, strict=True):
        nrm = np.linalg.norm(a)
        if nrm > 1e-12 and abs(a @ u - bj) <= active_tol * nrm:
            cols.append(a / nrm)
    for k in range(2):
        e = np.eye(2)[k]
        if u[k] - lb[k] <= active_tol:
            cols.append(e)
        if ub[k] - u[k] <= active_tol:
            cols.append(-e)
    g = 2.0 * (u - u0)
    if not cols:
        return np.linalg.norm(g)
    _, res = nnls(np.array(cols).T, g)
    return res


def relaxed_optimality_gap(u, u0, A, b, lb, ub, w=W, active_tol=1e-12):
    """Distance-like optimality measure for the (C^1, convex) slack objective over the box.

    On the piece of F at u (rows with positive violation) and the face of the box at u, the
    Newton step on the free coordinates is the exact distance to that piece's minimiser;
    a bound held with a gradient pushing into the box is converted to a distance through
    the largest curvature. Both are 0 iff u satisfies the KKT conditions.
    """
    viol = np.maximum(b - A @ u, 0.0)
    grad = 2.0 * (u - u0) - 2.0 * w * (viol @ A)
    on = viol > 0
    H = 2.0 * (np.eye(2) + w * A[on].T @ A[on])
    at_lb = u - lb <= active_tol * (1 + np.abs(lb))
    at_ub = ub - u <= active_tol * (1 + np.abs(ub))
    free = ~(at_lb | at_ub)
    step = np.linalg.solve(H[np.ix_(free, free)], grad[free]) if free.any() else np.zeros(0)
    wrong_sign = np.concatenate([-grad[at_lb & ~at_ub], grad[at_ub & ~at_lb], [0.0]])
    return max(np.linalg.norm(step), np.max(wrong_sign) / np.linalg.norm(H, 2))


def check_result_invariants(res: QPResult, u0, A, b, lb, ub, mask=None):
    m = b.shape[-1]
    assert res.u.dtype == np.float64 and res.slack.dtype == np.float64
    assert res.status.dtype == np.int8
    assert np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.slack))
    assert np.all(res.u >= lb) and np.all(res.u <= ub)
    assert np.all(res.slack >= 0.0)
    viol = np.maximum(b - np.einsum("...ij,...j->...i", A, res.u), 0.0)
    if mask is not None:
        viol = np.where(mask, viol, 0.0)
    valid = res.status != QPStatus.INVALID
    np.testing.assert_allclose(res.slack[valid], viol[valid], rtol=1e-13, atol=1e-12 * (1 + m))
    # OPTIMAL means every active row holds to feas_tol in input-space distance.
    nrm = np.linalg.norm(A, axis=-1)
    live = nrm > 1e-12
    # A degenerate row (||a|| <= 1e-12) is judged by b alone: 0 >= b.
    dist = np.where(live, viol / np.where(live, nrm, 1.0), np.maximum(b, 0.0))
    # Rounding slack: relative to the row's offset and the box's size and position.
    c = np.where(live, b / np.where(live, nrm, 1.0), b)
    box_scale = np.sum(np.abs(ub + lb) + (ub - lb), axis=-1, keepdims=True) / 2
    optimal = res.status == QPStatus.OPTIMAL
    slack_bound = FEAS_TOL + 1e-11 * (1.0 + np.abs(c) + box_scale)
    assert np.all((dist <= slack_bound)[optimal])


# ---------------------------------------------------------------------------------------
# Exact vs Clarabel, and KKT.
# ---------------------------------------------------------------------------------------


def test_feasibility_margin_matches_linprog():
    rng = np.random.default_rng(7)
    for m in (1, 2, 3):
        u0, A, b, lb, ub = random_instances(rng, 40, m)
        ours = feasibility_margin(A, b, lb, ub)
        for i in range(len(b)):
            nrm = np.linalg.norm(A[i], axis=-1)
            # max t  s.t.  n_j . u - t >= c_j,  lb <= u <= ub,  t <= 1
            G = np.hstack([-A[i] / nrm[:, None], np.ones((m, 1))])
            bounds = [(lb[i, 0], ub[i, 0]), (lb[i, 1], ub[i, 1]), (None, 1.0)]
            lp = linprog([0, 0, -1.0], A_ub=G, b_ub=-b[i] / nrm, bounds=bounds, method="highs")
            assert lp.status == 0
            assert ours[i] == pytest.approx(-lp.fun, abs=1e-9)


def clarabel_per_instance(u0, A, b, lb, ub):
    """Clarabel one instance at a time, so a solver failure costs one instance only."""
    n, m = b.shape
    u, status, slack = np.zeros((n, 2)), np.zeros(n, np.int8), np.zeros((n, m))
    failed = np.zeros(n, dtype=bool)
    for i in range(n):
        try:
            r = solve_cbf_qp(
                u0[i], A[i], b[i], lb[i], ub[i], solver="clarabel", solver_options=CLARABEL
            )
        except RuntimeError:  # e.g. MaxIterations: Clarabel cycles on ~1 in 5000 slack QPs
            failed[i] = True
            continue
        u[i], status[i], slack[i] = r.u, r.status, r.slack
    return QPResult(u=u, status=status, slack=slack), failed


def assert_agrees_with_clarabel(u0, A, b, lb, ub, decided=0.97, may_fail=2, tag=()):
    """The exact solver's answers against Clarabel's on statuses away from the feasibility
    boundary (which ``decided`` of the instances must be) and on solutions; Clarabel may
    fail on ``may_fail`` instances."""
    n, m = b.shape
    exact = solve_cbf_qp(u0, A, b, lb, ub)
    ref, failed = clarabel_per_instance(u0, A, b, lb, ub)
    assert failed.sum() <= may_fail, f"Clarabel failed on {failed.sum()} of {n} instances"
    ok = ~failed
    check_result_invariants(exact, u0, A, b, lb, ub)
    check_result_invariants(
        QPResult(u=ref.u[ok], status=ref.status[ok], slack=ref.slack[ok]),
        u0[ok],
        A[ok],
        b[ok],
        lb[ok],
        ub[ok],
    )

    # Status: compared away from the feasibility boundary (margin from an independent LP).
    margin = feasibility_margin(A, b, lb, ub)
    feasible, infeasible = margin > BAND, margin < -BAND
    assert np.mean(feasible | infeasible) > decided  # the boundary band stays a sliver
    assert np.all(exact.status[feasible] == QPStatus.OPTIMAL)
    assert np.all(exact.status[infeasible] == QPStatus.RELAXED)
    assert np.all(ref.status[feasible & ok] == QPStatus.OPTIMAL)
    assert np.all(ref.status[infeasible & ok] == QPStatus.RELAXED)

    # Solutions, hard and relaxed alike, wherever both report the same status (in the
    # band either status is legitimate).
    same = ok & (exact.status == ref.status)
    err = np.max(np.abs(exact.u - ref.u), axis=-1)
    # Clarabel is an interior-point method: with a bound or row active at a near-zero
    # multiplier (or nearly active at the optimum) it stops up to a few 1e-6 short even at
    # these tolerances (~3 per 10^4 instances). Such a disagreement is accepted only when
    # the exact answer is certified optimal on its own (KKT) and has the lower true
    # objective, i.e. the error is demonstrably Clarabel's.
    off = np.flatnonzero(same & (err > AGREE))
    assert len(off) <= max(1, n // 100), (tag, off, err[off])
    for i in off:
        assert err[i] <= 1e-4, (tag, i, err[i])
        scale = 1.0 + np.linalg.norm(u0[i])
        if exact.status[i] == QPStatus.OPTIMAL:
            assert kkt_residual_hard(exact.u[i], u0[i], A[i], b[i], lb[i], ub[i]) <= 1e-9 * scale
            cost_e = np.sum((exact.u[i] - u0[i]) ** 2)
            cost_c = np.sum((ref.u[i] - u0[i]) ** 2)
            assert cost_e <= cost_c + 1e-9 * (1.0 + cost_c)  # Clarabel may be 1e-10 infeasible
        else:
            gap = relaxed_optimality_gap(exact.u[i], u0[i], A[i], b[i], lb[i], ub[i])
            assert gap <= 1e-9 * scale
            f_e = relaxed_objective(exact.u[i], u0[i], A[i], b[i])
            f_c = relaxed_objective(ref.u[i], u0[i], A[i], b[i])
            assert f_e <= f_c * (1 + 1e-12) + 1e-15
    # The reported slacks follow from u (checked above), so they agree as u does.
    row_scale = np.linalg.norm(A, axis=-1)
    slack_err = np.abs(exact.slack - ref.slack)[same]
    dist = np.linalg.norm(exact.u - ref.u, axis=-1)
    assert np.all(slack_err <= row_scale[same] * dist[same, None] + 1e-12)


@pytest.mark.slow
@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), m=st.sampled_from([0, 1, 2]))
def test_exact_agrees_with_clarabel(seed, m):
    rng = np.random.default_rng(seed)
    n = 250
    u0, A, b, lb, ub = random_instances(rng, n, m)
    if m > 0:  # both outcomes are exercised
        margin = feasibility_margin(A, b, lb, ub)
        assert np.any(margin > BAND) and np.any(margin < -BAND)
    assert_agrees_with_clarabel(u0, A, b, lb, ub, tag=(seed, m))


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), m=st.sampled_from([1, 2, 3]))
def test_exact_satisfies_kkt(seed, m):
    rng = np.random.default_rng(seed)
    u0, A, b, lb, ub = random_instances(rng, 150, m)
    res = solve_cbf_qp(u0, A, b, lb, ub)
    check_result_invariants(res, u0, A, b, lb, ub)
    margin = feasibility_margin(A, b, lb, ub)
    for i in range(len(b)):
        scale = 1.0 + np.linalg.norm(u0[i])
        # OPTIMAL iff the polygon, or failing that the polygon with every row loosened by
        # feas_tol, is nonempty (up to rounding).
        if res.status[i] == QPStatus.OPTIMAL:
            assert margin[i] >= -1.1 * FEAS_TOL
            assert kkt_residual_hard(res.u[i], u0[i], A[i], b[i], lb[i], ub[i]) <= 1e-8 * scale
        else:
            assert res.status[i] == QPStatus.RELAXED
            assert margin[i] < -0.5 * FEAS_TOL
            gap = relaxed_optimality_gap(res.u[i], u0[i], A[i], b[i], lb[i], ub[i])
            assert gap <= 1e-9 * scale, gap


_coord = st.floats(-3.0, 3.0, allow_nan=False, width=64)


@st.composite
def single_instance(draw):
    m = draw(st.integers(0, 2))
    lo = np.array([draw(_coord), draw(_coord)])
    width = np.array([draw(st.floats(0.0, 3.0)), draw(st.floats(0.0, 3.0))])
    u0 = np.array([draw(st.floats(-6.0, 6.0)), draw(st.floats(-6.0, 6.0))])
    rows = []
    for _ in range(m):
        scale = draw(st.sampled_from([0.0, 1e-9, 1e-4, 1.0, 30.0]))
        a = scale * np.array([draw(_coord), draw(_coord)])
        rows.append((a, draw(st.floats(-5.0, 5.0))))
    A = np.array([r[0] for r in rows]).reshape(m, 2)
    b = np.array([r[1] for r in rows]).reshape(m)
    return u0, A, b, lo, lo + width


@pytest.mark.slow
@settings(max_examples=400 * FUZZ_SCALE, deadline=None, database=None)
@given(single_instance())
def test_exact_single_instances_kkt(instance):
    """Adversarial single instances (zero rows, flat boxes, axis-aligned, exact ties)."""
    u0, A, b, lb, ub = instance
    res = solve_cbf_qp(u0, A, b, lb, ub)
    check_result_invariants(res, u0, A, b, lb, ub)
    scale = 1.0 + np.linalg.norm(u0)
    if res.status == QPStatus.OPTIMAL:
        assert feasibility_margin(A[None], b[None], lb[None], ub[None])[0] >= -1.1 * FEAS_TOL
        assert kkt_residual_hard(res.u, u0, A, b, lb, ub) <= 1e-8 * scale
    else:
        assert feasibility_margin(A[None], b[None], lb[None], ub[None])[0] < -0.5 * FEAS_TOL
        assert relaxed_optimality_gap(res.u, u0, A, b, lb, ub) <= 1e-9 * scale
    # The batched code path gives the same answer bit for bit.
    batched = solve_cbf_qp(np.stack([u0, u0]), np.stack([A, A]), np.stack([b, b]), lb, ub)
    np.testing.assert_array_equal(batched.u[0], res.u)
    np.testing.assert_array_equal(batched.status[0], res.status)


def test_relaxed_solution_is_global_minimum_of_slack_objective():
    """Compare with a dense grid search over the box (coarse but fully independent)."""
    rng = np.random.default_rng(3)
    u0, A, b, lb, ub = random_instances(rng, 400, 2)
    res = solve_cbf_qp(u0, A, b, lb, ub)
    relaxed = np.flatnonzero(res.status == QPStatus.RELAXED)
    assert len(relaxed) > 20
    g = np.linspace(0.0, 1.0, 201)
    for i in relaxed[:60]:
        gx, gy = np.meshgrid(
            lb[i, 0] + g * (ub[i, 0] - lb[i, 0]), lb[i, 1] + g * (ub[i, 1] - lb[i, 1])
        )
        grid = np.stack([gx.ravel(), gy.ravel()], axis=-1)
        f_grid = relaxed_objective(grid, u0[i], A[i], b[i]).min()
        assert relaxed_objective(res.u[i], u0[i], A[i], b[i]) <= f_grid * (1 + 1e-12) + 1e-12


# ---------------------------------------------------------------------------------------
# Worked examples and degenerate geometry.
# ---------------------------------------------------------------------------------------


def test_worked_examples():
    box = ([-1.0, -1.0], [2.0, 2.0])
    # Interior nominal input already safe.
    r = solve_cbf_qp([0.5, 0.5], [[1.0, 1.0]], [0.0], *box)
    np.testing.assert_array_equal(r.u, [0.5, 0.5])
    assert r.status == QPStatus.OPTIMAL and r.slack.shape == (1,)
    # Projection onto one row.
    r = solve_cbf_qp([1.0, 1.0], [[1.0, 1.0]], [3.0], *box)
    np.testing.assert_allclose(r.u, [1.5, 1.5], atol=1e-15)
    # Projection clamped along the line to the box edge: u_x <= 2 stops it.
    r = solve_cbf_qp([2.0, -1.0], [[1.0, 2.0]], [3.0], *box)
    np.testing.assert_allclose(r.u, [2.0, 0.5], atol=1e-15)
    # Two rows meeting at a vertex.
    r = solve_cbf_qp([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]], [1.0, 0.5], *box)
    np.testing.assert_allclose(r.u, [1.0, 0.5], atol=1e-15)
    # Infeasible row: bounds stay hard, slack reports the violation.
    r = solve_cbf_qp([0.0, 0.0], [[1.0, 0.0]], [3.0], *box)
    assert r.status == QPStatus.RELAXED
    np.testing.assert_allclose(r.u, [2.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(r.slack, [1.0], atol=1e-15)
    # Two conflicting rows inside the box: the slack QP balances them,
    # min (x)^2 + w (1 - x)^2 + w (1 + x)^2  ->  x = 0, both violated by 1.
    r = solve_cbf_qp([0.0, 0.0], [[1.0, 0.0], [-1.0, 0.0]], [1.0, 1.0], [-5, -5], [5, 5])
    assert r.status == QPStatus.RELAXED
    np.testing.assert_allclose(r.u, [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(r.slack, [1.0, 1.0], atol=1e-12)
    # x >= 1 against x <= 0: min x^2 + w (1 - x)^2 + w x^2  ->  x = w / (1 + 2 w).
    r = solve_cbf_qp([0.0, 0.0], [[1.0, 0.0], [-1.0, 0.0]], [1.0, 0.0], [-5, -5], [5, 5])
    assert r.status == QPStatus.RELAXED
    np.testing.assert_allclose(r.u, [W / (1 + 2 * W), 0.0], rtol=0, atol=1e-15)
    # One violated row: min x^2 + w (1 - x)^2 gives x = w / (1 + w), cut by the bound 0.9.
    r = solve_cbf_qp([0.0, 0.0], [[1.0, 0.0]], [1.0], [-5, -5], [0.9, 5])
    assert r.status == QPStatus.RELAXED
    np.testing.assert_allclose(r.u, [0.9, 0.0], atol=1e-15)
    # A weak row 0.01 x >= 1 beyond the bound 60: x = w a b / (1 + w a^2) = 50, interior.
    r = solve_cbf_qp([0.0, 0.0], [[0.01, 0.0]], [1.0], [-5, -5], [60.0, 5])
    assert r.status == QPStatus.RELAXED
    x = W * 0.01 / (1 + W * 1e-4)  # = 50
    np.testing.assert_allclose(r.u, [x, 0.0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.slack, [1.0 - 0.01 * x], rtol=0, atol=1e-14)


@pytest.mark.parametrize("solver", ["exact", "clarabel"])
def test_degenerate_parallel_and_flat_geometry(solver):
    opts = CLARABEL if solver == "clarabel" else None
    tol = 1e-12 if solver == "exact" else AGREE

    def solve(u0, A, b, lb=(-1.0, -1.0), ub=(1.0, 1.0)):
        return solve_cbf_qp(u0, A, b, lb, ub, solver=solver, solver_options=opts)

    # Zero row: holds iff b <= 0; it never moves u.
    r = solve([3.0, 0.2], [[0.0, 0.0]], [-0.5])
    assert r.status == QPStatus.OPTIMAL
    np.testing.assert_allclose(r.u, [1.0, 0.2], atol=tol)
    r = solve([3.0, 0.2], [[0.0, 0.0]], [0.5])
    assert r.status == QPStatus.RELAXED
    np.testing.assert_allclose(r.u, [1.0, 0.2], atol=tol)
    np.testing.assert_allclose(r.slack, [0.5], atol=tol)
    # Identical rows, and a feasible strip between antiparallel rows.
    r = solve([0.0, 0.9], [[0.0, 1.0], [0.0, 1.0]], [0.5, 0.5])
    np.testing.assert_allclose(r.u, [0.0, 0.9], atol=tol)
    r = solve([0.3, -0.9], [[0.0, 1.0], [0.0, -1.0]], [0.2, -0.4])
    assert r.status == QPStatus.OPTIMAL
    np.testing.assert_allclose(r.u, [0.3, 0.2], atol=tol)
    # Empty strip.
    r = solve([0.3, 0.0], [[0.0, 1.0], [0.0, -1.0]], [0.4, -0.2])
    assert r.status == QPStatus.RELAXED  # min y^2 + w (0.4 - y)^2 + w (y - 0.2)^2
    np.testing.assert_allclose(r.u, [0.3, 0.6 * W / (2 * W + 1)], atol=tol)
    # Line touching the box only at a corner, and a line missing it.
    r = solve([0.0, 0.0], [[1.0, 1.0]], [2.0])
    assert r.status == QPStatus.OPTIMAL
    np.testing.assert_allclose(r.u, [1.0, 1.0], atol=tol)
    r = solve([0.0, 0.0], [[1.0, 1.0]], [2.1])
    assert r.status == QPStatus.RELAXED
    # Axis-aligned row on the box boundary, nominal input outside along the line.
    r = solve([1.0, 5.0], [[1.0, 0.0]], [1.0])
    np.testing.assert_allclose(r.u, [1.0, 1.0], atol=tol)
    if solver == "exact":  # a point box (lb == ub): Clarabel has no interior to work in
        r = solve([5.0, 5.0], [[1.0, 0.0]], [0.0], lb=(0.5, 0.5), ub=(0.5, 0.5))
        assert r.status == QPStatus.OPTIMAL
        np.testing.assert_array_equal(r.u, [0.5, 0.5])
        r = solve([5.0, 5.0], [[1.0, 0.0]], [1.0], lb=(0.5, 0.5), ub=(0.5, 0.5))
        assert r.status == QPStatus.RELAXED
        np.testing.assert_array_equal(r.u, [0.5, 0.5])
        np.testing.assert_allclose(r.slack, [0.5], atol=1e-15)


def test_feas_tol_loosens_an_empty_polygon_by_a_distance():
    """An empty polygon is retried with every row loosened by feas_tol, a distance whatever
    the row's scale; the answer is the exact optimum of the loosened problem."""
    u0, box = np.array([0.0, 0.3]), ([-1.0, -1.0], [1.0, 1.0])
    for scale in (1e-6, 1.0, 1e6):
        # x >= 1 + 5e-10 misses the box by less than feas_tol: OPTIMAL on the loosened row
        # x >= 1 + 5e-10 - feas_tol, which it violates by feas_tol.
        r = solve_cbf_qp(u0, [[scale, 0.0]], [scale * (1.0 + 5e-10)], *box)
        assert r.status == QPStatus.OPTIMAL
        np.testing.assert_allclose(r.u, [1.0 - 5e-10, 0.3], rtol=0, atol=1e-15)
        np.testing.assert_allclose(r.slack, [scale * FEAS_TOL], rtol=1e-6)
        r = solve_cbf_qp(u0, [[scale, 0.0]], [scale * (1.0 + 3e-9)], *box)
        assert r.status == QPStatus.RELAXED
        r = solve_cbf_qp(u0, [[scale, 0.0]], [scale * (1.0 + 3e-9)], *box, feas_tol=1e-8)
        assert r.status == QPStatus.OPTIMAL
    # A feasible polygon is solved as given, never loosened.
    r = solve_cbf_qp(u0, [[1.0, 0.0]], [0.5 + 5e-10], *box)
    np.testing.assert_array_equal(r.u, [0.5 + 5e-10, 0.3])
    # Empty by 1e-10 (y <= -1e-10 against y >= 0): the optimum of the loosened problem,
    # (-1, 9e-10), not just any point that violates the rows by less than feas_tol, such as
    # the clipped intersection (0, 0) of the two rows.
    r = solve_cbf_qp(
        [-1.0, 1.0], [[-1e-9, 0.0], [0.0, -1e-4]], [0.0, 1e-14], [-1.0, 0.0], [0.0, 1.0]
    )
    assert r.status == QPStatus.OPTIMAL
    np.testing.assert_allclose(r.u, [-1.0, 9e-10], rtol=0, atol=1e-16)


def test_loosening_band_batched_matches_single():
    """Rows missing the box by about feas_tol, on their own or in pairs, including near-zero
    rows: the batched path (which skips the loosened solve for rows that miss the loosened
    box on their own) must agree with the single-instance path."""
    rng = np.random.default_rng(13)
    n = 600
    centre = rng.normal(size=(n, 2))
    half = 10.0 ** rng.uniform(-2, 0.5, (n, 2)) * (rng.random((n, 2)) > 0.1)
    lb, ub = centre - half, centre + half
    u0 = centre + rng.normal(size=(n, 2))
    A = rng.normal(size=(n, 2, 2)) * 10.0 ** rng.choice([-14.0, -9.0, -4.0, 0.0, 2.0], (n, 2, 1))
    best = np.einsum("nji,ni->nj", A, centre) + np.einsum("nji,ni->nj", np.abs(A), half)
    nrm = np.linalg.norm(A, axis=-1)
    delta = rng.uniform(-2.0, 2.0, (n, 2)) * FEAS_TOL
    # ... and some right at the edge of the loosened band, within rounding slack.
    edge = rng.random((n, 2)) < 0.3
    delta = np.where(edge, FEAS_TOL * (1.0 + rng.uniform(-1e-2, 1e-2, (n, 2))), delta)
    b = np.where(nrm > 1e-12, best + delta * nrm, delta)  # misses by delta (distance)
    b[:, 1] = np.where(rng.random(n) < 0.5, b[:, 1] - 1.0, b[:, 1])  # some single rows
    batched = solve_cbf_qp(u0, A, b, lb, ub)
    loosened = (batched.status == QPStatus.OPTIMAL) & (np.max(delta, axis=1) > 0)
    assert np.sum(loosened) > 20 and np.sum(batched.status == QPStatus.RELAXED) > 20
    for i in range(n):
        single = solve_cbf_qp(u0[i], A[i], b[i], lb[i], ub[i])
        assert single.status == batched.status[i], i
        np.testing.assert_allclose(single.u, batched.u[i], rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------
# Batching, shapes and masks.
# ---------------------------------------------------------------------------------------


def test_batched_equals_looped_single_instances():
    rng = np.random.default_rng(11)
    B, F, m = 6, 5, 2
    u0, A, b, lb, ub = random_instances(rng, B * F, m)
    mask = rng.random((B * F, m)) < 0.7
    batched = solve_cbf_qp(u0, A, b, lb, ub, mask)
    assert np.any(batched.status == QPStatus.RELAXED)
    for i in range(B * F):
        single = solve_cbf_qp(u0[i], A[i], b[i], lb[i], ub[i], mask[i])
        assert single.u.shape == (2,) and single.status.shape == () and single.slack.shape == (m,)
        np.testing.assert_allclose(batched.u[i], single.u, rtol=0, atol=1e-12)
        np.testing.assert_allclose(batched.slack[i], single.slack, rtol=0, atol=1e-12)
        assert batched.status[i] == single.status
    # (B, F) leading dimensions give the same numbers in the same layout.
    shaped = solve_cbf_qp(
        u0.reshape(B, F, 2),
        A.reshape(B, F, m, 2),
        b.reshape(B, F, m),
        lb.reshape(B, F, 2),
        ub.reshape(B, F, 2),
        mask.reshape(B, F, m),
    )
    assert shaped.u.shape == (B, F, 2) and shaped.status.shape == (B, F)
    assert shaped.slack.shape == (B, F, m)
    np.testing.assert_array_equal(shaped.u.reshape(-1, 2), batched.u)
    np.testing.assert_array_equal(shaped.status.ravel(), batched.status)
    np.testing.assert_array_equal(shaped.slack.reshape(-1, m), batched.slack)


def test_shared_bounds_and_broadcasting():
    rng = np.random.default_rng(5)
    u0, A, b, _, _ = random_instances(rng, 12, 2)
    lb, ub = np.array([-0.4, -1.0]), np.array([1.0, 0.7])
    shared = solve_cbf_qp(u0, A, b, lb, ub)
    tiled = solve_cbf_qp(u0, A, b, np.tile(lb, (12, 1)), np.tile(ub, (12, 1)))
    np.testing.assert_array_equal(shared.u, tiled.u)
    np.testing.assert_array_equal(shared.status, tiled.status)
    # One row set for every follower, broadcast against a (3, 4) batch of nominal inputs.
    r = solve_cbf_qp(u0.reshape(3, 4, 2), A[0], b[0], lb, ub)
    assert r.u.shape == (3, 4, 2) and r.slack.shape == (3, 4, 2)
    for i in range(12):
        single = solve_cbf_qp(u0[i], A[0], b[0], lb, ub)
        np.testing.assert_allclose(r.u.reshape(-1, 2)[i], single.u, rtol=0, atol=1e-12)
    # Scalar bounds, m = 0, empty batch.
    r = solve_cbf_qp([[3.0, -3.0]], np.zeros((1, 0, 2)), np.zeros((1, 0)), -1.0, 1.0)
    np.testing.assert_array_equal(r.u, [[1.0, -1.0]])
    assert r.slack.shape == (1, 0) and r.status.tolist() == [QPStatus.OPTIMAL]
    r = solve_cbf_qp(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2)), lb, ub)
    assert r.u.shape == (0, 2) and r.status.shape == (0,) and r.slack.shape == (0, 2)


@pytest.mark.parametrize("solver", ["exact", "clarabel"])
def test_masked_rows_behave_like_absent_rows(solver):
    opts = CLARABEL if solver == "clarabel" else None
    rng = np.random.default_rng(9)
    n = 60
    u0, A, b, lb, ub = random_instances(rng, n, 2)
    garbage_A, garbage_b = A.copy(), b.copy()
    garbage_A[:, 1] = [[np.nan, 1e300]]  # masked rows are ignored whatever they contain
    garbage_b[:, 1] = np.inf
    mask = np.zeros((n, 2), dtype=bool)
    mask[:, 0] = True
    masked = solve_cbf_qp(
        u0, garbage_A, garbage_b, lb, ub, mask, solver=solver, solver_options=opts
    )
    absent = solve_cbf_qp(u0, A[:, :1], b[:, :1], lb, ub, solver=solver, solver_options=opts)
    np.testing.assert_array_equal(masked.status, absent.status)
    tol = 0.0 if solver == "exact" else AGREE
    np.testing.assert_allclose(masked.u, absent.u, rtol=0, atol=tol)
    np.testing.assert_allclose(masked.slack[:, 0], absent.slack[:, 0], rtol=0, atol=tol)
    np.testing.assert_array_equal(masked.slack[:, 1], 0.0)
    # All rows masked: clip of the nominal input.
    none = solve_cbf_qp(u0, garbage_A, garbage_b, lb, ub, np.zeros((n, 2), dtype=bool),
                        solver=solver, solver_options=opts)  # fmt: skip
    np.testing.assert_allclose(none.u, np.clip(u0, lb, ub), rtol=0, atol=tol)
    assert np.all(none.status == QPStatus.OPTIMAL) and np.all(none.slack == 0.0)


# ---------------------------------------------------------------------------------------
# Non-finite input and errors.
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", ["exact", "clarabel"])
def test_invalid_instances_brake_without_touching_the_others(solver):
    opts = CLARABEL if solver == "clarabel" else None
    rng = np.random.default_rng(2)
    n = 12
    u0, A, b, lb, ub = random_instances(rng, n, 2)
    lb[:, 0] = np.abs(lb[:, 0]) * 0.1  # some boxes exclude v = 0: braking is then clipped
    ub = np.maximum(ub, lb)
    clean = solve_cbf_qp(u0, A, b, lb, ub, solver=solver, solver_options=opts)
    bad_u0, bad_A, bad_b = u0.copy(), A.copy(), b.copy()
    bad_u0[1, 0] = np.nan
    bad_A[4, 1, 0] = np.inf
    bad_b[7, 0] = -np.inf
    bad_u0[9] = np.nan
    bad_b[9] = np.nan
    res = solve_cbf_qp(bad_u0, bad_A, bad_b, lb, ub, solver=solver, solver_options=opts)
    invalid = np.zeros(n, dtype=bool)
    invalid[[1, 4, 7, 9]] = True
    assert np.all(res.status[invalid] == QPStatus.INVALID)
    np.testing.assert_array_equal(res.u[invalid], np.clip(0.0, lb, ub)[invalid])
    np.testing.assert_array_equal(res.slack[invalid], 0.0)
    np.testing.assert_array_equal(res.u[~invalid], clean.u[~invalid])
    np.testing.assert_array_equal(res.status[~invalid], clean.status[~invalid])
    np.testing.assert_array_equal(res.slack[~invalid], clean.slack[~invalid])
    assert np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.slack))
    # Single instance.
    r = solve_cbf_qp([np.nan, 0.0], A[0], b[0], lb[0], ub[0], solver=solver, solver_options=opts)
    assert r.status == QPStatus.INVALID
    np.testing.assert_array_equal(r.u, np.clip(0.0, lb[0], ub[0]))


def test_magnitudes_beyond_the_limit_count_as_invalid():
    box = ([-1.0, -1.0], [1.0, 1.0])
    u0 = np.array([[1e200, -1e200], [0.1, 0.2], [0.1, 0.2], [1e50, -1e50]])
    A = np.array([[[1.0, 0.0]], [[1e300, 1e300]], [[1.0, 0.0]], [[1e40, 1e40]]])
    b = np.array([[0.0], [1.0], [0.0], [1e45]])
    r = solve_cbf_qp(u0, A, b, *box)
    assert r.status.tolist() == [QPStatus.INVALID, QPStatus.INVALID, 0, QPStatus.RELAXED]
    np.testing.assert_array_equal(r.u[:2], 0.0)
    np.testing.assert_array_equal(r.u[2], [0.1, 0.2])
    # Large but admissible: the row u_x + u_y >= 1e5 is hopeless and its penalty (~1e89
    # per unit) dominates the pull towards u_nom (~1e50): the corner nearest the row.
    np.testing.assert_array_equal(r.u[3], [1.0, 1.0])
    assert np.all(np.isfinite(r.slack))
    for i in range(4):
        single = solve_cbf_qp(u0[i], A[i], b[i], *box)
        np.testing.assert_array_equal(single.u, r.u[i])
        assert single.status == r.status[i]


def test_bad_solver_name_lists_the_choices():
    with pytest.raises(ValueError, match=r"unknown solver 'gurobi'.*'exact'.*'clarabel'"):
        solve_cbf_qp([0.0, 0.0], np.zeros((0, 2)), np.zeros(0), -1.0, 1.0, solver="gurobi")
    with pytest.raises(ValueError, match="solver_options"):
        solve_cbf_qp([0, 0], np.zeros((0, 2)), np.zeros(0), -1.0, 1.0, solver_options={"x": 1})


@pytest.mark.parametrize("batched", [False, True])
def test_bad_bounds_raise(batched):
    def call(lb, ub):
        u0, A, b = np.zeros(2), np.zeros((1, 2)), np.zeros(1)
        if batched:
            u0, A, b = np.zeros((3, 2)), np.zeros((3, 1, 2)), np.zeros((3, 1))
            lb, ub = np.tile(lb, (3, 1)), np.tile(ub, (3, 1))
        return solve_cbf_qp(u0, A, b, np.asarray(lb, float), np.asarray(ub, float))

    with pytest.raises(ValueError, match=r"lb must be <= ub.*lb=0\.5 > ub=0\.2"):
        call([-1.0, 0.5], [1.0, 0.2])
    with pytest.raises(ValueError, match=r"finite.*ub=inf"):
        call([-1.0, -1.0], [np.inf, 1.0])
    with pytest.raises(ValueError, match=r"finite.*lb=nan"):
        call([np.nan, -1.0], [1.0, 1.0])


def test_bad_shapes_and_parameters_raise():
    z2, A, b = np.zeros(2), np.zeros((1, 2)), np.zeros(1)
    with pytest.raises(ValueError, match=r"u_nom must have shape \(\.\.\., 2\)"):
        solve_cbf_qp(np.zeros(3), A, b, -1.0, 1.0)
    with pytest.raises(ValueError, match=r"A must have shape"):
        solve_cbf_qp(z2, np.zeros(2), b, -1.0, 1.0)
    with pytest.raises(ValueError, match=r"b must have shape .*m=1"):
        solve_cbf_qp(z2, A, np.zeros(2), -1.0, 1.0)
    with pytest.raises(ValueError, match=r"row_mask must be a bool array"):
        solve_cbf_qp(z2, A, b, -1.0, 1.0, np.ones(1))
    with pytest.raises(ValueError, match=r"do not broadcast"):
        solve_cbf_qp(np.zeros((3, 2)), np.zeros((4, 1, 2)), np.zeros((4, 1)), -1.0, 1.0)
    with pytest.raises(ValueError, match=r"slack_weight must be finite, > 0"):
        solve_cbf_qp(z2, A, b, -1.0, 1.0, slack_weight=0.0)
    with pytest.raises(ValueError, match=r"feas_tol must be finite and > 0"):
        solve_cbf_qp(z2, A, b, -1.0, 1.0, feas_tol=np.nan)


def test_clarabel_solves_a_state_with_a_far_row():
    """A dense10 state behind the batched shield (random policy, 1 px noise, dropout 0.2,
    delay 1, seed 0) whose hard QP has one row 122 m/s from the box: Clarabel's
    equilibration stalled on it (MaxIterations, at a point 1.3 from the optimum). Rows that
    hold over the whole box are left out of the qpsolvers problems, and Clarabel agrees with
    the exact solver."""
    G = np.array([[0.15739014854435368, 0.9875365011690385],
                  [0.8396768980741554, -0.543086279370566],
                  [0.9988697222718507, 0.04753186224582236],
                  [0.9986216228777312, 0.05248670613637889],
                  [0.9998414959496785, -0.01780401575794413]])  # fmt: skip
    h = np.array([122.6982026315926, 5.178302765553262, 0.3693653081346663,
                  0.9769977323162464, 1.247561650995985])  # fmt: skip
    u0 = np.array([1.4287351369857788, -0.5405710935592651])
    lb, ub = np.array([-1.5, -2.0]), np.array([1.5, 2.0])
    exact = solve_cbf_qp(u0, -G, -h, lb, ub)
    ours = solve_cbf_qp(u0, -G, -h, lb, ub, solver="clarabel")
    assert exact.status == ours.status == QPStatus.OPTIMAL
    np.testing.assert_allclose(ours.u, exact.u, atol=1e-6)
    np.testing.assert_allclose(exact.u, [0.39784104, -0.58962686], atol=1e-7)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 4))
def test_rows_that_hold_over_the_box_do_not_change_the_qp(seed, m):
    """Why the qpsolvers path may leave out rows that hold everywhere on the box: appending
    such rows leaves the exact solver's solution, status and the other rows' slacks unchanged,
    and Clarabel with them left out agrees with the exact solver."""
    rng = np.random.default_rng(seed)
    u0, A, b, lb, ub = random_instances(rng, 8, m)
    far = rng.normal(size=(8, 2, 2))
    least = np.minimum(far * lb[:, None, :], far * ub[:, None, :]).sum(axis=-1)
    b_far = least - rng.uniform(0.0, 50.0, size=(8, 2))
    base = solve_cbf_qp(u0, A, b, lb, ub)
    more = solve_cbf_qp(u0, np.concatenate([A, far], 1), np.concatenate([b, b_far], 1), lb, ub)
    np.testing.assert_array_equal(more.status, base.status)
    np.testing.assert_allclose(more.u, base.u, atol=1e-9)
    np.testing.assert_allclose(more.slack[:, :m], base.slack[:, :m], atol=1e-9)
    assert np.all(more.slack[:, m:] == 0)
    A2, b2 = np.concatenate([A, far], 1), np.concatenate([b, b_far], 1)
    ref, failed = clarabel_per_instance(u0, A2, b2, lb, ub)
    ok = ~failed & (base.status == QPStatus.OPTIMAL)
    np.testing.assert_allclose(ref.u[ok], base.u[ok], atol=1e-5)
