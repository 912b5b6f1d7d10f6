"""``get_state()`` / ``set_state()``: branching from a saved state reproduces the same future;
``copy.deepcopy`` copies the simulation."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

import visform_env
from visform.safety.shield import SafetyShield

NOISY = {"pixel_std": 1.0, "dropout": 0.2, "delay_frames": 2}


def future(env, steps: int, seed: int = 7) -> list:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        if not env.agents:
            break
        obs, rew, term, trunc, infos = env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
        out.append((obs, rew, term, trunc, {a: i["pose"] for a, i in infos.items()}))
    return out


def assert_same_future(x: list, y: list) -> None:
    assert len(x) == len(y)
    for step_x, step_y in zip(x, y, strict=True):
        for part_x, part_y in zip(step_x, step_y, strict=True):
            assert part_x.keys() == part_y.keys()
            for a in part_x:
                np.testing.assert_array_equal(part_x[a], part_y[a])


def make(shield: bool, scenario: str = "random_triangle"):
    env = visform_env.parallel_env(scenario, noise=NOISY, max_cycles=120)
    return SafetyShield(env) if shield else env


@pytest.mark.parametrize("shield", [False, True])
def test_branching_from_a_snapshot_reproduces_the_future(shield):
    env = make(shield)
    env.reset(seed=5)
    future(env, 30, seed=1)
    snap = env.get_state()
    first = future(env, 60)
    env.set_state(snap)
    again = future(env, 60)
    assert_same_future(first, again)
    # the snapshot is copied in, not aliased: a third branch from it is the same again
    env.set_state(snap)
    assert_same_future(first, future(env, 60))
    # ... and a different action sequence gives a different future (the noise is live)
    env.set_state(snap)
    other = future(env, 60, seed=8)
    assert not np.array_equal(other[-1][4]["R3"], first[-1][4]["R3"])


@pytest.mark.parametrize("shield", [False, True])
def test_a_snapshot_restores_into_another_env_and_survives_pickle(shield):
    env = make(shield)
    env.reset(seed=2)
    future(env, 10)
    snap = pickle.loads(pickle.dumps(env.get_state()))
    other = make(shield)
    other.reset(seed=99)
    other.set_state(snap)
    assert_same_future(future(env, 50), future(other, 50))


def test_snapshot_keeps_the_end_of_an_episode():
    env = visform_env.parallel_env("paper_single", max_cycles=5)
    env.reset(seed=0)
    future(env, 5)
    assert env.agents == []
    snap = env.get_state()
    env.reset(seed=1)
    env.set_state(snap)
    with pytest.raises(RuntimeError, match="episode ended"):
        env.step({"R2": [0.0, 0.0]})


@pytest.mark.parametrize("shield", [False, True])
def test_deepcopy_copies_the_state(shield):
    env = make(shield)
    env.reset(seed=4)
    future(env, 20)
    twin = copy.deepcopy(env)
    assert twin.unwrapped is not env.unwrapped
    assert twin.unwrapped.agents == env.unwrapped.agents
    assert_same_future(future(env, 60), future(twin, 60))


def test_set_state_refuses_foreign_snapshots():
    env = visform_env.parallel_env("paper_triangle")
    env.reset(seed=0)
    with pytest.raises(TypeError, match="EnvSnapshot"):
        env.set_state(np.zeros(3))
    single = visform_env.parallel_env("paper_single")
    single.reset(seed=0)
    with pytest.raises(ValueError, match="paper_single"):
        env.set_state(single.get_state())
    delayed = visform_env.parallel_env("paper_triangle", noise={"delay_frames": 2})
    delayed.reset(seed=0)
    with pytest.raises(ValueError, match="pixel_hist"):
        env.set_state(delayed.get_state())
    with pytest.raises(TypeError, match="SafetyShield.set_state"):
        SafetyShield(env).set_state(env.get_state())
