"""Occlusion (visform_env.occlusion): the exact segment-cylinder test against dense sampling of
the line of sight, and the env: an occluded leader reads as a missed detection."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import visform_env as ve
from visform_env.occlusion import occluded, occluded_point

SETTINGS = settings(max_examples=200, deadline=None, database=None)
c = st.floats(-3.0, 3.0)
z = st.floats(0.0, 1.5)


def _sampled(cx, cy, cz, fx, fy, fz, qx, qy, r, hgt, n=20001):
    s = np.linspace(0.0, 1.0, n)
    px, py, pz = cx + s * (fx - cx), cy + s * (fy - cy), cz + s * (fz - cz)
    return bool(np.any((np.hypot(px - qx, py - qy) < r) & (pz < hgt)))


@SETTINGS
@given(c, c, z, c, c, z, c, c, st.floats(0.05, 1.0), z)
def test_exact_test_matches_sampling(cx, cy, cz, fx, fy, fz, qx, qy, r, hgt):
    exact = occluded_point(cx, cy, cz, fx, fy, fz, qx, qy, r, hgt)
    dense = _sampled(cx, cy, cz, fx, fy, fz, qx, qy, r, hgt)
    if exact != dense:  # only where sampling cannot resolve a grazing contact
        near = [_sampled(cx, cy, cz, fx, fy, fz, qx, qy, r * f, hgt * g) for f, g in
                ((0.999, 0.999), (1.001, 1.001))]  # fmt: skip
        assert near[0] != near[1]


def test_planar_limit_and_height():
    # a body on the line between camera and feature blocks it when tall, not when short
    assert occluded_point(0, 0, 0.2, 2, 0, 0.7, 1.0, 0.0, 0.2, 10.0)
    assert occluded_point(0, 0, 0.2, 2, 0, 0.7, 0.3, 0.0, 0.1, 0.4)  # near the camera: low ray
    assert not occluded_point(0, 0, 0.2, 2, 0, 0.7, 1.5, 0.0, 0.1, 0.4)  # far: ray above it
    assert not occluded_point(0, 0, 0.2, 2, 0, 0.7, 1.0, 0.5, 0.2, 10.0)  # beside the line
    assert not occluded_point(0, 0, 0.2, 2, 0, 0.7, 3.0, 0.0, 0.2, 10.0)  # behind the leader


@pytest.mark.slow
def test_array_form_and_env():
    """Three robots in a row: the middle one hides the leader from the last; the env reports it
    in info["occluded"] and as a missed detection (seen flag 0), but not as out of view."""
    # the ray rises from 0.2 m to 0.7 m: a 0.4 m body blocks it in its nearer 40% only
    poses = np.array([[[0.0, 0.0, 0.0], [-1.4, 0.0, 0.0], [-2.0, 0.0, 0.0]]])
    occ = occluded(poses, np.array([1, 2]), np.array([[0, 0], [0, 1]]),
                   np.array([[True, False], [True, True]]), np.full(3, 0.15), np.full(3, 0.4),
                   0.2, 0.5)  # fmt: skip
    assert occ.tolist() == [[[False, False], [True, False]]]
    env = ve.parallel_env(
        "paper_triangle",
        **{"camera": {"occlusion": True},
           "initial": {"poses": {"R2": [1.5, 0.0, 0.0], "R3": [0.9, 0.0, 0.0]}}},
    )  # fmt: skip
    obs, infos = env.reset(seed=0)
    assert infos["R3"]["occluded"].tolist() == [True, False]  # R2 stands between R3 and R1
    assert infos["R3"]["visible"].tolist() == [True, True]
    assert obs["R3"][2] == 0.0 and obs["R3"][6] == 1.0


def test_shield_treats_an_occluded_leader_as_a_missed_detection():
    """Behind the shield an occluded leader gives no detection: never seen, it is out of view
    at reset and lost after a step (the contract's answer to missed frames), while the
    unoccluded leader keeps its row."""
    from visform.safety.qp import QPStatus
    from visform.safety.shield import SafetyShield

    env = SafetyShield(ve.parallel_env(
        "paper_triangle",
        **{"camera": {"occlusion": True},
           "initial": {"poses": {"R2": [1.5, 0.0, 0.0], "R3": [0.9, 0.0, 0.0]}}},
    ))  # fmt: skip
    _, infos = env.reset(seed=0)
    assert infos["R3"]["leaders_out_of_view"].tolist() == [True, False]
    zero = np.zeros(2, np.float32)
    _, _, _, _, infos = env.step({"R2": zero, "R3": zero})
    assert infos["R3"]["occluded"][0]
    assert infos["R3"]["leaders_lost"] == 1 and infos["R3"]["qp_status"] in (
        QPStatus.LOST, QPStatus.RELAXED)  # RELAXED: its row for R2, 0.6 m ahead, was softened
    assert infos["R3"]["shield_rows"].tolist() == [False, True]
