"""The two explanations REPRODUCTION.md gives, pinned: Fig. 4a's h < 0 interval comes from the
nominal controller, not from dead reckoning (the same interval with true positions), and h is
reported as the floor for a leader behind the camera; with a miscalibrated focal length the
single-leader error is the predicted steady state, and R3's two-leader steady states are what
keeps it from settling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from visform.baselines.analysis import (
    TrueNominal,
    blind_barrier,
    calibrated_steady_state,
    edge_rel,
    fig4a_analysis,
    follower_steady_states,
    triangle_r3_steady_states,
)
from visform.baselines.registry import resolve_policy
from visform.baselines.rollout import rollout
from visform.safety.barrier import BARRIER_FLOOR, describe_barrier, true_barrier
from visform_env.camera import backproject, project
from visform_env.scenario import load_scenario


@pytest.fixture(scope="module")
def fig4a_runs():
    cfg = load_scenario("paper_single", {"episode.duration": 7.0})
    nominal, _, _ = resolve_policy("nominal")
    return {
        "single_nominal": rollout(cfg, nominal, [0]),
        "single_nominal_truth": rollout(cfg, TrueNominal, [0]),
    }


def test_fig4a_interval_is_the_same_with_true_positions(fig4a_runs):
    a = fig4a_analysis(fig4a_runs)
    cam, tru = a["camera"]["h_negative"], a["truth"]["h_negative"]
    # starts at the same step, ends within two steps: not the estimator's doing
    assert cam[0][0] == tru[0][0] == pytest.approx(0.20)
    assert abs(cam[-1][1] - tru[-1][1]) <= 0.1 + 1e-9
    assert tru == [(pytest.approx(0.20), pytest.approx(5.60))]
    # the cause: R2 starts closer than d, so eq. (14) backs off and turns its camera away from
    # a leader on its left, both inputs at their limits
    assert a["initial_distance"] < a["desired_distance"]
    assert a["initial_bearing_deg"] > 0
    cfg = fig4a_runs["single_nominal"].config
    assert a["initial_input"] == pytest.approx([cfg.robot.v_min, -cfg.robot.omega_max])
    # R1 spends most of the interval behind the camera, in both runs
    for run in ("camera", "truth"):
        behind = a[run]["behind_camera"]
        assert len(behind) == 1 and behind[0][0] == pytest.approx(0.5)
        assert behind[0][1] - behind[0][0] > 3.5


def test_h_behind_the_camera_is_the_floor_where_blind_eq12_is_positive(fig4a_runs):
    a = fig4a_analysis(fig4a_runs)
    for run in ("camera", "truth"):
        assert a[run]["reported_h_behind"] == [BARRIER_FLOOR]
        assert a[run]["blind_h_behind_max"] > 0.99
    rec = fig4a_runs["single_nominal"]
    rel = edge_rel(rec, 0, 0)
    behind = rel[:, 0] <= 0
    n = int(rec.length[0])
    assert np.all(rec.barrier[: n + 1, 0, 0, 0][behind] == BARRIER_FLOOR)
    # a leader straight behind: true_barrier reports the floor, eq. (12) on a blind eq. (6)
    # would call it centred in the image
    cfg = rec.config
    r = np.array([[-2.5, 0.1]])
    assert true_barrier(r, cfg.camera.intrinsics(), cfg.barrier.k)[0] == BARRIER_FLOOR
    assert blind_barrier(r, cfg)[0] > 0.99


def test_describe_barrier_names_the_floor():
    text = describe_barrier(BARRIER_FLOOR)
    assert text.startswith("-100 ") and "floor" in text and "behind the camera" in text
    assert describe_barrier(0.06106) == "0.06106"
    assert describe_barrier(-2.664, 3) == "-2.66"


@pytest.mark.parametrize("s", [0.8, 1.2])
def test_miscalibrated_backprojection_scales_depth_not_lateral_offset(s):
    cfg = load_scenario("paper_single")
    rel = np.array([[2.0, 0.7], [3.0, -1.1], [1.2, 0.0]])
    pixel, ok = project(rel, cfg.camera.intrinsics())
    est, ok2 = backproject(pixel, cfg.camera.intrinsics(s))
    assert ok.all() and ok2.all()
    np.testing.assert_allclose(est[:, 0], s * rel[:, 0], rtol=1e-12)
    np.testing.assert_allclose(est[:, 1], rel[:, 1], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("s", [0.9, 1.0, 1.2])
def test_calibration_prediction_matches_a_run(s):
    # 30 s: 20 s settle the distance, the bearing takes longer (as in ``reproduce``)
    cfg = load_scenario("paper_single", {"noise.focal_scale": s, "episode.duration": 30.0})
    d = cfg.formation.edges[0][2]
    cbf, _, _ = resolve_policy("cbf")
    rec = rollout(cfg, cbf, [0], shield=True)
    n = int(rec.length[0])
    measured = rec.formation_error[n, 0, 0, 0]
    x, y = calibrated_steady_state(cfg.controller.gain, d, cfg.leader.speed, cfg.leader.radius, s)
    predicted = math.hypot(x, y) - d
    assert measured == pytest.approx(predicted, abs=0.01)
    # the final relative position itself, not only its length
    np.testing.assert_allclose(edge_rel(rec, 0, 0)[-1], (x, y), atol=0.02)
    if s != 1.0:  # a position scaled by s as a whole would predict d / s - d: it does not
        assert abs(measured - (d / s - d)) > 0.03


@pytest.mark.parametrize("s", [0.8, 1.0, 1.2])
def test_general_steady_state_agrees_with_the_closed_form_for_one_leader(s):
    gain, d, speed, radius = 0.5, 2.8, 0.9, 3.0
    x, y = calibrated_steady_state(gain, d, speed, radius, s)
    states = follower_steady_states(gain, s, speed / radius, [(np.array([radius, 0.0]), d)])
    match = [st for st in states if abs(st["distances"][0] - math.hypot(x, y)) < 1e-6]
    assert match and abs(match[0]["bearings"][0] - math.atan2(y, x)) < 1e-6
    assert match[0]["max_real_eig"] < 0  # the single follower settles there, as measured


@pytest.mark.slow
def test_r3_settles_only_where_a_stable_steady_state_is_in_view():
    cfg = load_scenario("paper_triangle")
    half_fov = math.radians(cfg.camera.fov_deg)

    def in_view(s):
        return [
            st
            for st in triangle_r3_steady_states(cfg, s)
            if max(abs(b) for b in st["bearings"]) < half_fov
        ]

    stable = [st for st in in_view(1.0) if st["max_real_eig"] < 0]
    assert len(stable) == 1
    # ... and it is where the calibrated triangle run ends (R3->R1 0.031 m, R3->R2 0.008 m)
    cbf, _, _ = resolve_policy("cbf")
    rec = rollout(cfg, cbf, [0], shield=True)
    n = int(rec.length[0])
    err = rec.formation_error[n, 0, 1]
    np.testing.assert_allclose(np.array(stable[0]["distances"]) - (3.6, 2.1), err, atol=0.01)
    assert in_view(0.8) == []
    for s in (0.9, 1.1, 1.2):
        assert in_view(s) and all(st["max_real_eig"] > 0 for st in in_view(s)), s
