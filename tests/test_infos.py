"""Infos every adapter accepts: numbers only, the same keys, shapes and dtypes at ``reset()`` and
at every ``step()``, bare and behind the shield; the safe-RL ``cost``."""

from __future__ import annotations

import numbers

import numpy as np
import pytest

import visform_env
from visform.safety.shield import SafetyShield
from visform_env.batched import BatchedFormationEnv
from visform_env.slot_infos import PER_LEADER_KEYS, SlotInfos


def signature(info: dict) -> dict:
    """Key -> (kind, shape, dtype) of one agent's info; fails on anything but numbers."""
    out = {}
    for k, v in info.items():
        if isinstance(v, np.ndarray):
            assert v.dtype.kind in "biuf", (k, v.dtype)
            out[k] = ("array", v.shape, v.dtype)
        else:
            assert isinstance(v, (bool, numbers.Integral, numbers.Real)), (k, type(v))
            assert not isinstance(v, str), k
            out[k] = ("scalar", type(v))
    return out


@pytest.mark.parametrize("shield", [False, True])
@pytest.mark.parametrize("scenario", ["paper_single", "paper_triangle", "diamond_waypoints"])
def test_same_numeric_keys_at_reset_and_every_step(scenario, shield):
    env = visform_env.parallel_env(scenario, max_cycles=40, noise={"dropout": 0.3})
    if shield:
        env = SafetyShield(env)
    _, infos = env.reset(seed=1)
    first = {a: signature(i) for a, i in infos.items()}
    if shield:
        assert {"qp_status", "shield_rows", "barrier_predicted"} <= set(first["R2"])
    rng = np.random.default_rng(0)
    while env.agents:
        _, _, _, _, infos = env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
        assert {a: signature(i) for a, i in infos.items()} == first


def test_cost_counts_the_leaders_out_of_the_image():
    """Spinning on the spot loses R1; the cost is 1 exactly on the steps it is out of view, and
    the reward's visibility term pays for the same count."""
    env = visform_env.parallel_env("paper_triangle", reward={"formation": 0.0, "effort": 0.0})
    _, infos = env.reset(seed=0)
    assert all(i["cost"] == 0 for i in infos.values())
    seen_cost = set()
    for _ in range(60):
        _, rew, _, _, infos = env.step({a: np.array([0.0, 1.0]) for a in env.agents})
        for a, info in infos.items():
            assert info["cost"] == int((~info["visible"]).sum())
            assert rew[a] == pytest.approx(-info["cost"])
            seen_cost.add(info["cost"])
    assert {0, 1} <= seen_cost and 2 in seen_cost  # R3 lost both leaders at some point


def test_batched_cost_matches_the_single_env():
    seeds = [3, 4]
    batched = BatchedFormationEnv("paper_triangle", num_envs=2, autoreset=False)
    _, info = batched.reset(seed=seeds)
    singles = [visform_env.parallel_env("paper_triangle") for _ in seeds]
    for e, s in zip(singles, seeds, strict=True):
        e.reset(seed=s)
    rng = np.random.default_rng(1)
    for _ in range(40):
        act = rng.uniform(-1, 1, (2, 2, 2))
        _, _, _, _, info = batched.step(act)
        assert info["cost"].shape == (2, 2) and info["cost"].dtype == np.int64
        for b, e in enumerate(singles):
            _, _, _, _, infos = e.step({a: act[b, f] for f, a in enumerate(e.possible_agents)})
            assert [infos[a]["cost"] for a in e.possible_agents] == info["cost"][b].tolist()


@pytest.mark.parametrize("shield", [False, True])
def test_slot_infos_pads_per_leader_entries_to_the_two_slots(shield):
    env = visform_env.parallel_env("paper_triangle", max_cycles=5)
    if shield:
        env = SafetyShield(env)
    padded = SlotInfos(env)
    _, infos = padded.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(3):
        for a, info in infos.items():
            mask = info["leader_mask"]
            assert mask.tolist() == ([True, False] if a == "R2" else [True, True])
            for key in PER_LEADER_KEYS:
                if key in info:
                    assert info[key].shape == (2,), key
            assert info["leaders"][~mask].tolist() == [-1] * int((~mask).sum())
            base = env.unwrapped
            h = base.state_.barrier[0, base.agent_index[a]]
            np.testing.assert_array_equal(info["barrier"][mask], h[mask])
            assert not info["visible"][~mask].any() and not info["barrier"][~mask].any()
        assert signature(infos["R2"]) == signature(infos["R3"])  # one shape for all agents
        _, _, _, _, infos = padded.step({a: rng.uniform(-1, 1, 2) for a in padded.agents})


def _scribble(x):
    """Overwrite every array in ``x`` (a dict of arrays and numbers) in place."""
    for v in x.values():
        if isinstance(v, np.ndarray):
            v[...] = 1 if v.dtype.kind in "biu" else np.nan


@pytest.mark.parametrize("shield", [False, True])
@pytest.mark.parametrize("scenario", ["paper_triangle", "dense10"])
def test_returned_arrays_are_the_callers(scenario, shield):
    """What a step returns shares no memory with the env, the shield, other agents or other
    steps: a caller that writes into every observation and info array it gets sees the same
    episode as one that does not (each agent's entries compared before any of it is written)."""
    envs = [visform_env.parallel_env(scenario, max_cycles=25) for _ in range(2)]
    if shield:
        envs = [SafetyShield(e) for e in envs]
    (obs, infos), (obs_ref, infos_ref) = (e.reset(seed=2) for e in envs)
    rng = np.random.default_rng(3)
    while envs[1].agents:
        for a in envs[1].possible_agents:
            np.testing.assert_array_equal(obs[a], obs_ref[a])
            assert infos[a].keys() == infos_ref[a].keys()
            for k, v in infos_ref[a].items():
                np.testing.assert_array_equal(infos[a][k], v, err_msg=f"{a} {k}")
            obs[a][...] = np.nan
            _scribble(infos[a])
        act = {a: rng.uniform(-1, 1, 2) for a in envs[1].agents}
        obs, _, _, _, infos = envs[0].step(act)
        obs_ref, _, _, _, infos_ref = envs[1].step(act)
