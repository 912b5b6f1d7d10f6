"""What a follower can know (visform.safety.estimation): decoding its observation, and tracking its
leaders' relative positions and velocities from successive frames and its own odometry."""

from __future__ import annotations

import numpy as np
import pytest

from visform.safety.estimation import (
    FollowerModel,
    LeaderTracker,
    Measurement,
    bound_speed_point,
    decode_observation,
)
from visform_env.camera import backproject
from visform_env.core import OBS_DIM, SLOT_FEATURES, FormationCore
from visform_env.scenario import load_scenario

#: a leader on a straight line at constant velocity, followed by R2 from behind
LINE = {
    "leader": {"trajectory": "line", "speed": 0.8, "start": [3.0, 0.0], "heading_deg": 0.0},
    "initial": {"poses": {"R2": [1.0, 0.0, 0.0]}},
}
#: R2 at the centre of the leader's circle, turning with it: R1 stays dead ahead at 3 m
CENTRE = {"initial": {"poses": {"R2": [0.0, 0.0, 0.0]}}}


def wiggle(k: int) -> np.ndarray:
    """Normalised actions for R2 that move it about but keep the line leader in view."""
    return np.array([[(0.8 + 0.2 * np.sin(0.1 * k)) / 1.5, 0.15 * np.sin(0.07 * k)]])


def turn_with_circle(k: int) -> np.ndarray:
    return np.array([[0.0, 0.15]])  # omega = 0.3 rad/s = 0.9 m/s / 3 m


def exact_measurement(core: FormationCore, state) -> Measurement:
    """The measurement in float64 straight from the state (observations are float32)."""
    pixel, seen = core.measurement(state)
    return Measurement(
        pixel=pixel.copy(),
        seen=seen.copy(),
        desired=np.broadcast_to(core.slot_distance, seen.shape).copy(),
        slot_mask=np.broadcast_to(core.slot_mask, seen.shape).copy(),
        u_last=state.u_last.copy(),
    )


def run_tracker(cfg, steps, actions, *, from_obs=False, seed=0, method=None, max_speed=np.inf):
    """Step one copy, feed its frames to a tracker; per step: (track, truth rel, truth vel,
    raw back-projected measurement, visible)."""
    if method is not None:
        cfg = load_scenario(cfg, {"estimator.method": method})
    core = FormationCore(cfg)
    state = core.new_state(1)
    rngs = [np.random.default_rng(seed)]
    core.reset(state, rngs)
    model = FollowerModel.from_config(cfg)
    tracker = LeaderTracker.from_config(cfg, (1, core.n_followers), max_speed=max_speed)
    out = []
    for k in range(steps):
        if from_obs:
            meas = decode_observation(core.observe(state), model)
        else:
            meas = exact_measurement(core, state)
        track = tracker.update(meas)
        rel, vel = core.ground_truth(state)
        raw, _ = backproject(meas.pixel, model.intr)
        out.append((track, rel, vel, raw, state.visible.copy()))
        core.step(state, actions(k)[None], rngs)
    return out


# --------------------------------------------------------------------------- decoding


@pytest.mark.parametrize("scenario", ["paper_single", "paper_triangle"])
def test_decode_observation_inverts_observe(scenario):
    cfg = load_scenario(scenario)
    core = FormationCore(cfg)
    model = FollowerModel.from_config(cfg)
    state = core.new_state(2)
    rngs = [np.random.default_rng(0), np.random.default_rng(1)]
    core.reset(state, rngs)
    rng = np.random.default_rng(2)
    for _ in range(5):
        core.step(state, rng.uniform(-1, 1, (2, core.n_followers, 2)), rngs)
    obs = core.observe(state)
    assert obs.shape == (2, core.n_followers, OBS_DIM) and obs.dtype == np.float32
    meas = decode_observation(obs, model)
    pixel, seen = core.measurement(state)
    np.testing.assert_allclose(meas.pixel, pixel, rtol=1e-6, atol=1e-4)
    np.testing.assert_array_equal(meas.seen, seen)
    np.testing.assert_allclose(
        meas.desired, np.broadcast_to(core.slot_distance, seen.shape), rtol=1e-6
    )
    np.testing.assert_array_equal(meas.slot_mask, np.broadcast_to(core.slot_mask, seen.shape))
    np.testing.assert_allclose(meas.u_last, state.u_last, rtol=1e-6, atol=1e-6)
    # and back-projecting recovers the true relative position of every seen leader
    rel, ok = backproject(meas.pixel, model.intr)
    good = seen & ok
    assert good.any()
    np.testing.assert_allclose(rel[good], state.rel_body[good], rtol=1e-5, atol=1e-5)


def test_decode_observation_shapes_and_batch_dims():
    model = FollowerModel.from_config(load_scenario("paper_single"))
    obs = np.zeros((4, 3, 1, OBS_DIM), dtype=np.float32)
    meas = decode_observation(obs, model)
    assert meas.pixel.shape == (4, 3, 1, 2, 2)
    assert meas.seen.shape == meas.desired.shape == meas.slot_mask.shape == (4, 3, 1, 2)
    assert meas.u_last.shape == (4, 3, 1, 2)
    assert not meas.slot_mask.any() and not meas.seen.any()


# --------------------------------------------------------------------------- velocity


def test_difference_recovers_constant_leader_velocity_exactly():
    cfg = load_scenario("paper_single", **LINE)
    out = run_tracker(cfg, 150, wiggle)
    checked = 0
    for k, (track, rel, vel, _, vis) in enumerate(out):
        assert vis[0, 0, 0], "the test set-up must keep R1 in view"
        assert track.tracked[0, 0, 0] and not track.tracked[0, 0, 1]
        np.testing.assert_allclose(track.rel_body[0, 0, 0], rel[0, 0, 0], atol=1e-9)
        if k == 0:
            assert not track.vel_valid[0, 0, 0]  # one frame gives no velocity
            continue
        assert track.vel_valid[0, 0, 0]
        np.testing.assert_allclose(track.vel_body[0, 0, 0], vel[0, 0, 0], atol=1e-9)
        checked += 1
    assert checked == 149
    # the follower's own motion is removed: the leader's world velocity in F_i has norm 0.8
    assert np.linalg.norm(out[-1][0].vel_body[0, 0, 0]) == pytest.approx(0.8, abs=1e-9)


def test_difference_from_float32_observations_is_close():
    cfg = load_scenario("paper_single", **LINE)
    out = run_tracker(cfg, 60, wiggle, from_obs=True)
    err = [np.abs(t.vel_body - v)[0, 0, 0].max() for t, _, v, _, _ in out[1:]]
    assert max(err) < 1e-3


def test_difference_on_the_circle_is_the_chord_velocity():
    """On the circle the two-frame difference is the mean velocity over the step, which differs
    from the current one by at most |v| * (angular rate) * dt / 2."""
    cfg = load_scenario("paper_single", **CENTRE)
    out = run_tracker(cfg, 120, turn_with_circle)
    bound = 0.9 * 0.3 * cfg.episode.dt / 2
    for track, _, vel, _, vis in out[1:]:
        assert vis[0, 0, 0] and track.vel_valid[0, 0, 0]
        err = np.linalg.norm(track.vel_body[0, 0, 0] - vel[0, 0, 0])
        assert err <= bound * 1.01 + 1e-9


@pytest.mark.parametrize("setup, actions", [(LINE, wiggle), (CENTRE, turn_with_circle)])
def test_after_a_gap_the_velocity_is_the_mean_over_it(setup, actions):
    """A detection after ``g - 1`` missed frames refreshes the velocity with the mean over the
    gap (``gap_velocity_point``): exact for the line leader, within ``a g dt / 2`` of the
    current velocity on the circle (``a``: its centripetal acceleration), what the
    tightening's ``W = (g - 1) / 2`` assumes; a track of one detection gets its first velocity
    from the gap too."""
    cfg = load_scenario("paper_single", **setup)
    core = FormationCore(cfg)
    state = core.new_state(1)
    rngs = [np.random.default_rng(0)]
    core.reset(state, rngs)
    tracker = LeaderTracker.from_config(cfg, (1, 1))
    dt, accel = cfg.episode.dt, 0.9 * 0.3
    # seen on frame 0 only, then gaps of 1, 2 and 4 missed frames between detections
    seen_at = {0, 3, 4, 5, 8, 9, 14, 15}
    last, checked = None, 0
    for k in range(16):
        meas = exact_measurement(core, state)
        meas.seen[...] &= k in seen_at
        track = tracker.update(meas)
        rel, vel = core.ground_truth(state)
        if k in seen_at and last is not None:
            g = k - last
            err = np.linalg.norm(track.vel_body[0, 0, 0] - vel[0, 0, 0])
            assert track.vel_valid[0, 0, 0]
            if setup is LINE:
                assert err < 1e-9
            else:
                assert err <= accel * g * dt / 2 * 1.01 + 1e-9
            checked += g > 1
        if k in seen_at:
            last = k
        core.step(state, actions(k)[None], rngs)
    assert checked == 3


def test_kalman_converges_to_the_truth():
    cfg = load_scenario("paper_single", **LINE)
    out = run_tracker(cfg, 150, wiggle, method="kalman")
    err = np.array([np.abs(t.vel_body - v)[0, 0, 0].max() for t, _, v, _, _ in out])
    assert err[0] >= 0.5  # starts from a zero-velocity prior
    assert err[100:].max() < 1e-6
    assert all(t.vel_valid[0, 0, 0] for t, *_ in out[1:])


def test_kalman_beats_the_difference_under_pixel_noise():
    cfg = load_scenario("paper_single", noise={"pixel_std": 0.5}, **LINE)
    errs = {}
    for method in ("difference", "kalman"):
        out = run_tracker(cfg, 200, wiggle, method=method, seed=4)
        errs[method] = np.mean(
            [np.linalg.norm((t.vel_body - v)[0, 0, 0]) for t, _, v, _, _ in out[100:]]
        )
    assert errs["kalman"] < 0.2
    assert errs["kalman"] < 0.5 * errs["difference"]


def test_bound_speed_point_never_moves_the_estimate_away_from_a_velocity_within_the_bound():
    """The projection onto the speed disc (issue 23): never farther from any velocity the
    contract allows, within the bound, untouched inside it; the covariance's velocity block
    scaled to a trace of at most (2 vmax)^2 by a congruence (positive semi-definite still)."""
    rng = np.random.default_rng(23)
    for _ in range(2000):
        vmax = float(rng.uniform(0.1, 3.0))
        raw = rng.uniform(-60.0, 60.0, 2) * (rng.random() < 0.8) + rng.uniform(-1, 1, 2)
        true = rng.uniform(-1, 1, 2)
        true *= vmax * rng.random() / max(np.linalg.norm(true), 1e-12)
        L = rng.normal(size=(4, 4)) * np.array([0.1, 0.1, 40.0, 40.0])[:, None]
        P = L @ L.T
        P0 = P.copy()
        w = np.array(bound_speed_point(raw[0], raw[1], vmax, P))
        assert np.linalg.norm(w) <= vmax * (1 + 1e-12)
        assert np.linalg.norm(w - true) <= np.linalg.norm(raw - true) + 1e-12
        if np.linalg.norm(raw) <= vmax:
            assert np.array_equal(w, raw)
        assert np.array_equal(P[:2, :2], P0[:2, :2])
        tr0 = P0[2, 2] + P0[3, 3]
        c = min(1.0, 2 * vmax / np.sqrt(tr0))
        D = np.diag([1.0, 1.0, c, c])
        np.testing.assert_allclose(P, D @ P0 @ D, rtol=1e-12, atol=1e-12)
        assert P[2, 2] + P[3, 3] <= 4 * vmax**2 * (1 + 1e-9)


@pytest.mark.parametrize("vmax", [0.5, 1.5, 3.0])
def test_bound_speed_point_caps_the_velocity_trace_at_four_vmax_squared(vmax):
    # just above (2 vmax)^2 the velocity block is scaled to it exactly; just below, untouched
    # (the random cases above draw traces far beyond it)
    for ratio in (4.5, 4.01, 3.99, 1.0):
        P = np.diag([0.01, 0.02, 0.6, 0.4]) * ratio * vmax**2
        P[2, 3] = P[3, 2] = 0.1 * ratio * vmax**2
        P0 = P.copy()
        bound_speed_point(0.0, 0.0, vmax, P)
        if ratio > 4.0:
            assert P[2, 2] + P[3, 3] == pytest.approx(4.0 * vmax**2, rel=1e-12)
            c = 2.0 * vmax / np.sqrt(P0[2, 2] + P0[3, 3])
            assert P[2, 3] == pytest.approx(c * c * P0[2, 3], rel=1e-12)
        else:
            assert np.array_equal(P, P0)


def test_tracker_keeps_its_velocity_within_max_speed_at_range_under_noise():
    """A leader 6 m ahead, its feature a few pixels below the horizon: a pixel of noise moves
    the depth by tens of percent and the two-frame difference reports tens of m/s (what made
    the shield lose or relax on wedge10); with the contract's bound none exceeds it."""
    far = {**LINE, "initial": {"poses": {"R2": [-3.0, 0.0, 0.0]}}}
    cfg = load_scenario("paper_single", noise={"pixel_std": 1.0}, **far)
    speeds = {}
    for vmax in (np.inf, 1.5):
        out = run_tracker(cfg, 120, wiggle, seed=3, max_speed=vmax)
        speeds[vmax] = max(np.linalg.norm(t.vel_body[0, 0, 0]) for t, *_ in out
                           if t.vel_valid[0, 0, 0])  # fmt: skip
    assert speeds[np.inf] > 5.0  # the unbounded difference: not a vacuous test
    assert speeds[1.5] <= 1.5 * (1 + 1e-12)


# --------------------------------------------------------------------------- coasting


def synthetic_frames(cfg, steps: int, seen_pattern):
    """Frames of a leader at constant world velocity seen by a follower driving a fixed input;
    ``seen_pattern[k]`` says whether frame k detected it. Returns measurements and truths."""
    core = FormationCore(cfg)
    state = core.new_state(1)
    rngs = [np.random.default_rng(0)]
    core.reset(state, rngs)
    frames = []
    for k in range(steps):
        meas = exact_measurement(core, state)
        if not seen_pattern[k]:
            meas = Measurement(
                pixel=np.zeros_like(meas.pixel),
                seen=np.zeros_like(meas.seen),
                desired=meas.desired,
                slot_mask=meas.slot_mask,
                u_last=meas.u_last,
            )
        frames.append((meas, state.rel_body.copy()))
        core.step(state, wiggle(k)[None], rngs)
    return frames


@pytest.mark.parametrize("coast", [0, 3, 5])
def test_missed_detection_coasts_then_drops(coast):
    cfg = load_scenario("paper_single", estimator={"coast_frames": coast}, **LINE)
    gap = coast + 3
    pattern = [True] * 10 + [False] * gap + [True] * 3
    frames = synthetic_frames(cfg, len(pattern), pattern)
    tracker = LeaderTracker.from_config(cfg, (1, 1))
    for k, (meas, rel) in enumerate(frames):
        track = tracker.update(meas)
        misses = k - 9 if 10 <= k < 10 + gap else 0
        if misses == 0:
            assert track.tracked[0, 0, 0] and track.measured[0, 0, 0]
        elif misses <= coast:
            # still tracked by dead reckoning: exact for a constant-velocity leader
            assert track.tracked[0, 0, 0] and not track.measured[0, 0, 0]
            assert track.vel_valid[0, 0, 0]
            np.testing.assert_allclose(track.rel_body[0, 0, 0], rel[0, 0, 0], atol=1e-9)
        else:
            assert not track.tracked[0, 0, 0], f"frame {k}: {misses} misses > {coast}"
            assert not track.vel_valid[0, 0, 0]
    # seen again after the drop: a new track, whose velocity needs a second frame
    tracker = LeaderTracker.from_config(cfg, (1, 1))
    states = [tracker.update(m) for m, _ in frames]
    assert states[10 + gap].tracked[0, 0, 0] and not states[10 + gap].vel_valid[0, 0, 0]
    assert states[11 + gap].vel_valid[0, 0, 0]


def test_coast_frames_none_never_drops():
    cfg = load_scenario("paper_single", **LINE)
    pattern = [True] * 5 + [False] * 40
    frames = synthetic_frames(cfg, len(pattern), pattern)
    tracker = LeaderTracker.from_config(cfg, (1, 1), coast_frames=None)
    for meas, _ in frames:
        track = tracker.update(meas)
        assert track.tracked[0, 0, 0]
    np.testing.assert_allclose(track.rel_body[0, 0, 0], frames[-1][1][0, 0, 0], atol=1e-8)


# --------------------------------------------------------------------------- latency


@pytest.mark.parametrize("delay", [1, 2])
def test_delay_compensation_predicts_the_present(delay):
    cfg = load_scenario("paper_single", noise={"delay_frames": delay}, **LINE)
    out = run_tracker(cfg, 80, wiggle)
    comp, raw = [], []
    for track, rel, _, meas_rel, _ in out[delay + 2 :]:
        comp.append(np.linalg.norm(track.rel_body[0, 0, 0] - rel[0, 0, 0]))
        raw.append(np.linalg.norm(meas_rel[0, 0, 0] - rel[0, 0, 0]))
    comp, raw = np.array(comp), np.array(raw)
    assert raw.min() > 1e-3  # the camera really lags
    assert comp.max() < 1e-9  # exact for a constant-velocity leader
    assert comp.max() < 1e-3 * raw.min()


def test_delay_compensation_on_the_circle_is_much_better_than_raw():
    cfg = load_scenario("paper_single", noise={"delay_frames": 2}, **CENTRE)
    out = run_tracker(cfg, 80, lambda k: np.array([[0.2 * np.sin(0.2 * k), 0.15]]))
    comp = [np.linalg.norm(t.rel_body[0, 0, 0] - r[0, 0, 0]) for t, r, _, _, _ in out[4:]]
    raw = [np.linalg.norm(m[0, 0, 0] - r[0, 0, 0]) for _, r, _, m, _ in out[4:]]
    # what is left is the leader's curvature over the two frames (constant-velocity model)
    assert max(comp) < 5e-3
    assert np.mean(comp) < 0.25 * np.mean(raw)


# --------------------------------------------------------------------------- reset, masks


def test_reset_mask_forgets_only_masked_tracks():
    cfg = load_scenario("paper_single", **LINE)
    frames = synthetic_frames(cfg, 6, [True] * 6)
    tracker = LeaderTracker.from_config(cfg, (3, 1))

    def batched(meas: Measurement, seen: bool = True) -> Measurement:
        def rep(x):
            return np.repeat(x, 3, axis=0)

        s = rep(meas.seen) & seen
        return Measurement(
            pixel=np.where(s[..., None], rep(meas.pixel), 0.0),
            seen=s,
            desired=rep(meas.desired),
            slot_mask=rep(meas.slot_mask),
            u_last=rep(meas.u_last),
        )

    for meas, _ in frames[:5]:
        track = tracker.update(batched(meas))
    assert track.tracked[:, 0, 0].all() and track.vel_valid[:, 0, 0].all()
    tracker.reset(np.array([False, True, False]))
    # a frame that misses everyone: the kept tracks coast, the forgotten one has nothing
    track = tracker.update(batched(frames[5][0], seen=False))
    np.testing.assert_array_equal(track.tracked[:, 0, 0], [True, False, True])
    np.testing.assert_array_equal(track.vel_valid[:, 0, 0], [True, False, True])
    np.testing.assert_array_equal(track.rel_body[1], 0.0)
    np.testing.assert_allclose(track.rel_body[0], track.rel_body[2])
    # reset() without a mask forgets everything
    tracker.reset()
    track = tracker.update(batched(frames[5][0], seen=False))
    assert not track.tracked.any()


def test_reset_mask_over_followers():
    """A (B, F) tracker also takes a full (B, F) mask."""
    cfg = load_scenario("paper_triangle")
    core = FormationCore(cfg)
    state = core.new_state(2)
    rngs = [np.random.default_rng(0), np.random.default_rng(1)]
    core.reset(state, rngs)
    model = FollowerModel.from_config(cfg)
    tracker = LeaderTracker.from_config(cfg, (2, 2))
    for _ in range(3):
        tracker.update(decode_observation(core.observe(state), model))
        core.step(state, np.zeros((2, 2, 2)), rngs)
    mask = np.array([[True, False], [False, False]])
    tracker.reset(mask)
    obs = core.observe(state).copy()
    obs[..., 2 : 2 * SLOT_FEATURES : SLOT_FEATURES] = 0.0  # nobody sees anything
    track = tracker.update(decode_observation(obs, model))
    expect = ~mask[..., None] & core.slot_mask  # R2 has one leader, R3 two
    np.testing.assert_array_equal(track.tracked, expect)


def test_empty_slots_are_never_tracked():
    """paper_single's R2 has one leader; its second slot stays untracked even if an observation
    claims a detection there (desired distance 0 marks the slot empty)."""
    cfg = load_scenario("paper_single")
    core = FormationCore(cfg)
    model = FollowerModel.from_config(cfg)
    state = core.new_state(1)
    core.reset(state, [np.random.default_rng(0)])
    tracker = LeaderTracker.from_config(cfg, (1, 1), coast_frames=None)
    for _ in range(10):
        obs = core.observe(state).copy()
        second = obs[..., SLOT_FEATURES : 2 * SLOT_FEATURES]
        second[..., :3] = [0.1, -0.5, 1.0]  # a plausible detection, but d = 0
        track = tracker.update(decode_observation(obs, model))
        assert track.tracked[0, 0, 0]
        assert not track.tracked[0, 0, 1] and not track.vel_valid[0, 0, 1]
        np.testing.assert_array_equal(track.rel_body[0, 0, 1], 0.0)
        np.testing.assert_array_equal(track.vel_body[0, 0, 1], 0.0)
        core.step(state, np.zeros((1, 1, 2)), [np.random.default_rng(0)])


def test_tracker_rejects_bad_options():
    model = FollowerModel.from_config(load_scenario("paper_single"))
    with pytest.raises(ValueError, match="method"):
        LeaderTracker(model, (1, 1), method="magic")
    with pytest.raises(ValueError, match="smoothing"):
        LeaderTracker(model, (1, 1), smoothing=1.0)


def test_action_input_roundtrip():
    model = FollowerModel.from_config(load_scenario("paper_single"))
    a = np.array([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [0.3, -0.7]])
    u = model.action_to_input(a)
    np.testing.assert_allclose(u[0], model.lower)
    np.testing.assert_allclose(u[1], model.upper)
    np.testing.assert_allclose(model.input_to_action(u), a, atol=1e-12)
    # actions beyond [-1, 1] are clipped to the limits
    np.testing.assert_allclose(
        model.action_to_input(np.array([5.0, -5.0])), [model.upper[0], model.lower[1]]
    )


@pytest.mark.parametrize("method", ["difference", "kalman"])
@pytest.mark.parametrize("bad", [np.inf, np.nan])
def test_one_corrupted_frame_does_not_poison_the_track(method, bad):
    cfg = load_scenario("paper_single", estimator={"method": method}, **LINE)
    core = FormationCore(cfg)
    state = core.new_state(1)
    rngs = [np.random.default_rng(0)]
    core.reset(state, rngs)
    model = FollowerModel.from_config(cfg)
    tracker = LeaderTracker.from_config(cfg, (1, 1))
    for k in range(12):
        obs = core.observe(state).copy()
        if k == 3:
            obs[0, 0, 0] = bad  # one corrupted m/a
        with np.errstate(all="ignore"):
            track = tracker.update(decode_observation(obs, model))
        core.step(state, wiggle(k)[None], rngs)
    assert track.tracked[0, 0, 0]
    assert np.all(np.isfinite(track.rel_body)) and np.all(np.isfinite(track.vel_body))
    assert track.vel_valid[0, 0, 0]
