"""Each term of the shield's contract pinned to its derivation (issue 23, item 5; docs/contract.md).

One-line mutations of these terms (the delay dropped from the horizon, the margin dropped from
the compiled discrete target, the rounding variance dropped, the exact step's small-angle
threshold moved) passed the suite before; each test here names the term it pins.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from visform.safety.barrier import discrete_target, discrete_target_point
from visform.safety.estimation import PIXEL_STD_FLOOR, LeaderTracker
from visform.safety.filter import SafetyFilter
from visform.safety.filter_kernels import P_PIXEL_VARIANCE, W_V, unseen_displacement
from visform.safety.qp import QPStatus
from visform_env.batched import BatchedFormationEnv
from visform_env.camera import ROUNDING_VARIANCE
from visform_env.contract import station_keeping_accel, steady_turn_accel
from visform_env.dynamics import step_terms
from visform_env.scenario import load_scenario


@pytest.mark.parametrize("a, dt", [(1.0, 0.05), (10.0, 0.05), (2.5, 0.1)])
def test_unseen_displacement_is_its_formula(a, dt):
    # e = a dt^2 j (j + 1 + 2 W) / 2: a dt^2 at j = 1, W = 0 (one frame, fresh velocity)
    assert unseen_displacement(1.0, 0.0, True, a, 1.5, dt) == pytest.approx(a * dt**2, rel=1e-15)
    # a delay of D frames with the leader seen now: j = 1 + D
    for delay, factor in ((1, 3.0), (2, 6.0), (4, 15.0)):
        e = unseen_displacement(1.0 + delay, 0.0, True, a, 1.5, dt)
        assert e == pytest.approx(factor * a * dt**2, rel=1e-15)
    # a velocity estimate W frames old adds a dt^2 j W
    assert unseen_displacement(3.0, 2.0, True, a, 1.5, dt) == pytest.approx(
        a * dt**2 * 3 * (3 + 1 + 4) / 2, rel=1e-15)
    # velocity unknown: predicted still, v_max dt j + a (j dt)^2 / 2
    assert unseen_displacement(2.0, 0.0, False, a, 1.5, dt) == pytest.approx(
        1.5 * dt * 2 + a * (2 * dt) ** 2 / 2, rel=1e-15)


@pytest.mark.parametrize("delay", [0, 1, 2, 4])
def test_the_filter_predicts_over_one_plus_the_delay(delay):
    # the horizon the shield uses: j = 1 + delay + age, with the leader seen on every frame
    # (age 0) and its velocity refreshed (W = 0): the bound it holds is a dt^2 (1+D)(2+D)/2
    cfg = load_scenario("paper_single", {"noise.delay_frames": delay})
    env = BatchedFormationEnv(cfg, 1, autoreset=False)
    flt = SafetyFilter(cfg, (1, 1))
    obs, _ = env.reset(seed=0)
    for _ in range(delay + 6):
        res = flt.filter(obs, np.zeros((1, 1, 2)))
        obs, *_ = env.step(res.action)
    assert res.velocity_valid[0, 0, 0] and res.rows[0, 0, 0]
    V = flt._work[:, W_V : W_V + 2]  # the unseen-displacement bound of each slot this step
    a, dt = cfg.contract.leader_accel, cfg.drive().dt
    assert V[0, 0] == pytest.approx(a * dt**2 * (1 + delay) * (2 + delay) / 2, rel=1e-12)


@pytest.mark.parametrize("delay", [1, 2, 4])
def test_a_missed_frame_lengthens_the_horizon_and_the_gap_difference_refreshes_the_velocity(delay):
    # j = 1 + D + age through the filter's own bookkeeping: the leader's detection dropped from
    # one frame (age 1 there, its velocity one frame older than the last detection: W = 0),
    # then seen again (age 0, the velocity the mean over the 2-frame gap: W = (g - 1) / 2 = 1/2)
    cfg = load_scenario("paper_single", {"noise.delay_frames": delay})
    env = BatchedFormationEnv(cfg, 1, autoreset=False)
    flt = SafetyFilter(cfg, (1, 1))
    obs, _ = env.reset(seed=0)
    a, dt = cfg.contract.leader_accel, cfg.drive().dt
    for k in range(delay + 8):
        missed = k == delay + 6
        seen_now = obs.copy()
        if missed:  # the frame without its detection (as a dropped frame arrives)
            seen_now[..., 2] = 0.0
        res = flt.filter(seen_now, np.zeros((1, 1, 2)))
        V = flt._work[0, W_V]
        if missed:
            assert res.rows[0, 0, 0] and res.status[0, 0] == QPStatus.COASTING
            j = 1 + delay + 1
            assert V == pytest.approx(a * dt**2 * j * (j + 1) / 2, rel=1e-12)
        elif k == delay + 7:  # seen again: W = 1/2
            j = 1 + delay
            assert res.velocity_valid[0, 0, 0] and res.rows[0, 0, 0]
            assert V == pytest.approx(a * dt**2 * j * (j + 1 + 1.0) / 2, rel=1e-12)
        obs, *_ = env.step(res.action)


@pytest.mark.parametrize("lo, hi, want", [(0.8, 1.1, 0.2), (0.95, 1.3, 0.3), (1.0, 1.0, 0.0)])
def test_focal_error_is_the_largest_relative_error_of_the_focal_range(lo, hi, want):
    # max |1 - s| over [focal_scale_min, focal_scale_max]: the margin's and the innovation
    # allowance's calibration term (filter_kernels._innovation_allowance)
    cfg = load_scenario("paper_single", {"contract.focal_scale_min": lo,
                                         "contract.focal_scale_max": hi})  # fmt: skip
    assert cfg.resolved_contract.focal_error == pytest.approx(want, abs=1e-15)


def test_station_keeping_floor_is_the_steady_turn_plus_twice_the_leader_accel():
    # the floor of follower_leader_accel: the robots' fastest steady turn, plus 2 a_L (the
    # default robots at dt = 0.05 s: 3.0 + 2.0 = 5.0 m/s^2, docs/contract.md)
    for a in (1.0, 0.5):
        cfg = load_scenario("paper_triangle", {"contract.leader_accel": a})
        r, dt = cfg.robot, cfg.drive().dt
        turn = steady_turn_accel(max(abs(r.v_min), abs(r.v_max)), r.omega_max, dt)
        assert station_keeping_accel(cfg) == pytest.approx(turn + 2.0 * a, rel=1e-15)
    assert station_keeping_accel(load_scenario("paper_triangle")) == pytest.approx(5.0, abs=0.01)


def test_compiled_discrete_target_is_its_formula():
    # max(0, margin + (1 - gamma dt)(h - margin)), gamma dt capped at 1: the compiled one the
    # shield runs and the numpy twin, margin included
    rng = np.random.default_rng(5)
    for _ in range(500):
        h, gamma = rng.uniform(-0.5, 1.0), rng.uniform(0.1, 30.0)
        dt, margin = rng.uniform(0.01, 0.1), rng.uniform(0.0, 0.3)
        lam = max(0.0, 1.0 - gamma * dt)
        want = max(0.0, margin + lam * (h - margin))
        assert discrete_target_point(h, gamma, dt, margin) == pytest.approx(want, abs=1e-15)
        assert float(discrete_target(h, gamma, dt, margin)) == pytest.approx(want, abs=1e-15)
    # from h = 0 the target is margin gamma dt above 0: the margin matters
    assert discrete_target_point(0.0, 2.0, 0.05, 0.05) == pytest.approx(0.005, rel=1e-12)


@pytest.mark.parametrize("sets", [{}, {"noise.pixel_std": 0.7}, {"noise.round_pixels": True},
                                  {"noise.pixel_std": 1.0, "noise.round_pixels": True,
                                   "contract.pixel_std": 1.5}])  # fmt: skip
def test_tracker_and_contract_share_the_pixel_variance(sets):
    cfg = load_scenario("paper_triangle", sets)
    c = cfg.resolved_contract
    want = c.pixel_std**2 + (1.0 / 12.0 if c.round_pixels else 0.0)
    assert ROUNDING_VARIANCE == 1.0 / 12.0
    assert c.pixel_variance == pytest.approx(want, rel=1e-15)
    tracker = LeaderTracker.from_config(cfg, (1, 2))
    flt = SafetyFilter(cfg, (1, 2))
    assert flt._params[P_PIXEL_VARIANCE] == c.pixel_variance
    # the tracker floors a noiseless camera's variance (PIXEL_STD_FLOOR) for its inverses
    assert tracker.pixel_var == max(c.pixel_variance, PIXEL_STD_FLOOR**2)


def _series(phi: float):
    """sin(phi)/phi, (1 - cos phi)/phi and their derivatives, from 30 terms of their Taylor
    series (exact to rounding for |phi| <= 2): the reference for both of step_terms' branches."""
    s = c = ds = dc = 0.0
    for n in range(30):
        sign = -1.0 if n % 2 else 1.0
        s += sign * phi ** (2 * n) / math.factorial(2 * n + 1)
        c += sign * phi ** (2 * n + 1) / math.factorial(2 * n + 2)
        if n > 0:
            ds += sign * (2 * n) * phi ** (2 * n - 1) / math.factorial(2 * n + 1)
        dc += sign * (2 * n + 1) * phi ** (2 * n) / math.factorial(2 * n + 2)
    return s, c, ds, dc


@pytest.mark.parametrize("phi", [1e-7, 1e-4, 9.99e-4, 1.001e-3, 3e-3, 0.05, 0.3, 0.999, 1.5])
def test_exact_step_matches_the_closed_forms_across_the_small_angle_threshold(phi):
    v, dt = 1.3, 0.05
    T = step_terms(v, phi / dt, dt)
    s, c, ds, dc = _series(phi)
    tol = dict(rel=1e-12, abs=1e-18)
    assert T.dx == pytest.approx(v * dt * s, **tol)
    assert T.dy == pytest.approx(v * dt * c, **tol)
    assert T.ddx_dv == pytest.approx(dt * s, **tol)
    assert T.ddy_dv == pytest.approx(dt * c, **tol)
    # the derivatives' closed forms cancel for small phi: looser there (the series are exact)
    dtol = dict(rel=1e-9 if phi > 1e-3 else 1e-12, abs=1e-15)
    assert T.ddx_domega == pytest.approx(v * dt * dt * ds, **dtol)
    assert T.ddy_domega == pytest.approx(v * dt * dt * dc, **dtol)
    assert T.cos_phi == pytest.approx(math.cos(phi), rel=1e-15)
    assert T.sin_phi == pytest.approx(math.sin(phi), rel=1e-14)


def test_every_mutant_of_contract_mutants_names_a_line_that_exists_once():
    """``scripts/contract_mutants.py`` mutates lines by their text: a refactor that rewrites one
    (the kernel's named blocks did) must update the script, or its run stops on that mutant."""
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("contract_mutants",
                                                  root / "scripts" / "contract_mutants.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert len(mod.MUTANTS) >= 20
    for name, path, line, mutated in mod.MUTANTS:
        assert (root / path).read_text().count(line) == 1, (name, path)
        assert mutated != line, name
