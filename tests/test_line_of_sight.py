"""The line-of-sight barrier (visform.safety.barriers.line_of_sight): L1 against the exact
occlusion test, L2 against finite differences of the barrier along straight motions, and L3's
one-step guarantee on random layouts stepped with the exact unicycle, followers meeting their
rows (hypothesis)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from visform.safety.barriers.line_of_sight import (
    LineOfSightConfig,
    line_of_sight_rows,
    sight_geometry,
    valid_triples,
)
from visform_env.config import ConfigError
from visform_env.dynamics import unicycle_step
from visform_env.occlusion import occluded_point
from visform_env.scenario import load_scenario

SETTINGS = settings(max_examples=150, deadline=None, database=None)
ZC, HF, DT, GAMMA, OMEGA, V = 0.2, 0.5, 0.05, 2.0, 2.0, 1.5
LOWER, UPPER = np.array([-V, -OMEGA]), np.array([V, OMEGA])
coord = st.floats(-3.0, 3.0, allow_nan=False)


def _one(c, f, q, r, H, margin=0.0):
    """h of one triple: camera robot 0, leader robot 1, body robot 2."""
    poses = np.array([[[*c, 0.0], [*f, 0.0], [*q, 0.0]]])
    h, n, s_h = sight_geometry(poses, np.array([0]), np.array([[1, 1]]), np.array([0.1, 0.1, r]),
                               np.array([0.4, 0.4, H]), ZC, HF, margin)  # fmt: skip
    return h[0, 0, 0, 2], n[0, 0, 0, 2], s_h[2]


@SETTINGS
@given(coord, coord, coord, coord, coord, coord, st.floats(0.05, 0.5), st.floats(0.05, 1.2))
def test_barrier_sign_is_the_exact_occlusion_test(cx, cy, fx, fy, qx, qy, r, H):
    """L1 with no margin: h < 0 exactly when visform_env.occlusion's 3-D test says the body
    hides the feature (up to a tangent's rounding)."""
    h, _, s_h = _one((cx, cy), (fx, fy), (qx, qy), r, H)
    blocked = occluded_point(cx, cy, ZC, fx, fy, ZC + HF, qx, qy, r, H)
    if s_h == 0.0:  # a body no taller than the camera: no triple (valid_triples), no occlusion
        assert not blocked
    elif abs(h) > 1e-9:
        assert blocked == (h < 0), (h, blocked)


def test_barrier_sign_covers_both_cases():
    """The property above is not vacuous: a body across the sight line's lower part hides the
    feature, the same body beyond where the line rises above it does not."""
    h_in, _, s_h = _one((0, 0), (3, 0), (0.5, 0.05), 0.15, 0.4)
    h_out, _, _ = _one((0, 0), (3, 0), (2.0, 0.05), 0.15, 0.4)
    assert s_h == pytest.approx(0.4) and h_in < 0 < h_out
    assert occluded_point(0, 0, ZC, 3, 0, ZC + HF, 0.5, 0.05, 0.15, 0.4)
    assert not occluded_point(0, 0, ZC, 3, 0, ZC + HF, 2.0, 0.05, 0.15, 0.4)


@SETTINGS
@given(st.lists(st.floats(-3, 3, allow_nan=False), min_size=6, max_size=6),
       st.lists(st.floats(-1.5, 1.5, allow_nan=False), min_size=6, max_size=6),
       st.floats(0.05, 0.3))  # fmt: skip
def test_derivative_matches_finite_differences(pos, vel, r):
    """L2: d|d|/dt = n . (dq/dt - (1 - sigma) dc/dt - sigma de/dt), de/dt = (1 - s_H) dc/dt +
    s_H df/dt, against a central difference of L1 along straight motions (where the closest
    point is not switching between the segment's inside and its end)."""
    p0, v = np.array(pos).reshape(3, 2), np.array(vel).reshape(3, 2)
    H = 0.4
    h0, n, s_h = _one(*p0, r, H)
    c, f, q = p0
    g = s_h * (f - c)
    if g @ g < 1e-6 or h0 + r < 1e-3:
        return
    raw = (q - c) @ g / (g @ g)
    if min(abs(raw), abs(raw - 1.0)) < 1e-3:
        return  # at the switch between the inside and an end: only one-sided derivatives
    sigma = np.clip(raw, 0.0, 1.0)
    de = (1 - s_h) * v[0] + s_h * v[1]
    analytic = n @ (v[2] - (1 - sigma) * v[0] - sigma * de)
    eps = 1e-6
    hp, _, _ = _one(*(p0 + eps * v), r, H)
    hm, _, _ = _one(*(p0 - eps * v), r, H)
    assert (hp - hm) / (2 * eps) == pytest.approx(analytic, abs=1e-5)


# -------------------------------------------------------------- the one-step guarantee (L3)

# robot 0 the scripted leader, 1..4 followers; follower f's slot leaders
FOLLOWERS = np.array([1, 2, 3, 4])
SLOTS = np.array([[0, 0], [0, 1], [1, 2], [2, 3]])
MASK = np.array([[True, False], [True, True], [True, True], [True, True]])
RADIUS = np.full(5, 0.15)
HEIGHT = np.array([0.4, 0.4, 0.6, 0.4, 1.0])  # one tall body: s_H = 1, the planar limit
LEADER_STEP = 0.5 * 1.0 * DT**2


def _rows(poses, vel, a_f):
    known_t = np.full(5, np.nan)
    known_o = np.full(5, np.nan)
    known_t[0] = known_o[0] = LEADER_STEP
    if a_f > 0:
        known_t[1:] = a_f * DT**2
    return line_of_sight_rows(
        poses[None], vel[None], FOLLOWERS, SLOTS, MASK, RADIUS, HEIGHT, camera_height=ZC,
        feature_height=HF, margin=0.01, cbf_rate=GAMMA, dt=DT, omega_max=OMEGA,
        known_target=known_t, known_occluder=known_o, activation=1.0, lower=LOWER, upper=UPPER,
    )  # fmt: skip


def _h(poses):
    h, _, s_h = sight_geometry(poses[None], FOLLOWERS, SLOTS, RADIUS, HEIGHT, ZC, HF, 0.01)
    return h[0], valid_triples(FOLLOWERS, SLOTS, MASK, s_h, 5)


def _step_checked(seed: int, a_f: float) -> tuple[int, int]:
    """One random layout stepped (``test_one_step_guarantee``); returns how many triples it
    checked, and how many of them started within 0.1 m of the border."""
    rng = np.random.default_rng(seed)
    poses = np.column_stack((rng.uniform(-0.8, 0.8, (5, 2)), rng.uniform(-np.pi, np.pi, 5)))
    d = poses[:, None, :2] - poses[None, :, :2]
    gap = np.hypot(d[..., 0], d[..., 1]) + np.eye(5) * 9
    if gap.min() < 0.3:  # bodies overlap: not a layout the collision rows allow
        return 0, 0
    u = np.column_stack((rng.uniform(-V, V, 4), rng.uniform(-OMEGA, OMEGA, 4)))
    after = poses.copy()
    after[1:] = unicycle_step(poses[1:], u, DT)
    w_lead = rng.uniform(-1.5, 1.5, 2)
    after[0, :2] = poses[0, :2] + w_lead * DT + rng.uniform(-1, 1, 2) * LEADER_STEP / np.sqrt(2)
    vel = np.zeros((5, 2))
    vel[0] = w_lead
    # followers' velocities: their motion over the step, off by at most a_f dt^2
    vel[1:] = (after[1:, :2] - poses[1:, :2]) / DT + rng.uniform(-1, 1, (4, 2)) * (
        a_f * DT / 4)
    A, b, active, unmet = _rows(poses, vel, a_f)
    lo = np.where(active[0, :, 0], b[0, :, 0], -V)
    hi = np.where(active[0, :, 1], -b[0, :, 1], V)
    both = active[0].all(-1)
    assert np.all(b[0, both, 0] <= -b[0, both, 1])  # a conflict keeps one side (docstring)
    if unmet.any() or np.any(lo > hi):  # a row dropped or beyond the box: no promise
        return 0, 0
    u[:, 0] = np.clip(u[:, 0], lo, hi)
    after[1:] = unicycle_step(poses[1:], u, DT)
    off = after[1:, :2] - poses[1:, :2] - vel[1:] * DT
    if a_f > 0 and np.any(np.hypot(off[:, 0], off[:, 1]) > a_f * DT**2):
        return 0, 0  # a target's motion outside its known bound: the hypothesis fails
    h0, valid = _h(poses)
    h1, _ = _h(after)
    promised = valid & (h0 < 1.0)
    assert np.all(h1[promised] >= (1 - GAMMA * DT) * h0[promised] - 1e-9), (
        h0[promised], h1[promised])  # fmt: skip
    assert np.all(h1[valid & (h0 >= 1.0)] >= 0.0)
    return int(promised.sum()), int((promised & (h0 < 0.1)).sum())


@settings(max_examples=300, deadline=None, database=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([0.0, 10.0]))
def test_one_step_guarantee(seed, a_f):
    """From random layouts of five robots packed within 1.6 m (so bodies sit near sight
    lines), every follower takes a random input clipped into its v interval and a random turn
    rate, the leader moves within its contract: every triple ends the step with
    h' >= (1 - gamma dt) h (and h' >= 0 where it started at or above its activation). With
    a_f > 0 the followers' velocities are their motion over the step within a_f dt^2, as the
    rate box keeps a target (the hypothesis of the known motion)."""
    _step_checked(seed, a_f)


def test_one_step_guarantee_covered_near_the_border():
    """The property above checks triples near h = 0, not only far ones: on fixed seeds, 751
    triples (30 within 0.1 m of the border) with every follower acting, 446 (7) with known
    targets, whose layouts more often leave no v meeting every row."""
    for a_f, seeds, near in ((0.0, 400, 20), (10.0, 3000, 5)):
        counts = np.array([_step_checked(seed, a_f) for seed in range(seeds)]).sum(0)
        assert counts[1] >= near, (a_f, counts)


def test_bounds_beyond_the_qp_box_are_cut_to_its_edge():
    """A follower whose QP box (a rate box, ``v_box``) cannot reach its v interval gets rows at
    the box's nearest edge, met by some input of the box, and the triple counted unmet: the
    QP stays feasible instead of relaxing (which would soften its visibility rows too)."""
    found = 0
    for seed in range(400):
        rng = np.random.default_rng(seed)
        poses = np.column_stack((rng.uniform(-0.8, 0.8, (5, 2)), rng.uniform(-np.pi, np.pi, 5)))
        vel = np.zeros((5, 2))
        A, b, active, unmet = _rows(poses, vel, 0.0)
        lo = np.where(active[0, :, 0], b[0, :, 0], -V)
        hi = np.where(active[0, :, 1], -b[0, :, 1], V)
        bounded_ = active[0].any(-1)
        if not bounded_.any():
            continue
        # a box of width 0.1 around a speed outside the follower's interval
        centre = np.where(active[0, :, 0], lo - 0.3, hi + 0.3)
        box = np.stack((centre - 0.05, centre + 0.05), -1)[None]
        A2, b2, act2, unmet2 = line_of_sight_rows(
            poses[None], vel[None], FOLLOWERS, SLOTS, MASK, RADIUS, HEIGHT, camera_height=ZC,
            feature_height=HF, margin=0.01, cbf_rate=GAMMA, dt=DT, omega_max=OMEGA,
            known_target=np.where(np.arange(5) == 0, LEADER_STEP, np.nan),
            known_occluder=np.where(np.arange(5) == 0, LEADER_STEP, np.nan), activation=1.0,
            lower=LOWER, upper=UPPER, v_box=box,
        )  # fmt: skip
        for f in np.flatnonzero(bounded_):
            lo2 = b2[0, f, 0] if act2[0, f, 0] else box[0, f, 0]
            hi2 = -b2[0, f, 1] if act2[0, f, 1] else box[0, f, 1]
            assert box[0, f, 0] <= lo2 + 1e-12 and hi2 <= box[0, f, 1] + 1e-12
            assert lo2 <= hi2 + 1e-12  # some speed in the box meets both rows
            # the cut bound is counted (it may have been cut to the actuator box already)
            assert unmet2[0, f] >= max(unmet[0, f], 1)
            found += 1
    assert found >= 50, found


# -------------------------------------------------------------------- config and scenarios


@pytest.mark.parametrize(("field", "value", "match"), [
    ("margin", float("nan"), "barriers.line_of_sight.margin"),
    ("margin", -0.1, "barriers.line_of_sight.margin"),
    ("cbf_rate", float("inf"), "barriers.line_of_sight.cbf_rate"),
    ("activation", 0.0, "barriers.line_of_sight.activation"),
    ("enabled", "yes", "barriers.line_of_sight.enabled"),
])  # fmt: skip
def test_bad_fields_are_named(field, value, match):
    with pytest.raises(ConfigError, match=match):
        LineOfSightConfig(**{field: value})


def test_off_unless_enabled():
    from visform.safety.barriers import compose

    for name in ("dense10", "wedge10", "paper_triangle"):
        composed = compose(load_scenario(name))
        assert composed is None or "line_of_sight" not in composed.names
    on = compose(load_scenario("dense10", ["barriers.line_of_sight.enabled=true"]))
    assert "line_of_sight" in on.names


def test_activation_shorter_than_a_step_is_refused():
    from visform.safety.barriers import compose

    with pytest.raises(ConfigError, match="barriers.line_of_sight.activation"):
        compose(load_scenario("dense10", ["barriers.line_of_sight.enabled=true",
                                          "barriers.line_of_sight.activation=0.1"]))
