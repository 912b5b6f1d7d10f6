"""Robot bodies (visform_env.bodies, [bodies], [collision]): gaps and metrics against direct
formulas, the bad inputs named before any step, and the counts in infos and metrics.json."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import visform_env as ve
from visform_env.bodies import (
    first_overlap,
    follower_separation,
    pair_gaps,
    robot_gaps,
    separation_metrics,
)
from visform_env.config import ConfigError
from visform_env.scenario import load_scenario


def test_gaps_against_the_definition():
    rng = np.random.default_rng(3)
    pos, radius = rng.normal(size=(4, 5, 2)), rng.uniform(0.1, 0.3, size=5)
    gaps, full = pair_gaps(pos, radius), robot_gaps(pos, radius)
    for b in range(4):
        for k, (i, j) in enumerate(itertools.combinations(range(5), 2)):
            want = np.linalg.norm(pos[b, i] - pos[b, j]) - radius[i] - radius[j]
            assert gaps[b, k] == pytest.approx(want)
            assert full[b, i, j] == pytest.approx(want) and full[b, j, i] == pytest.approx(want)
        assert np.all(np.isinf(np.diagonal(full[b])))


# 300: the parallel twin (jit.PARALLEL_MIN), slow: its compile or cache load is most of the cost
@pytest.mark.parametrize("batch", [1, 3, pytest.param(300, marks=pytest.mark.slow)])
def test_follower_separation_matches_the_gap_matrix(batch):
    rng = np.random.default_rng(batch)
    poses, radius = rng.uniform(0, 2, size=(batch, 6, 3)), rng.uniform(0.1, 0.4, size=6)
    followers = np.array([1, 2, 4, 5])
    gaps = robot_gaps(poses, radius)[:, followers]
    least, hits = follower_separation(poses, radius, followers)
    assert least.shape == hits.shape == (batch, 4) and hits.dtype == np.int64
    np.testing.assert_array_equal(least, gaps.min(axis=-1))
    np.testing.assert_array_equal(hits, np.count_nonzero(gaps < 0.0, axis=-1))
    assert hits.sum() > 0  # the draw has overlapping bodies, so the count is exercised


def test_separation_metrics_count_pair_steps():
    radius = np.array([0.5, 0.5, 0.5])
    # step 0: 0-1 overlap (gap -0.2); step 1: 0-1 a near miss (gap 0.05); 2 far away
    poses = np.array([[[0, 0, 0], [0.8, 0, 0], [10, 0, 0]],
                      [[0, 0, 0], [1.05, 0, 0], [10, 0, 0]]], float)  # fmt: skip
    m = separation_metrics(poses, radius, margin=0.1)
    assert m == {"collisions": 1, "near_misses": 1, "min_separation": pytest.approx(-0.2)}
    assert first_overlap(poses[0], radius) == (0, 1, pytest.approx(-0.2))
    assert first_overlap(poses[1], radius) is None
    assert first_overlap(poses[1], radius, clearance=0.1) == (0, 1, pytest.approx(0.05))


@pytest.mark.parametrize(("sets", "needle"), [
    ({"bodies.radius": 0.0}, "bodies.radius: expected a radius > 0"),
    ({"bodies.height": -1.0}, "bodies.height: expected a height > 0"),
    ({"bodies.radius": float("nan")}, "bodies.radius"),
    ({"bodies.robots": [["R9", 0.2, 0.4]]}, "bodies.robots.R9: expected a robot's name"),
    ({"bodies.robots": [["R2", -0.2, 0.4]]}, "bodies.robots.R2: expected [name, radius"),
    ({"collision.sensing_range": 0.0}, "collision.sensing_range: expected a range > 0"),
    ({"collision.sensing_range": -3.0}, "collision.sensing_range: expected a range > 0"),
    ({"collision.sensing_range": 0.5}, "collision.sensing_range: expected a range > 0.7"),
    ({"collision.sensing": "camera"}, "collision.sensing: expected 'ground_truth'"),
    ({"collision.lookahead": 0.0}, "collision.lookahead"),
    ({"bodies.radius": 1.5}, "formation: edge e(R2->R1): expected a desired distance >="),
    ({"bodies.robots": [["R3", 3.0, 0.4]]}, "formation: edge e(R3->"),
])  # fmt: skip
def test_bad_bodies_are_named_before_any_step(sets, needle):
    with pytest.raises(ConfigError) as err:
        load_scenario("v5", sets)
    assert needle in str(err.value), str(err.value)


def test_overlapping_start_names_the_robots():
    sets = {"initial": {"poses": {"R2": [1.0, 0.0, -36.0], "R3": [0.8, 0.0, 0.0]}}}
    with pytest.raises(ValueError, match="initial poses of R2 and R3 overlap") as err:
        ve.parallel_env("paper_triangle", **sets)
    assert "set initial.poses.R3" in str(err.value)
    # apart, but with the collision rows on the start must also sit outside their barrier
    sets["initial"]["poses"]["R3"] = [0.4, 0.0, 0.0]
    ve.parallel_env("paper_triangle", **sets)
    inside = "R2 and R3 start inside the collision barrier: their bodies are 0.300 m apart"
    with pytest.raises(ValueError, match=inside):
        ve.parallel_env("paper_triangle", collision={"enabled": True}, **sets)


def test_infos_and_metrics_carry_the_bodies():
    from visform.baselines.registry import resolve_policy
    from visform.baselines.rollout import episode_metrics, rollout

    env = ve.parallel_env("dense10")
    _, infos = env.reset(seed=0)
    info = infos["R5"]
    assert isinstance(info["min_separation"], float) and info["collisions"] == 0
    assert info["occluded"].dtype == bool and info["occluded"].shape == info["visible"].shape
    cfg = load_scenario("dense10", {"episode.max_cycles": 20})
    rec = rollout(cfg, resolve_policy("zero", False, 0)[0], [0])
    m = episode_metrics(rec)
    radius, _ = cfg.bodies.arrays(tuple(cfg.formation_graph.names))
    assert m["min_separation"] == pytest.approx(pair_gaps(rec.poses[1:21, 0], radius).min())
    assert m["occluded_leader_steps"] == int(rec.occluded[1:21, 0].sum())
    assert {"collisions", "near_misses"} <= m.keys()
