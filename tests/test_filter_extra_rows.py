"""The filter's extra linear rows (safety/filter.py ``extra``, the shields' ``extra_rows``):
the same QP as Clarabel's with the rows appended, the rows met whenever the step is feasible,
no rows the same as none, and bad input named."""

from __future__ import annotations

import numpy as np
import pytest

from visform.safety.filter import MAX_EXTRA_ROWS, SafetyFilter
from visform.safety.qp import FEASIBLE_STATUSES, QPStatus, solve_cbf_qp
from visform.safety.shield import BatchedSafetyShield, SafetyShield
from visform_env import parallel_env
from visform_env.batched import BatchedFormationEnv
from visform_env.scenario import load_scenario

B, SCENARIO = 16, "paper_triangle"


def random_rows(rng, shape, K, lb, ub, infeasible=0.2):
    """K rows per follower through random directions, each met by a random point of the box
    (the rows of most followers hold together there); a share ``infeasible`` of the followers
    get a row no input in the box meets."""
    A = rng.normal(size=shape + (K, 2)) * rng.choice([0.5, 1.0, 2.0], size=shape + (K, 1))
    point = rng.uniform(lb, ub, size=shape + (2,))
    b = np.einsum("...kj,...j->...k", A, point) - rng.exponential(0.3, size=shape + (K,))
    far = rng.random(shape) < infeasible
    b[far, 0] = np.abs(A[far, 0]) @ np.maximum(np.abs(lb), np.abs(ub)) + 1.0
    active = rng.random(shape + (K,)) < 0.7
    return A, b, active


def met(A, b, active, u) -> np.ndarray:
    """Per follower: every active row holds at ``u`` to the QP's tolerance."""
    resid = np.einsum("...kj,...j->...k", A, u) - b
    tol = 1e-8 * (1.0 + np.abs(A).sum(axis=-1) + np.abs(b))
    return np.all(~active | (resid >= -tol), axis=-1)


def _run(condition: str, K: int, seed: int, steps: int = 15):
    """The exact and the Clarabel filter on the same frames and rows; yields both results."""
    cfg = load_scenario(SCENARIO, shield={"condition": condition})
    env = BatchedFormationEnv(cfg, B, autoreset=False)
    F = env.n_followers
    exact = SafetyFilter(cfg, (B, F))
    clarabel = SafetyFilter(cfg, (B, F), load_scenario(cfg, shield={"solver": "clarabel"}).shield)
    lb, ub = exact.lb, exact.ub
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        action = rng.uniform(-1, 1, (B, F, 2))
        extra = random_rows(rng, (B, F), K, lb, ub)
        res, ref = exact.filter(obs, action, extra=extra), clarabel.filter(obs, action, extra=extra)
        yield extra, res, ref
        obs, *_ = env.step(res.action)


@pytest.mark.parametrize("K", [1, 3, MAX_EXTRA_ROWS])
def test_extra_rows_agree_with_clarabel(K):
    """The discrete condition's QPs (the continuous condition's rows under random proposals are
    badly scaled enough that Clarabel stops at its iteration limit on some)."""
    compared = 0
    for _, res, ref in _run("discrete", K, seed=K):
        both = np.isin(res.status, FEASIBLE_STATUSES) & np.isin(ref.status, FEASIBLE_STATUSES)
        np.testing.assert_array_equal(res.status, ref.status)
        # to Clarabel's default accuracy (its interior point stops ~1e-5 from the optimum)
        np.testing.assert_allclose(res.u_safe[both], ref.u_safe[both], atol=1e-4)
        compared += int((both & res.active).sum())
    assert compared > 50  # the rows bound often enough to test something


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("condition", ["discrete", "continuous"])
def test_extra_rows_hold_whenever_feasible(condition, seed):
    feasible = 0
    for (A, b, active), res, _ in _run(condition, MAX_EXTRA_ROWS if seed == 3 else 2, seed):
        ok = np.isin(res.status, FEASIBLE_STATUSES)
        assert met(A, b, active, res.u_safe)[ok].all()
        feasible += int(ok.sum())
    assert feasible > 100


@pytest.mark.parametrize("case", ["inactive", "no_yields"])
def test_extra_rows_that_cannot_matter_change_nothing(case):
    """Inactive extra rows are no rows; ``(A, b, active, yields)`` with ``yields`` all False is
    the triple itself: bit for bit."""
    cfg = load_scenario(SCENARIO)
    env = BatchedFormationEnv(cfg, B, autoreset=False)
    F = env.n_followers
    plain, masked = SafetyFilter(cfg, (B, F)), SafetyFilter(cfg, (B, F))
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    for _ in range(20):
        action = rng.uniform(-1, 1, (B, F, 2))
        A, b, active = random_rows(rng, (B, F), 3, plain.lb, plain.ub)
        none = np.zeros(b.shape, bool)
        if case == "inactive":
            res = plain.filter(obs, action)
            alt = masked.filter(obs, action, extra=(A, b, none))
        else:
            res = plain.filter(obs, action, extra=(A, b, active))
            alt = masked.filter(obs, action, extra=(A, b, active, none))
        for name in ("u_safe", "status", "slack", "barrier_pred"):
            np.testing.assert_array_equal(getattr(res, name), getattr(alt, name))
        obs, *_ = env.step(res.action)


def test_shields_take_extra_rows_from_a_callable():
    """A row ``v <= 0.05`` on every follower: each wrapper's applied input meets it."""
    cap = 0.05
    env = SafetyShield(parallel_env(SCENARIO))
    n = env.unwrapped.core.n_followers
    env.extra_rows = lambda e: (np.tile([-1.0, 0.0], (n, 1, 1)), np.full((n, 1), -cap),
                                np.ones((n, 1), bool))  # fmt: skip
    env.reset(seed=0)
    for _ in range(10):
        env.step({a: np.ones(2, np.float32) for a in env.agents})
        res = env.last_result
        ok = np.isin(res.status, FEASIBLE_STATUSES)
        assert ok.any() and np.all(res.u_safe[..., 0][ok] <= cap + 1e-9)

    def rows(e):
        return (np.tile([-1.0, 0.0], (e.num_envs, e.n_followers, 1, 1)),
                np.full((e.num_envs, e.n_followers, 1), -cap),
                np.ones((e.num_envs, e.n_followers, 1), bool))  # fmt: skip

    benv = BatchedSafetyShield(BatchedFormationEnv(SCENARIO, 4), extra_rows=rows)
    benv.reset(seed=0)
    for _ in range(10):
        *_, info = benv.step(np.ones((4, n, 2)))
        res = info["shield"]
        ok = np.isin(res.status, FEASIBLE_STATUSES)
        assert ok.any() and np.all(res.u_safe[..., 0][ok] <= cap + 1e-9)


@pytest.mark.parametrize(
    "extra, match",
    [
        ((np.zeros((1, 2, 1, 2)), np.zeros((1, 2, 1))), "extra must be"),
        ((np.zeros((1, 2, 1, 3)), np.zeros((1, 2, 1)), np.ones((1, 2, 1), bool)), "extra A"),
        ((np.zeros((1, 2, 1, 2)), np.zeros((1, 2, 1)), np.ones((1, 2, 1))), "bool"),
        ((np.zeros((1, 2, 9, 2)), np.zeros((1, 2, 9)), np.ones((1, 2, 9), bool)), "at most"),
        ((np.zeros((1, 2, 1, 2)), np.zeros((1, 2)), np.ones((1, 2, 1), bool)), "extra b"),
    ],
)
def test_bad_extra_rows_are_named(extra, match):
    cfg = load_scenario(SCENARIO)
    env = BatchedFormationEnv(cfg, 1)
    obs, _ = env.reset(seed=0)
    flt = SafetyFilter(cfg, (1, 2))
    with pytest.raises(ValueError, match=match):
        flt.filter(obs, np.zeros((1, 2, 2)), extra=extra)


def _steps_with_rows(seed: int, K: int, yields: bool = False, steps: int = 40):
    """A filter on SCENARIO's frames under random proposals with ``K`` random rows per follower
    (each feasible alone), all marked ``yields`` or none; per step ``(filter, rows, result)``."""
    cfg = load_scenario(SCENARIO)
    env = BatchedFormationEnv(cfg, B, autoreset=False)
    F = env.n_followers
    flt = SafetyFilter(cfg, (B, F))
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        action = rng.uniform(-1, 1, (B, F, 2))
        rows = random_rows(rng, (B, F), K, flt.lb, flt.ub, infeasible=0.0)
        extra = (*rows, np.ones(rows[1].shape, bool)) if yields else rows
        res = flt.filter(obs, action, extra=extra)
        yield flt, rows, res
        obs, *_ = env.step(res.action)


def test_relaxed_qp_keeps_extra_rows_before_the_leaders():
    """The extra rows' priority (``EXTRA_ROW_SCALE``): on a step whose QP had to relax while
    its extra rows alone could hold (the leaders' rows conflict with them), the applied input
    meets the extra rows to a thousandth (without the priority they were softened alike with
    the leaders' rows and missed by up to 0.45 on this grid)."""
    relaxed = 0
    for flt, (A, b, active), res in _steps_with_rows(seed=0, K=3):
        for i, f in zip(*np.nonzero(res.status == QPStatus.RELAXED), strict=True):
            box = flt.input_box[i, f]  # a follower that leads another: its rate box (hard)
            alone = solve_cbf_qp(res.u_nominal[i, f], A[i, f], b[i, f], box[:2], box[2:],
                                 row_mask=active[i, f])  # fmt: skip
            if alone.status != QPStatus.OPTIMAL:
                continue
            relaxed += 1
            miss = np.where(active[i, f], b[i, f] - A[i, f] @ res.u_safe[i, f], 0.0)
            assert miss.max() <= 1e-3 * (1.0 + np.abs(b[i, f]).max())
    assert relaxed > 50  # the leaders' rows conflicted with the extra rows often enough


def test_callable_extra_sees_this_frames_tracks_and_gives_the_same_result():
    """``extra`` as a callable is called once per filter call, after the frame entered the
    leader tracks and the QP boxes are set (what the range-sensed collision rows and line of
    sight read through ``track_estimates`` and ``input_box``), and gives the bits the same rows
    given as a triple do. Before the first call nothing is tracked and the box is the
    actuators'."""
    cfg = load_scenario("v5")
    env = BatchedFormationEnv(cfg, 4, autoreset=False)
    F = env.n_followers
    given, called = SafetyFilter(cfg, (4, F)), SafetyFilter(cfg, (4, F))
    assert not called.track_estimates().tracked.any()
    assert np.isinf(called.track_estimates().age).all()
    box = called.input_box
    np.testing.assert_array_equal(box[..., :2], np.broadcast_to(called.lb, (4, F, 2)))
    np.testing.assert_array_equal(box[..., 2:], np.broadcast_to(called.ub, (4, F, 2)))
    rng = np.random.default_rng(3)
    obs, _ = env.reset(seed=[0, 1, 2, 3])
    for _ in range(20):
        action = rng.uniform(-1, 1, (4, F, 2))
        rows = random_rows(rng, (4, F), 2, given.lb, given.ub)
        seen = []

        def extra(rows=rows, seen=seen):
            seen.append((called.track_estimates().vel_body.copy(), called.input_box))
            return rows

        a, b = given.filter(obs, action, extra=rows), called.filter(obs, action, extra=extra)
        assert len(seen) == 1
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_array_equal(seen[0][0], called.track_estimates().vel_body)
        np.testing.assert_array_equal(seen[0][1], called.input_box)
        np.testing.assert_array_equal(given.track_estimates().vel_body,
                                      called.track_estimates().vel_body)
        obs, *_ = env.step(a.action)
    assert called.track_estimates().vel_valid.any()  # the frames were folded in
    called.reset(np.array([True, False, False, False]))
    assert not called.track_estimates().tracked[0].any()


def test_yielding_rows_give_way_before_the_leaders():
    """Rows marked ``yields`` (a barrier after ``visibility`` in ``[barriers] priority``): on a
    step where they conflict with the leaders' rows, the leaders' rows hold (a feasible status,
    no slack beyond the QP's loosening) and the yielding rows are missed instead."""
    gave_way = 0
    for _, (A, b, active), res in _steps_with_rows(seed=1, K=2, yields=True):
        ok = np.isin(res.status, FEASIBLE_STATUSES)
        missed = ~met(A, b, active, res.u_safe)
        assert (res.slack[ok & missed] <= 1e-8).all()  # the QP's loosening (QP_TOL) only
        assert np.isin(res.status[missed & ~ok], (QPStatus.RELAXED, QPStatus.INVALID)).all()
        gave_way += int((ok & missed).sum())
    assert gave_way > 20, gave_way
