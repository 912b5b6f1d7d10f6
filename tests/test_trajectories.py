"""Scripted leader trajectories: positions, velocities (= d position / dt), headings, speeds."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from visform_env.config import LeaderConfig
from visform_env.scenario import load_scenario
from visform_env.trajectories import leader_state

SQUARE = ((0.0, 0.0), (4.0, 0.0), (4.0, 3.0), (0.0, 3.0))

CONFIGS = {
    "circle": LeaderConfig(
        trajectory="circle", speed=0.9, center=(1.0, -2.0), radius=3.0, start_angle_deg=30.0
    ),
    "circle_cw": LeaderConfig(
        trajectory="circle", speed=1.3, radius=2.0, start_angle_deg=-90.0, clockwise=True
    ),
    "line": LeaderConfig(trajectory="line", speed=0.7, start=(1.0, 2.0), heading_deg=135.0),
    "figure_eight": LeaderConfig(
        trajectory="figure_eight", speed=0.6, start=(2.0, -1.0), size=8.0, heading_deg=20.0
    ),
    "waypoints_loop": LeaderConfig(trajectory="waypoints", speed=0.5, waypoints=SQUARE, loop=True),
    "waypoints_open": LeaderConfig(trajectory="waypoints", speed=0.5, waypoints=SQUARE, loop=False),
    "stationary": LeaderConfig(trajectory="stationary", start=(3.0, 4.0), heading_deg=45.0),
}


def fd_velocity(cfg: LeaderConfig, t: np.ndarray, h: float = 1e-6) -> np.ndarray:
    p1, _, _ = leader_state(cfg, t + h)
    p0, _, _ = leader_state(cfg, t - h)
    return (p1 - p0) / (2 * h)


def waypoint_corner_times(cfg: LeaderConfig) -> np.ndarray:
    pts = np.asarray(cfg.waypoints + ((cfg.waypoints[0],) if cfg.loop else ()))
    cum = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))))
    return cum / cfg.speed


@pytest.mark.parametrize("kind", sorted(CONFIGS))
def test_velocity_is_the_time_derivative_of_position(kind):
    cfg = CONFIGS[kind]
    t = np.linspace(0.01, 60.0, 997)
    if cfg.trajectory == "waypoints":
        corners = waypoint_corner_times(cfg)
        period = corners[-1]
        phase = np.mod(t, period) if cfg.loop else t
        # away from the corners (and the end), where the velocity jumps
        near = np.min(np.abs(phase[:, None] - corners[None, :]), axis=1) < 1e-3
        t = t[~near]
    _, _, vel = leader_state(cfg, t)
    np.testing.assert_allclose(vel, fd_velocity(cfg, t), atol=1e-6)


@pytest.mark.parametrize("kind", sorted(CONFIGS))
def test_shapes_and_scalar_time(kind):
    cfg = CONFIGS[kind]
    t = np.linspace(0.0, 10.0, 12).reshape(3, 4)
    pos, heading, vel = leader_state(cfg, t)
    assert pos.shape == (3, 4, 2) and heading.shape == (3, 4) and vel.shape == (3, 4, 2)
    p0, h0, v0 = leader_state(cfg, 2.5)
    assert p0.shape == (2,) and np.ndim(h0) == 0 and v0.shape == (2,)
    p, h, v = leader_state(cfg, np.array([2.5]))
    np.testing.assert_allclose(p[0], p0)
    np.testing.assert_allclose(v[0], v0)
    assert np.all((heading >= -math.pi) & (heading <= math.pi))
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))


@pytest.mark.parametrize("kind", ["circle", "circle_cw", "line", "figure_eight", "waypoints_loop"])
def test_heading_follows_velocity(kind):
    cfg = CONFIGS[kind]
    t = np.linspace(0.05, 40.0, 400)
    _, heading, vel = leader_state(cfg, t)
    np.testing.assert_allclose(np.cos(heading) * np.hypot(*vel.T), vel[:, 0], atol=1e-9)
    np.testing.assert_allclose(np.sin(heading) * np.hypot(*vel.T), vel[:, 1], atol=1e-9)


def test_paper_single_circle_starts_at_3_0():
    cfg = load_scenario("paper_single").leader
    pos, heading, vel = leader_state(cfg, 0.0)
    np.testing.assert_allclose(pos, [3.0, 0.0], atol=1e-15)
    assert heading == pytest.approx(math.pi / 2)  # counter-clockwise: moving in +y
    np.testing.assert_allclose(vel, [0.0, cfg.speed], atol=1e-15)
    assert cfg.start_pose() == pytest.approx((3.0, 0.0, math.pi / 2))


@pytest.mark.parametrize("kind", ["circle", "circle_cw", "paper_single"])
def test_circle_constant_speed_and_radius(kind):
    cfg = load_scenario("paper_single").leader if kind == "paper_single" else CONFIGS[kind]
    t = np.linspace(0.0, 100.0, 1001)
    pos, _, vel = leader_state(cfg, t)
    np.testing.assert_allclose(np.hypot(*(pos - cfg.center).T), cfg.radius, rtol=1e-12)
    np.testing.assert_allclose(np.hypot(*vel.T), cfg.speed, rtol=1e-12)
    # velocity tangent to the circle
    np.testing.assert_allclose(np.sum((pos - cfg.center) * vel, axis=-1), 0.0, atol=1e-12)
    # angular direction: counter-clockwise unless clockwise
    cross = (pos[:, 0] - cfg.center[0]) * vel[:, 1] - (pos[:, 1] - cfg.center[1]) * vel[:, 0]
    assert np.all(np.sign(cross) == (-1 if cfg.clockwise else 1))
    # period 2 pi R / speed
    period = 2 * math.pi * cfg.radius / cfg.speed
    p0, _, _ = leader_state(cfg, 1.0)
    p1, _, _ = leader_state(cfg, 1.0 + period)
    np.testing.assert_allclose(p0, p1, atol=1e-12)


def test_circle_start_angle():
    cfg = LeaderConfig(center=(1.0, 1.0), radius=2.0, start_angle_deg=90.0)
    pos, _, _ = leader_state(cfg, 0.0)
    np.testing.assert_allclose(pos, [1.0, 3.0], atol=1e-15)


def test_line():
    cfg = CONFIGS["line"]
    pos, heading, vel = leader_state(cfg, np.array([0.0, 2.0]))
    d = np.array([math.cos(math.radians(135)), math.sin(math.radians(135))])
    np.testing.assert_allclose(pos, [cfg.start, np.add(cfg.start, 2 * 0.7 * d)], atol=1e-15)
    np.testing.assert_allclose(heading, math.radians(135))
    np.testing.assert_allclose(vel, [0.7 * d, 0.7 * d])


def test_stationary_ignores_speed():
    cfg = LeaderConfig(trajectory="stationary", speed=5.0, start=(3.0, 4.0), heading_deg=45.0)
    pos, heading, vel = leader_state(cfg, np.linspace(0, 100, 7))
    np.testing.assert_array_equal(pos, np.tile([3.0, 4.0], (7, 1)))
    np.testing.assert_allclose(heading, math.pi / 4)
    np.testing.assert_array_equal(vel, 0.0)


@pytest.mark.parametrize(("size", "speed"), [(8.0, 0.6), (6.0, 0.9), (2.0, 2.5)])
def test_figure_eight_mean_speed(size, speed):
    cfg = LeaderConfig(trajectory="figure_eight", size=size, speed=speed)
    # whole periods: x = A sin(w t) crosses 0 upwards once per period (perimeter ~ 6 A)
    t = np.linspace(0.0, 20 * size / speed, 200001)
    pos, _, vel = leader_state(cfg, t)
    # mean speed over a whole number of periods = path length / time
    sp = np.hypot(*vel.T)
    x_rel = pos[:, 0] - cfg.start[0]
    crossings = np.flatnonzero((x_rel[:-1] < 0) & (x_rel[1:] >= 0))
    assert len(crossings) >= 2
    a, b = crossings[0], crossings[-1]
    mean = np.trapezoid(sp[a : b + 1], t[a : b + 1]) / (t[b] - t[a])
    assert mean == pytest.approx(speed, rel=1e-5)
    length = np.sum(np.hypot(*np.diff(pos[a : b + 1], axis=0).T))
    assert length / (t[b] - t[a]) == pytest.approx(speed, rel=1e-5)


def test_figure_eight_shape_and_centre():
    cfg = CONFIGS["figure_eight"]
    pos, _, _ = leader_state(cfg, 0.0)
    np.testing.assert_allclose(pos, cfg.start, atol=1e-15)  # starts at its centre
    t = np.linspace(0, 200, 20001)
    pos, _, _ = leader_state(cfg, t)
    hd = math.radians(cfg.heading_deg)
    rel = pos - cfg.start
    along = rel[:, 0] * math.cos(hd) + rel[:, 1] * math.sin(hd)
    across = -rel[:, 0] * math.sin(hd) + rel[:, 1] * math.cos(hd)
    assert along.max() == pytest.approx(cfg.size, rel=1e-4)
    assert across.max() == pytest.approx(cfg.size / 2, rel=1e-4)


def test_waypoints_loop():
    cfg = CONFIGS["waypoints_loop"]
    corners = waypoint_corner_times(cfg)  # 0, 8, 14, 22, 28 s at 0.5 m/s
    np.testing.assert_allclose(corners, [0, 8, 14, 22, 28])
    pos, heading, vel = leader_state(cfg, corners[:-1])
    np.testing.assert_allclose(pos, SQUARE, atol=1e-12)
    np.testing.assert_allclose(heading, [0, math.pi / 2, -math.pi, -math.pi / 2], atol=1e-12)
    # after one lap it starts over
    p1, _, _ = leader_state(cfg, 3.0)
    p2, _, _ = leader_state(cfg, 3.0 + corners[-1])
    np.testing.assert_allclose(p1, p2, atol=1e-12)
    # the closing segment runs back to the first point
    p, _, v = leader_state(cfg, 25.0)
    np.testing.assert_allclose(p, [0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(v, [0.0, -0.5], atol=1e-12)
    t = np.linspace(0, 100, 999)
    np.testing.assert_allclose(np.hypot(*leader_state(cfg, t)[2].T), 0.5)


def test_waypoints_stop_at_the_end_without_loop():
    cfg = CONFIGS["waypoints_open"]
    corners = waypoint_corner_times(cfg)  # 0, 8, 14, 22
    end = corners[-1]
    assert end == pytest.approx(22.0)
    t = np.array([end - 1.0, end, end + 0.5, end + 100.0])
    pos, heading, vel = leader_state(cfg, t)
    np.testing.assert_allclose(pos[0], [0.5, 3.0], atol=1e-12)
    np.testing.assert_allclose(pos[1:], np.tile(SQUARE[-1], (3, 1)), atol=1e-12)
    np.testing.assert_allclose(vel[0], [-0.5, 0.0], atol=1e-12)
    np.testing.assert_array_equal(vel[1:], 0.0)
    # the heading stays that of the last segment
    np.testing.assert_allclose(np.abs(heading), math.pi, atol=1e-12)


@settings(max_examples=60, deadline=None, database=None)
@given(
    kind=st.sampled_from(sorted(CONFIGS)),
    t=st.floats(0.0, 1e4, allow_nan=False),
)
def test_speed_never_exceeds_configured(kind, t):
    cfg = CONFIGS[kind]
    pos, heading, vel = leader_state(cfg, t)
    assert np.all(np.isfinite(pos)) and np.isfinite(heading)
    if cfg.trajectory == "figure_eight":
        # the Lissajous curve's speed varies about its mean
        assert np.hypot(*vel) <= 3 * cfg.speed
    elif cfg.trajectory != "stationary":
        assert np.hypot(*vel) <= cfg.speed * (1 + 1e-12)


@pytest.mark.parametrize("name", ["paper_single", "paper_triangle", "random_triangle", "v5"])
def test_bundled_leaders_move_at_their_speed_at_start(name):
    cfg = load_scenario(name).leader
    _, _, vel = leader_state(cfg, 0.0)
    if cfg.trajectory != "figure_eight":
        assert np.hypot(*vel) == pytest.approx(cfg.speed)
