"""Unicycle kinematics (eq. 1) integrated exactly, and the relative kinematics in F_i."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from visform_env.camera import relative_body, rotate_world_to_body
from visform_env.dynamics import (
    Drive,
    action_to_input,
    action_to_input_point,
    input_to_action,
    input_to_action_point,
    leader_velocity_body,
    predict_relative,
    predict_relative_jacobian,
    relative_rate_matrix,
    transition_matrix,
    unicycle_displacement,
    unicycle_step,
    wrap_angle,
)

SETTINGS = settings(max_examples=150, deadline=None, database=None)

finite = st.floats(-10.0, 10.0, allow_nan=False)
speed = st.floats(-2.0, 2.0, allow_nan=False)
turn = st.one_of(
    st.floats(-5.0, 5.0, allow_nan=False),
    st.sampled_from([0.0, 1e-9, -1e-9, 1e-12, 0.02, -0.02, 0.0200001]),
)
step = st.sampled_from([0.01, 0.05, 0.1, 0.5])
heading = st.floats(-math.pi, math.pi, allow_nan=False)

V_GRID = [-1.5, -0.3, 0.0, 0.7, 1.5]
W_GRID = [-10.0, -2.0, -0.5, -1e-9, 0.0, 1e-9, 1e-6, 0.3, 2.0]


def euler_reference(pose: np.ndarray, u: np.ndarray, dt: float, n: int = 20000) -> np.ndarray:
    """Forward Euler on eq. (1) with n sub-steps (vectorised over leading dims)."""
    x, y, th = (pose[..., i].astype(float).copy() for i in range(3))
    v, w = u[..., 0], u[..., 1]
    h = dt / n
    for _ in range(n):
        x += h * v * np.cos(th)
        y += h * v * np.sin(th)
        th += h * w
    return np.stack((x, y, th), axis=-1)


def angle_diff(a, b):
    return np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))


# ---------------------------------------------------------------- eq. (1), exact step


@pytest.mark.parametrize("dt", [0.05, 0.5])
def test_exact_step_matches_fine_euler(dt):
    rng = np.random.default_rng(0)
    grid = np.array(list(itertools.product(V_GRID, W_GRID)))
    n = len(grid)
    pose = np.column_stack(
        (rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-3.1, 3.1, n))
    )
    exact = unicycle_step(pose, grid, dt)
    ref = euler_reference(pose, grid, dt)
    # Euler's position error is about |v omega| dt^2 / (2 n)
    tol = 2e-6 + np.abs(grid[:, 0] * grid[:, 1]) * dt**2 / 20000
    err = np.hypot(exact[:, 0] - ref[:, 0], exact[:, 1] - ref[:, 1])
    assert np.all(err <= tol), err.max()
    np.testing.assert_allclose(angle_diff(exact[:, 2], ref[:, 2]), 0.0, atol=1e-9)


def test_straight_line_and_pure_rotation():
    pose = np.array([1.0, -2.0, math.radians(30)])
    out = unicycle_step(pose, np.array([2.0, 0.0]), 0.5)
    np.testing.assert_allclose(out, [1 + math.cos(math.radians(30)), -2 + 0.5, pose[2]], atol=1e-15)
    out = unicycle_step(pose, np.array([0.0, 1.0]), 0.5)
    np.testing.assert_allclose(out, [1.0, -2.0, pose[2] + 0.5], atol=1e-15)
    # negative v drives backwards along the heading
    out = unicycle_step(pose, np.array([-2.0, 0.0]), 0.5)
    np.testing.assert_allclose(out[:2], [1 - math.cos(math.radians(30)), -2 - 0.5], atol=1e-15)


def test_quarter_circle():
    # v = omega R: a quarter turn at radius 2 from the origin facing +x ends at (2, 2) facing +y
    R, w = 2.0, 0.5
    dt = (math.pi / 2) / w
    out = unicycle_step(np.zeros(3), np.array([w * R, w]), dt)
    np.testing.assert_allclose(out, [2.0, 2.0, math.pi / 2], atol=1e-12)


@pytest.mark.parametrize("omega", [1e-9, -1e-9, 1e-12, 1e-6, -1e-5])
def test_tiny_omega_is_exact_without_cancellation(omega):
    v, dt = 1.3, 0.05
    dp, dth = unicycle_displacement(np.array([v, omega]), dt)
    phi = omega * dt
    s = v * dt
    # Taylor series of s sin(phi)/phi and s (1 - cos phi)/phi
    assert dp[0] == pytest.approx(s * (1 - phi**2 / 6 + phi**4 / 120), rel=1e-15)
    assert dp[1] == pytest.approx(s * (phi / 2 - phi**3 / 24), rel=1e-14)
    assert dth == phi
    straight, _ = unicycle_displacement(np.array([v, 0.0]), dt)
    assert straight.tolist() == [s, 0.0]


def test_displacement_continuous_at_zero():
    dt = 0.1
    omegas = np.array([-1e-3, -1e-7, -1e-12, 0.0, 1e-12, 1e-7, 1e-3])
    u = np.column_stack((np.full_like(omegas, 1.0), omegas))
    dp, _ = unicycle_displacement(u, dt)
    assert np.all(np.isfinite(dp))
    np.testing.assert_allclose(dp[:, 0], 0.1, atol=1e-8)
    np.testing.assert_allclose(dp[:, 1], 0.1 * omegas * dt / 2, atol=1e-12)


@SETTINGS
@given(x=finite, y=finite, th=heading, v=speed, w=turn, dt=step)
# a sub-ulp move on the diagonal: both coordinates round up by one ulp of 9.5
@example(x=9.5, y=9.5, th=math.pi / 4, v=1.4e-13, w=0.0, dt=0.01)
def test_step_heading_wrapped_and_equivalent(x, y, th, v, w, dt):
    out = unicycle_step(np.array([x, y, th]), np.array([v, w]), dt)
    assert np.all(np.isfinite(out))
    assert -math.pi <= out[2] <= math.pi
    assert angle_diff(out[2], th + w * dt) < 1e-12
    # distance travelled along an arc: the chord is at most |v| dt, up to the rounding of the
    # new position itself (half an ulp per coordinate, so up to one ulp of each in the chord)
    rounding = math.hypot(math.ulp(out[0]), math.ulp(out[1]))
    assert math.hypot(out[0] - x, out[1] - y) <= abs(v) * dt * (1 + 1e-12) + rounding + 1e-15


@SETTINGS
@given(th=st.floats(-1e3, 1e3, allow_nan=False))
def test_wrap_angle_range_and_equivalence(th):
    w = float(wrap_angle(np.float64(th)))
    assert -math.pi <= w <= math.pi
    assert angle_diff(w, th) < 1e-9


@pytest.mark.parametrize("th", [-math.pi, 0.0, 1.0, -1.0, math.pi - 1e-9])
def test_wrap_angle_fixed_points(th):
    assert wrap_angle(np.float64(th)) == pytest.approx(th, abs=1e-15)


def test_wrap_angle_maps_pi_to_minus_pi():
    assert wrap_angle(np.float64(math.pi)) == -math.pi
    assert wrap_angle(np.float64(3 * math.pi)) == -math.pi


def test_wrap_angle_half_open_just_below_minus_pi():
    th = np.nextafter(-np.pi, -np.inf)
    assert -np.pi <= wrap_angle(th) < np.pi


def test_step_batched_over_leading_dims():
    rng = np.random.default_rng(3)
    pose = rng.normal(size=(3, 4, 3))
    u = rng.normal(size=(3, 4, 2))
    out = unicycle_step(pose, u, 0.05)
    assert out.shape == (3, 4, 3)
    for idx in np.ndindex(3, 4):
        np.testing.assert_array_equal(out[idx], unicycle_step(pose[idx], u[idx], 0.05))


# ---------------------------------------------------------------- relative kinematics


def _world_setup(rng, n):
    pose = np.column_stack((rng.uniform(-3, 3, (n, 2)), rng.uniform(-3.1, 3.1, n)))
    leader = pose[:, :2] + rng.uniform(-4, 4, (n, 2))
    vel_world = rng.uniform(-1.5, 1.5, (n, 2))
    u = np.column_stack((rng.uniform(-1.5, 1.5, n), rng.uniform(-2, 2, n)))
    u[:5, 1] = [0.0, 1e-9, -1e-9, 1e-3, -1e-3]
    return pose, leader, vel_world, u


@pytest.mark.slow
@pytest.mark.parametrize("dt", [0.05, 0.3])
def test_predict_relative_matches_world_simulation(dt):
    rng = np.random.default_rng(4)
    pose, leader, vel_world, u = _world_setup(rng, 40)
    r = relative_body(pose, leader)
    w = rotate_world_to_body(vel_world, pose[:, 2])  # in F_i at the start of the step
    pose_next = unicycle_step(pose, u, dt)
    expected = relative_body(pose_next, leader + vel_world * dt)
    np.testing.assert_allclose(predict_relative(r, w, u, dt), expected, atol=1e-12)


def test_relative_rate_matrix_is_the_derivative():
    # d r/dt = M(r) u + w, checked against predict_relative over a tiny step
    rng = np.random.default_rng(5)
    r = rng.uniform(-3, 3, (30, 2))
    w = rng.uniform(-1, 1, (30, 2))
    u = rng.uniform(-2, 2, (30, 2))
    M = relative_rate_matrix(r)
    assert M.shape == (30, 2, 2)
    np.testing.assert_array_equal(M[:, 0, 0], -1.0)
    np.testing.assert_array_equal(M[:, 1, 0], 0.0)
    np.testing.assert_array_equal(M[:, 0, 1], r[:, 1])
    np.testing.assert_array_equal(M[:, 1, 1], -r[:, 0])
    h = 1e-6
    rate = (predict_relative(r, w, u, h) - predict_relative(r, w, u, -h)) / (2 * h)
    np.testing.assert_allclose(rate, np.einsum("nij,nj->ni", M, u) + w, atol=1e-7)


PHI_EDGE = 1e-3  # predict_relative_jacobian switches to a series below |omega dt| = 1e-3


@pytest.mark.parametrize("dt", [0.05, 0.5])
def test_predict_relative_jacobian_matches_finite_differences(dt):
    rng = np.random.default_rng(6)
    n = 60
    r = rng.uniform(-4, 4, (n, 2))
    w = rng.uniform(-1.5, 1.5, (n, 2))
    u = np.column_stack((rng.uniform(-1.5, 1.5, n), rng.uniform(-3, 3, n)))
    edge = PHI_EDGE / dt
    special = [0.0, 1e-9, -1e-9, edge * 0.999, edge * 1.001, -edge * 0.999, -edge * 1.001, 1e-2]
    u[: len(special), 1] = special
    value, J = predict_relative_jacobian(r, w, u, dt)
    np.testing.assert_allclose(value, predict_relative(r, w, u, dt), atol=1e-14)
    assert J.shape == (n, 2, 2)
    eps = 1e-6
    for j in range(2):
        d = np.zeros(2)
        d[j] = eps
        fd = (predict_relative(r, w, u + d, dt) - predict_relative(r, w, u - d, dt)) / (2 * eps)
        np.testing.assert_allclose(J[..., j], fd, atol=1e-8)


def test_predict_relative_jacobian_continuous_across_series_switch():
    r, w, dt = np.array([2.0, 0.7]), np.array([0.3, -0.4]), 0.05
    edge = PHI_EDGE / dt
    below = np.array([1.2, edge * (1 - 1e-9)])
    above = np.array([1.2, edge * (1 + 1e-9)])
    _, J1 = predict_relative_jacobian(r, w, below, dt)
    _, J2 = predict_relative_jacobian(r, w, above, dt)
    np.testing.assert_allclose(J1, J2, atol=1e-11)


def test_predict_relative_jacobian_batched():
    rng = np.random.default_rng(7)
    r = rng.uniform(1, 3, (2, 3, 2, 2))
    w = rng.uniform(-1, 1, (2, 3, 2, 2))
    u = rng.uniform(-1, 1, (2, 3, 1, 2))  # one input per follower, broadcast over its slots
    value, J = predict_relative_jacobian(r, w, u, 0.05)
    assert value.shape == (2, 3, 2, 2) and J.shape == (2, 3, 2, 2, 2)
    for idx in np.ndindex(2, 3, 2):
        v1, J1 = predict_relative_jacobian(r[idx], w[idx], u[idx[:2]][0], 0.05)
        np.testing.assert_allclose(value[idx], v1, atol=1e-15)
        np.testing.assert_allclose(J[idx], J1, atol=1e-15)


# ---------------------------------------------------------------- leader velocity (Sec. 3.2)


@SETTINGS
@given(
    x=finite,
    y=finite,
    th=heading,
    lx=finite,
    ly=finite,
    v=speed,
    w=turn,
    dt=step,
)
def test_stationary_leader_gives_zero_velocity(x, y, th, lx, ly, v, w, dt):
    pose = np.array([x, y, th])
    p = np.array([lx, ly])
    u = np.array([v, w])
    r_prev = relative_body(pose, p)
    r_now = relative_body(unicycle_step(pose, u, dt), p)
    est = leader_velocity_body(r_prev, r_now, u, dt)
    np.testing.assert_allclose(est, 0.0, atol=1e-12 * (1 + np.abs(r_prev).max()) / dt)


@pytest.mark.parametrize("dt", [0.05, 0.2])
def test_leader_velocity_recovers_world_velocity_in_current_frame(dt):
    rng = np.random.default_rng(8)
    pose, leader, vel_world, u = _world_setup(rng, 40)
    pose_next = unicycle_step(pose, u, dt)
    r_prev = relative_body(pose, leader)
    r_now = relative_body(pose_next, leader + vel_world * dt)
    est = leader_velocity_body(r_prev, r_now, u, dt)
    expected = rotate_world_to_body(vel_world, pose_next[:, 2])  # in the *current* F_i
    np.testing.assert_allclose(est, expected, atol=1e-10)


def test_leader_velocity_inverts_predict_relative():
    rng = np.random.default_rng(9)
    r = rng.uniform(-4, 4, (50, 2))
    w = rng.uniform(-1.5, 1.5, (50, 2))
    u = np.column_stack((rng.uniform(-1.5, 1.5, 50), rng.uniform(-2, 2, 50)))
    u[:3, 1] = [0.0, 1e-9, -1e-9]
    dt = 0.05
    r_next = predict_relative(r, w, u, dt)
    est = leader_velocity_body(r, r_next, u, dt)
    # the same world velocity, expressed in the frame after the follower's turn omega dt
    np.testing.assert_allclose(est, rotate_world_to_body(w, u[:, 1] * dt), atol=1e-11)


# ---------------------------------------------------------------- transition matrix


@pytest.mark.parametrize("dt", [0.05, 0.5])
def test_transition_matrix_consistent_with_predict_relative(dt):
    rng = np.random.default_rng(10)
    n = 30
    r = rng.uniform(-4, 4, (n, 2))
    w = rng.uniform(-1.5, 1.5, (n, 2))
    u = np.column_stack((rng.uniform(-1.5, 1.5, n), rng.uniform(-3, 3, n)))
    u[:2, 1] = [0.0, 1e-9]
    F = transition_matrix(u, dt)
    assert F.shape == (n, 4, 4)
    state = np.concatenate((r, w), axis=-1)
    lin = np.einsum("nij,nj->ni", F, state)
    dp, phi = unicycle_displacement(u, dt)
    # offset: -R(-phi) dp(u), independent of (r, w)
    offset = -rotate_world_to_body(dp, phi)
    np.testing.assert_allclose(lin[:, :2] + offset, predict_relative(r, w, u, dt), atol=1e-12)
    np.testing.assert_allclose(lin[:, 2:], rotate_world_to_body(w, phi), atol=1e-14)
    # the linear part does not depend on v
    u2 = u.copy()
    u2[:, 0] = 0.0
    np.testing.assert_array_equal(transition_matrix(u2, dt), F)
    # linear in (r, w): the offset is exactly predict_relative at (r, w) = 0
    np.testing.assert_allclose(offset, predict_relative(np.zeros((n, 2)), np.zeros((n, 2)), u, dt))


def test_transition_matrix_identity_for_no_turn():
    F = transition_matrix(np.array([1.0, 0.0]), 0.1)
    expected = np.eye(4)
    expected[0, 2] = expected[1, 3] = 0.1
    np.testing.assert_array_equal(F, expected)


def test_transition_matrix_batched():
    u = np.random.default_rng(11).normal(size=(2, 3, 2))
    F = transition_matrix(u, 0.05)
    assert F.shape == (2, 3, 4, 4)
    for idx in np.ndindex(2, 3):
        np.testing.assert_array_equal(F[idx], transition_matrix(u[idx], 0.05))


# --------------------------------------------------------------------------- action <-> input


def _drive() -> Drive:
    return Drive(np.array([-1.5, -2.0]), np.array([1.5, 2.0]), 0.05)


@given(st.floats(-3.0, 3.0, allow_nan=False), st.floats(-3.0, 3.0, allow_nan=False))
@SETTINGS
def test_action_map_array_form_equals_the_compiled_one(a0, a1):
    """The numpy pair and the compiled scalar pair are one map, bit for bit (float64)."""
    drive = _drive()
    u = action_to_input(np.array([a0, a1]), drive)
    for c, a in enumerate((a0, a1)):
        assert u[c] == action_to_input_point(a, drive.lower[c], drive.upper[c])
        back = input_to_action(u, drive)[c]
        assert back == input_to_action_point(u[c], drive.lower[c], drive.upper[c])
        assert back == pytest.approx(min(max(a, -1.0), 1.0), abs=1e-12)


def test_action_map_ends_and_clipping():
    drive = _drive()
    np.testing.assert_array_equal(action_to_input(np.array([-1.0, 1.0]), drive), [-1.5, 2.0])
    np.testing.assert_array_equal(action_to_input(np.array([-7.0, 7.0]), drive), [-1.5, 2.0])
    np.testing.assert_allclose(input_to_action(np.array([0.0, 0.0]), drive), [0.0, 0.0])
    # the inverse is not clipped: an input outside the box maps outside [-1, 1]
    assert input_to_action(np.array([3.0, 0.0]), drive)[0] == pytest.approx(2.0)  # 2 v_max


def test_scenario_drive_is_the_one_reader_of_dt():
    from visform_env.core import FormationCore
    from visform_env.scenario import load_scenario

    cfg = load_scenario("paper_single", ["episode.dt=0.02", "robot.v_min=-0.5"])
    drive = cfg.drive()
    assert drive.dt == 0.02
    np.testing.assert_array_equal(drive.lower, [-0.5, -cfg.robot.omega_max])
    np.testing.assert_array_equal(drive.upper, [cfg.robot.v_max, cfg.robot.omega_max])
    assert FormationCore(cfg).dt == 0.02


@pytest.mark.parametrize("phi", [9.99e-4, -9.99e-4, 7e-4, 3e-4, -1e-4])
def test_step_terms_series_match_the_closed_forms_to_rounding_below_the_threshold(phi):
    """Below ``|phi| = 1e-3`` ``step_terms`` uses the series of ``sin(phi)/phi``,
    ``(1 - cos phi)/phi`` and their derivatives, which its docstring calls exact to rounding
    there: against the closed forms in 50-digit arithmetic (mpmath) the terms agree within
    4e-16 relative (``d sinc``, whose series stops one term earlier, within 5e-15: its next
    term, ``-phi^5 / 840``, is 3.6e-15 of it at 1e-3), so a wrong sign of a series' last term
    (5e-15 to 3e-14 at phi = 1e-3, which the coarser tests here let through: mutmut, issue 23)
    is seen."""
    mp = pytest.importorskip("mpmath")
    from visform_env.dynamics import step_terms

    mp.mp.dps = 50
    p = mp.mpf(phi)
    sinc = mp.sin(p) / p
    cosc = (1 - mp.cos(p)) / p
    want = (sinc, cosc, (mp.cos(p) - sinc) / p, (mp.sin(p) - cosc) / p)
    T = step_terms(1.0, phi, 1.0)  # v dt = dt = 1: the terms themselves
    got = (T.dx, T.dy, T.ddx_domega, T.ddy_domega)
    for g, w, rtol in zip(got, want, (4e-16, 4e-16, 5e-15, 4e-16), strict=True):
        assert abs(g - float(w)) <= rtol * abs(float(w)), (g, float(w))
