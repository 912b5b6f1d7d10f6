"""Tests for the CBF-QP of eq. (13) with many rows (``visform.safety.qp_kernel``'s row-by-row hard
QP and Newton slack QP): against Clarabel, against the KKT conditions, against the enumeration
it replaces, on degenerate geometry, and on a wide seeded grid."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FUZZ_SCALE
from hypothesis import given, settings
from hypothesis import strategies as st
from test_qp import (
    FEAS_TOL,
    W,
    assert_agrees_with_clarabel,
    check_result_invariants,
    feasibility_margin,
    kkt_residual_hard,
    random_instances,
    relaxed_optimality_gap,
)

from visform.safety import qp_kernel
from visform.safety.qp import QPStatus, solve_cbf_qp

SETTINGS = settings(max_examples=12 * FUZZ_SCALE, deadline=None, database=None)


def many_row_instances(rng: np.random.Generator, n: int, m: int, scaled: bool = False):
    """``random_instances`` (random, axis-aligned, tiny and near-parallel rows) with rows
    made degenerate on purpose: exact duplicates, parallel and antiparallel copies of an
    earlier row (strips, some empty), rows through a box corner, zero rows; some nominal
    inputs far away; with ``scaled``, whole instances scaled by 1e-3 .. 1e3."""
    u0, A, b, lb, ub = random_instances(rng, n, m)
    idx = np.arange(n)
    half = 0.5 * (ub - lb).mean(axis=1)
    for j in range(1, m):
        kind = rng.integers(0, 9, n)
        src = rng.integers(0, j, n)
        a_src, b_src = A[idx, src], b[idx, src]
        nrm = np.linalg.norm(a_src, axis=1)
        s = 10.0 ** rng.uniform(-1, 1, n)
        shift = rng.normal(0.0, 0.3, n) * half * nrm
        new_a = np.select(
            [c[:, None] for c in (kind == 0, kind == 1, kind == 2, kind == 4)],
            [a_src, s[:, None] * a_src, -s[:, None] * a_src, 0.0 * a_src],
            A[:, j].copy(),
        )
        corner = np.where(rng.random((n, 2)) < 0.5, lb, ub)
        new_b = np.select(
            [kind == 0, kind == 1, kind == 2, kind == 3, kind == 4],
            [
                b_src,
                s * (b_src + shift),
                -s * (b_src + np.abs(shift) * rng.choice([-1.0, 1.0], n)),
                np.einsum("ij,ij->i", A[:, j], corner),
                rng.choice([-0.5, 0.0, 0.5], n),
            ],
            b[:, j],
        )
        A[:, j], b[:, j] = new_a, new_b
    far = rng.random(n) < 0.1
    u0 = np.where(far[:, None], u0 + rng.normal(0.0, 1e3, (n, 2)), u0)
    if scaled:
        k = np.where(rng.random(n) < 0.5, 10.0 ** rng.uniform(-3, 3, n), 1.0)
        u0, lb, ub, b = u0 * k[:, None], lb * k[:, None], ub * k[:, None], b * k[:, None]
    return u0, A, b, lb, ub


def enumerated(u0, A, b, lb, ub, w=W, tol=FEAS_TOL):
    """The exact solution by the enumeration kernels (any m; 5 2^m candidates in the slack QP),
    through the same stages as ``qp_point``: hard, loosened, slack."""
    n, m = b.shape
    u, status = np.empty((n, 2)), np.zeros(n, np.int8)
    work = np.empty((10, max(m, 5 << m)))
    for i in range(n):
        work[0, :m], work[1, :m], work[2, :m] = A[i, :, 0], A[i, :, 1], b[i]
        box = (lb[i, 0], lb[i, 1], ub[i, 0], ub[i, 1])
        ux, uy, ok = qp_kernel._hard_enumerate(u0[i, 0], u0[i, 1], work, m, *box, 0.0)
        if not ok and not qp_kernel.hopeless(work, m, *box, tol):
            ux, uy, ok = qp_kernel._hard_enumerate(u0[i, 0], u0[i, 1], work, m, *box, tol)
        if not ok:
            status[i] = QPStatus.RELAXED
            ux, uy = qp_kernel._relaxed_enumerate(u0[i, 0], u0[i, 1], work, m, *box, w)
        u[i] = ux, uy
    return u, status


def assert_optimal(res, u0, A, b, lb, ub, tag=()):
    """Every answer certified on its own: OPTIMAL ones by the hard QP's KKT conditions (and a
    polygon nonempty up to feas_tol), RELAXED ones by the slack QP's (and an empty one)."""
    check_result_invariants(res, u0, A, b, lb, ub)
    margin = feasibility_margin(A, b, lb, ub)
    for i in range(len(b)):
        scale = 1.0 + np.linalg.norm(u0[i]) + np.abs(lb[i]).sum() + np.abs(ub[i]).sum()
        if res.status[i] == QPStatus.OPTIMAL:
            assert margin[i] >= -1.1 * FEAS_TOL - 1e-12 * scale, (tag, i, margin[i])
            kkt = kkt_residual_hard(res.u[i], u0[i], A[i], b[i], lb[i], ub[i])
            assert kkt <= 1e-8 * scale, (tag, i, kkt)
        else:
            assert res.status[i] == QPStatus.RELAXED
            assert margin[i] < -0.5 * FEAS_TOL, (tag, i, margin[i])
            gap = relaxed_optimality_gap(res.u[i], u0[i], A[i], b[i], lb[i], ub[i])
            assert gap <= 1e-9 * scale, (tag, i, gap)


# ---------------------------------------------------------------------------------------
# Against Clarabel, the KKT conditions and the enumeration.
# ---------------------------------------------------------------------------------------


@pytest.mark.slow
@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(0, 16))
def test_many_rows_agree_with_clarabel(seed, m):
    u0, A, b, lb, ub = many_row_instances(np.random.default_rng(seed), 100, m)
    # rows through box corners and duplicated rows put more instances on the boundary, and
    # make Clarabel stop short (MaxIterations) more often: 3 of 100 once in 800 seeds
    assert_agrees_with_clarabel(u0, A, b, lb, ub, decided=0.8, may_fail=4, tag=(seed, m))


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(3, 16))
def test_many_rows_satisfy_kkt(seed, m):
    rng = np.random.default_rng(seed)
    u0, A, b, lb, ub = many_row_instances(rng, 100, m, scaled=True)
    assert_optimal(solve_cbf_qp(u0, A, b, lb, ub), u0, A, b, lb, ub, tag=(seed, m))


@pytest.mark.slow
@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(3, 7))
def test_many_rows_match_the_enumeration(seed, m):
    """Two exact algorithms, one answer: the row-by-row hard QP and the Newton slack QP
    against the enumeration of candidates (exponential, so up to 7 rows)."""
    rng = np.random.default_rng(seed)
    u0, A, b, lb, ub = many_row_instances(rng, 150, m, scaled=True)
    res = solve_cbf_qp(u0, A, b, lb, ub)
    u, status = enumerated(u0, A, b, lb, ub)
    scale = 1.0 + np.abs(u0).max(axis=1) + np.abs(lb).max(axis=1) + np.abs(ub).max(axis=1)
    # the status may differ only where the loosened polygon is empty or not by rounding
    margin = feasibility_margin(A, b, lb, ub)
    differ = res.status != status
    assert np.all(np.abs(margin[differ] + FEAS_TOL) <= 1e-10 * scale[differ]), (seed, m)
    err = np.max(np.abs(res.u - u), axis=1) / scale
    off = np.flatnonzero(~differ & (err > 1e-9))
    # a polygon that is a point or a sliver (margin 0 to rounding: seed 11213857, m = 4, four
    # parallel rows) is empty or not by rounding: one algorithm loosens it by FEAS_TOL and the
    # other does not, both OPTIMAL, up to ~1e-6 apart along the sliver. There the answer must
    # be certified by the hard problem's own KKT conditions instead.
    degenerate = np.abs(margin) <= 1e-10 * scale
    for i in off:
        assert degenerate[i], (seed, m, i, err[i])
        kkt = kkt_residual_hard(res.u[i], u0[i], A[i], b[i], lb[i], ub[i])
        assert kkt <= 1e-9 * scale[i], (seed, m, i, err[i], kkt)


@pytest.mark.slow
def test_wide_seeded_grid():
    """Every answer certified optimal on its own on a grid of seeds and row counts not tuned
    on, including the Newton slack QP's rare long runs (its answers are checked by KKT)."""
    for m in (3, 4, 6, 8, 12, 16):
        for seed in range(3 * FUZZ_SCALE):
            rng = np.random.default_rng([m, seed])
            u0, A, b, lb, ub = many_row_instances(rng, 200, m, scaled=True)
            res = solve_cbf_qp(u0, A, b, lb, ub)
            assert np.any(res.status == QPStatus.OPTIMAL) or m > 8
            assert np.any(res.status == QPStatus.RELAXED)
            assert_optimal(res, u0, A, b, lb, ub, tag=(seed, m))


# ---------------------------------------------------------------------------------------
# Worked examples, invariances and degenerate geometry.
# ---------------------------------------------------------------------------------------


def test_worked_examples_with_many_rows():
    box = ([-5.0, -5.0], [5.0, 5.0])
    # A triangle x >= 1, y >= 1, x + y <= 3 and u_nom = 0: the vertex (1, 1).
    A = [[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]
    r = solve_cbf_qp([0.0, 0.0], A, [1.0, 1.0, -3.0], *box)
    assert r.status == QPStatus.OPTIMAL
    np.testing.assert_allclose(r.u, [1.0, 1.0], atol=1e-14)
    # u_nom = (3, 3) beyond the hypotenuse: its projection (1.5, 1.5).
    r = solve_cbf_qp([3.0, 3.0], A, [1.0, 1.0, -3.0], *box)
    np.testing.assert_allclose(r.u, [1.5, 1.5], atol=1e-14)
    # The same with five copies of each row and ten satisfied ones: the same answer.
    many = np.array(A * 5 + [[0.3, -0.1]] * 10)
    rhs = np.array([1.0, 1.0, -3.0] * 5 + [-9.0] * 10)
    r = solve_cbf_qp([3.0, 3.0], many, rhs, *box)
    np.testing.assert_allclose(r.u, [1.5, 1.5], atol=1e-14)
    # x >= 1 against -x >= 1, and y >= 0.5: min x^2 + y^2 + w (1 - x)^2 + w (1 + x)^2
    # + w (0.5 - y)^2 -> x = 0, y = 0.5 w / (1 + w); all three rows softened.
    r = solve_cbf_qp([0.0, 0.0], [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]], [1.0, 1.0, 0.5], *box)
    assert r.status == QPStatus.RELAXED
    np.testing.assert_allclose(r.u, [0.0, 0.5 * W / (1 + W)], atol=1e-15)
    np.testing.assert_allclose(r.slack, [1.0, 1.0, 0.5 / (1 + W)], atol=1e-14)


def test_row_order_and_masked_rows_do_not_change_the_answer():
    rng = np.random.default_rng(21)
    n, m = 300, 8
    u0, A, b, lb, ub = many_row_instances(rng, n, m)
    res = solve_cbf_qp(u0, A, b, lb, ub)
    perm = rng.permutation(m)
    shuffled = solve_cbf_qp(u0, A[:, perm], b[:, perm], lb, ub)
    margin = feasibility_margin(A, b, lb, ub)
    decided = np.abs(margin + FEAS_TOL) > 1e-9
    assert np.all((shuffled.status == res.status)[decided])
    same = shuffled.status == res.status
    np.testing.assert_allclose(shuffled.u[same], res.u[same], rtol=0, atol=1e-9)
    np.testing.assert_allclose(shuffled.slack[same][:, np.argsort(perm)], res.slack[same],
                               rtol=0, atol=1e-8)  # fmt: skip
    # Masked rows, whatever they hold, are absent rows (here: 3 of 11).
    garbage_A = np.concatenate([A, np.full((n, 3, 2), np.nan)], axis=1)
    garbage_b = np.concatenate([b, np.full((n, 3), np.inf)], axis=1)
    mask = np.arange(m + 3) < m
    masked = solve_cbf_qp(u0, garbage_A, garbage_b, lb, ub, np.broadcast_to(mask, (n, m + 3)))
    np.testing.assert_array_equal(masked.status, res.status)
    np.testing.assert_allclose(masked.u, res.u, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(masked.slack[:, m:], 0.0)


@pytest.mark.parametrize("m", [3, 8, 16])
def test_degenerate_rows_with_many_rows(m):
    box = (np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    # m copies of y >= 0.2 and of -y >= -0.2 (a zero-width strip): y = 0.2 exactly.
    A = np.array([[0.0, 1.0], [0.0, -1.0]] * m)[:m]
    b = np.array([0.2, -0.2] * m)[:m]
    r = solve_cbf_qp([0.3, -0.9], A, b, *box)
    assert r.status == QPStatus.OPTIMAL
    np.testing.assert_allclose(r.u, [0.3, 0.2], atol=1e-15)
    # Every row through the corner (1, 1) with the box on the wrong side: only the corner.
    ang = np.linspace(0.1, 1.4, m)
    A = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    r = solve_cbf_qp([0.0, 0.0], A, A @ [1.0, 1.0], *box)
    assert r.status == QPStatus.OPTIMAL
    np.testing.assert_allclose(r.u, [1.0, 1.0], atol=1e-12)
    # The same corner, missed by 1e-10 (inside feas_tol) and by 1e-6 (beyond it).
    r = solve_cbf_qp([0.0, 0.0], A, A @ [1.0, 1.0] + 1e-10, *box)
    assert r.status == QPStatus.OPTIMAL
    np.testing.assert_allclose(r.u, [1.0, 1.0], atol=2 * FEAS_TOL)
    r = solve_cbf_qp([0.0, 0.0], A, A @ [1.0, 1.0] + 1e-6, *box)
    assert r.status == QPStatus.RELAXED
    assert relaxed_optimality_gap(r.u, np.zeros(2), A, A @ [1.0, 1.0] + 1e-6, *box) <= 1e-12
    # A strip empty by less than feas_tol among satisfied rows is loosened, not relaxed;
    # one empty by more is relaxed.
    A = np.array([[0.0, 1.0], [0.0, -1.0]] + [[0.5, 0.5]] * (m - 2))
    first = np.arange(m) == 0
    b = np.array([0.2, -0.2] + [-5.0] * (m - 2)) + 5e-10 * first
    r = solve_cbf_qp([0.3, -0.9], A, b, *box)
    assert r.status == QPStatus.OPTIMAL
    np.testing.assert_allclose(r.u, [0.3, 0.2], atol=2e-9)
    b = b + 2.5e-9 * first
    r = solve_cbf_qp([0.3, -0.9], A, b, *box)
    assert r.status == QPStatus.RELAXED
    assert relaxed_optimality_gap(r.u, np.array([0.3, -0.9]), A, b, *box) <= 1e-12
    # Zero rows: 0 >= -1 holds and changes nothing; 0 >= 0.5 makes the QP relaxed.
    zeros = np.zeros((m, 2))
    r = solve_cbf_qp([3.0, 0.2], zeros, -np.ones(m), *box)
    assert r.status == QPStatus.OPTIMAL
    np.testing.assert_array_equal(r.u, [1.0, 0.2])
    r = solve_cbf_qp([3.0, 0.2], zeros, np.full(m, 0.5), *box)
    assert r.status == QPStatus.RELAXED
    np.testing.assert_array_equal(r.u, [1.0, 0.2])
    np.testing.assert_array_equal(r.slack, 0.5)


def test_large_magnitudes_with_many_rows():
    """As ``test_qp.test_magnitudes_beyond_the_limit_count_as_invalid`` for one row, with
    the row repeated: the hopeless row's penalty dominates, the corner nearest to it."""
    box = ([-1.0, -1.0], [1.0, 1.0])
    A = np.tile([[1e40, 1e40]], (5, 1))
    r = solve_cbf_qp([1e50, -1e50], A, np.full(5, 1e45), *box)
    assert r.status == QPStatus.RELAXED
    np.testing.assert_array_equal(r.u, [1.0, 1.0])
    assert np.all(np.isfinite(r.slack))
    r = solve_cbf_qp([1e200, 0.0], A, np.full(5, 1e45), *box)
    assert r.status == QPStatus.INVALID


def test_workspace_stays_small():
    """The slack QP no longer enumerates 2^m pieces: its scratch space is linear in m."""
    assert qp_kernel.workspace(16).size <= 10 * 20
    assert qp_kernel.workspace(64).shape == (10, 64)


# ----------------------------------------------------------------------------- yielding rows


def _yielding(u0, A, b, active, yields, lb, ub):
    """``qp_kernel.qp_point_yielding`` on one instance: ``(u, status, slack)``; checks that it
    hands the caller's rows back unchanged."""
    m = len(b)
    A, b, active = np.array(A, float), np.array(b, float), np.array(active, bool)
    b0, act0 = b.copy(), active.copy()
    slack = np.zeros(m)
    ux, uy, st = qp_kernel.qp_point_yielding(
        u0[0], u0[1], A, b, active, np.array(yields, bool), lb[0], lb[1], ub[0], ub[1], W,
        FEAS_TOL, slack, qp_kernel.workspace(m), np.empty(m, bool), np.empty(m))  # fmt: skip
    assert np.array_equal(b, b0) and np.array_equal(active, act0)
    return np.array([ux, uy]), int(st), slack


def _point(u0, A, b, active, lb, ub):
    m = len(b)
    slack = np.zeros(m)
    ux, uy, st = qp_kernel.qp_point(u0[0], u0[1], np.array(A, float), np.array(b, float),
                                    np.array(active, bool), lb[0], lb[1], ub[0], ub[1], W,
                                    FEAS_TOL, slack, qp_kernel.workspace(m))  # fmt: skip
    return np.array([ux, uy]), int(st), slack


def _most(a, A_hi, b_hi, lb, ub):
    """``max a . u`` over the box and the rows ``A_hi u >= b_hi`` (an LP, scipy's HiGHS: an
    independent solver), or None where they are infeasible."""
    from scipy.optimize import linprog

    res = linprog(-np.asarray(a), A_ub=-np.asarray(A_hi).reshape(-1, 2),
                  b_ub=-np.asarray(b_hi).reshape(-1), bounds=list(zip(lb, ub, strict=True)),
                  method="highs")  # fmt: skip
    return None if res.status != 0 else -res.fun


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(0, 6))
def test_yielding_is_qp_point_without_a_yielding_row_or_a_conflict(seed, k):
    """No yielding active row, or a feasible QP: ``qp_point``'s answer, bit for bit."""
    rng = np.random.default_rng(seed)
    m = 2 + k
    u0, A, b, lb, ub = random_instances(rng, 60, m)
    for i in range(60):
        active = rng.random(m) < 0.8
        yields = rng.random(m) < 0.5
        plain = _point(u0[i], A[i], b[i], active, lb[i], ub[i])
        if plain[1] == QPStatus.RELAXED:
            yields &= ~active  # only inactive rows yield: nothing to give way
        got = _yielding(u0[i], A[i], b[i], active, yields, lb[i], ub[i])
        assert np.array_equal(got[0], plain[0]) and got[1] == plain[1], (seed, i)
        assert np.array_equal(got[2], plain[2]), (seed, i)


def conditioned_instances(rng: np.random.Generator, n: int, m: int):
    """Rows with normals of length 0.1-10 at multiples of 3 degrees (a third axis-aligned, as
    the line-of-sight rows are; two rows are parallel or at least 3 degrees apart) passing near
    a box of half-widths 0.1-3: instances an LP solver decides, and whose cut vertices stay put,
    without tolerance games (``random_instances`` adds near-degenerate and near-parallel rows on
    purpose, which the tests above cover)."""
    centre = rng.normal(0.0, 1.0, (n, 2))
    half = 10.0 ** rng.uniform(-1, 0.5, (n, 2))
    u0 = centre + half * rng.uniform(-2.0, 2.0, (n, 2))
    ang = np.radians(3.0 * rng.integers(0, 120, (n, m)))
    ang = np.where(rng.random((n, m)) < 1 / 3, np.round(ang / (np.pi / 2)) * np.pi / 2, ang)
    A = np.stack((np.cos(ang), np.sin(ang)), -1) * 10.0 ** rng.uniform(-1, 1, (n, m, 1))
    anchor = centre[:, None] + half[:, None] * rng.uniform(-1.3, 1.3, (n, m, 2))
    b = np.einsum("nmi,nmi->nm", A, anchor)
    return u0, A, b, centre - half, centre + half


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), hi=st.integers(0, 3), lo=st.integers(1, 3))
def test_yielding_rows_give_way_lexicographically(seed, hi, lo):
    """``hi`` rows above ``lo`` yielding ones, on instances whose QP is infeasible. Where the
    upper rows alone are infeasible: their own relaxed QP. Else OPTIMAL, every upper row met,
    and each yielding row in turn met up to the most of it the rows before allow (an LP by
    scipy's HiGHS over the box, the upper rows and the earlier yielding rows so cut), the
    point the nearest to ``u0`` among those meeting the cut rows (``qp_point`` on them)."""
    rng = np.random.default_rng(seed)
    m = hi + lo
    u0, A, b, lb, ub = conditioned_instances(rng, 80, m)
    yields = np.arange(m) >= hi
    for i in range(80):
        active = np.ones(m, bool)
        if _point(u0[i], A[i], b[i], active, lb[i], ub[i])[1] != QPStatus.RELAXED:
            continue
        u, status, slack = _yielding(u0[i], A[i], b[i], active, yields, lb[i], ub[i])
        upper = _point(u0[i], A[i], b[i], ~yields, lb[i], ub[i])
        if upper[1] != QPStatus.OPTIMAL:
            assert np.array_equal(u, upper[0]) and status == upper[1], (seed, i)
            continue
        assert status == QPStatus.OPTIMAL, (seed, i)
        scale = 1.0 + np.abs(A[i]).sum(-1) * (np.abs(lb[i]) + np.abs(ub[i])).max() + np.abs(b[i])
        cut = b[i].copy()
        for j in range(hi, m):
            most = _most(A[i, j], A[i, :j], cut[:j], lb[i], ub[i])
            if most is None:  # HiGHS calls the kept rows infeasible at its own tolerance
                break
            cut[j] = min(b[i, j], most)
        else:
            value = A[i] @ u
            assert np.all(value[:hi] >= b[i, :hi] - 1e-7 * scale[:hi]), (seed, i)
            assert np.all(value[hi:] >= cut[hi:] - 1e-6 * scale[hi:]), (seed, i, value, cut)
            assert np.allclose(slack[hi:], np.maximum(b[i, hi:] - value[hi:], 0.0))
            nearest = _point(u0[i], A[i], cut - 1e-9 * (1.0 + np.abs(cut)), active, lb[i], ub[i])
            assert nearest[1] == QPStatus.OPTIMAL, (seed, i)
            gap = np.linalg.norm(u - u0[i]) - np.linalg.norm(nearest[0] - u0[i])
            assert gap <= 1e-6 * (1.0 + np.linalg.norm(u0[i])), (seed, i, gap)


def test_yielding_covers_conflicts_on_a_seeded_grid():
    """The lexicographic test's instances do reach its checks: on 40 seeds, most infeasible
    instances with feasible upper rows are checked, not skipped."""
    rng = np.random.default_rng(7)
    reached = 0
    for _ in range(40):
        u0, A, b, lb, ub = conditioned_instances(rng, 50, 3)
        yields = np.array([False, False, True])
        for i in range(50):
            active = np.ones(3, bool)
            if _point(u0[i], A[i], b[i], active, lb[i], ub[i])[1] != QPStatus.RELAXED:
                continue
            if _point(u0[i], A[i], b[i], ~yields, lb[i], ub[i])[1] == QPStatus.OPTIMAL:
                u, status, _ = _yielding(u0[i], A[i], b[i], active, yields, lb[i], ub[i])
                assert status == QPStatus.OPTIMAL
                reached += 1
    assert reached >= 50, reached
