"""The global state (``state()`` / ``state_space``), the padded infos and PettingZoo-style agent
names: what a centralised critic and a shared TorchRL group read."""

from __future__ import annotations

import numpy as np
import pytest

import visform_env
from visform.safety.shield import SHIELD_STATE, SafetyShield
from visform_env.global_state import state_names
from visform_env.slot_infos import PER_LEADER_KEYS, SlotInfos


def _rollout(env, steps: int, seed: int = 0):
    """Yields ``(state, infos)`` at reset and after each of ``steps`` seeded random steps."""
    rng = np.random.default_rng(seed)
    _, infos = env.reset(seed=seed)
    yield env.state(), infos
    for _ in range(steps):
        acts = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}
        _, _, _, _, infos = env.step(acts)
        yield env.state(), infos


@pytest.mark.parametrize("shield", [False, True])
@pytest.mark.parametrize("scenario", ["paper_single", "paper_triangle", "v5"])
def test_state_is_in_its_space_and_holds_the_documented_entries(scenario, shield):
    env = visform_env.parallel_env(scenario, max_cycles=30)
    base = env
    if shield:
        env = SafetyShield(env)
    core = base.core
    R, F = core.n_robots, core.n_followers
    names = env.state_names() if shield else state_names(core)
    assert env.state_space.shape == (1 + 5 * R + 10 * F + (4 * F if shield else 0),)
    assert len(names) == env.state_space.shape[0] == len(set(names))
    for k, (state, infos) in enumerate(_rollout(env, 25)):
        assert state.dtype == np.float32 and env.state_space.contains(state)
        v = dict(zip(names, state.tolist(), strict=True))
        assert v["progress"] == pytest.approx(k / 30)
        poses = base.state_.poses[0]
        for r, name in enumerate(core.names):
            assert v[f"{name}.x"] == pytest.approx(poses[r, 0], abs=1e-5)
            assert np.cos(v[f"{name}.theta"]) == pytest.approx(np.cos(poses[r, 2]), abs=1e-5)
            assert -np.pi <= v[f"{name}.theta"] < np.pi
        for agent, info in infos.items():
            i = base.possible_agents.index(agent)
            for s, leader in enumerate(info["leaders"].tolist()):
                key = f"{agent}.slot{s + 1}"
                assert v[f"{key}.h"] == pytest.approx(info["barrier"][s], abs=1e-5)
                assert v[f"{key}.real"] == 1.0
                # the leader's position in the follower's body frame, from the world poses
                d = poses[leader, :2] - poses[core.followers[i], :2]
                th = poses[core.followers[i], 2]
                fwd = np.cos(th) * d[0] + np.sin(th) * d[1]
                left = -np.sin(th) * d[0] + np.cos(th) * d[1]
                assert (v[f"{key}.rel_x"], v[f"{key}.rel_y"]) == pytest.approx((fwd, left),
                                                                              abs=1e-4)  # fmt: skip
                if shield:
                    est = v[f"{key}.h_estimate"]
                    assert est == pytest.approx(info["barrier_estimate"][s], abs=1e-5)
                    assert v[f"{key}.tracked"] == float(info["shield_rows"][s])
            if len(info["leaders"]) == 1:  # the empty slot reads all zeros
                empty = [x for x in names if x.startswith(f"{agent}.slot2.")]
                assert [v[x] for x in empty] == [0.0] * len(empty)
        if k:
            u = base.state_.u_last[0]
            assert v[f"{core.names[core.followers[-1]]}.omega"] == pytest.approx(u[-1, 1])
    assert SHIELD_STATE == ("h_estimate", "tracked")


def test_state_before_reset_raises():
    with pytest.raises(RuntimeError, match="before reset"):
        visform_env.parallel_env("paper_single").state()


def test_shield_state_is_restored_by_its_snapshot():
    env = SafetyShield(visform_env.parallel_env("paper_triangle", noise={"pixel_std": 1.0}))
    for _ in _rollout(env, 10):
        pass
    snap, state = env.get_state(), env.state()
    env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert not np.array_equal(env.state(), state)
    env.set_state(snap)
    np.testing.assert_array_equal(env.state(), state)


@pytest.mark.parametrize("shield", [False, True])
def test_padded_infos_have_one_shape_across_agents_and_match_slot_infos(shield):
    def make(padded):
        env = visform_env.parallel_env("paper_triangle", max_cycles=40, padded_infos=padded)
        return SafetyShield(env) if shield else env

    padded, wrapped = _rollout(make(True), 30), _rollout(SlotInfos(make(False)), 30)
    for (_, infos), (_, ref) in zip(padded, wrapped, strict=True):
        shapes = {a: {k: (np.shape(x), np.asarray(x).dtype) for k, x in i.items()}
                  for a, i in infos.items()}  # fmt: skip
        assert shapes["R2"] == shapes["R3"]  # one leader and two: the same shapes and dtypes
        assert infos["R2"]["leader_mask"].tolist() == [True, False]
        assert infos["R2"]["leaders"].tolist() == [0, -1]
        for agent, info in infos.items():
            assert info.keys() == ref[agent].keys()
            for key in PER_LEADER_KEYS:
                if key in info:
                    np.testing.assert_array_equal(info[key], ref[agent][key], err_msg=key)


def test_slot_infos_refuses_an_env_padded_already():
    with pytest.raises(ValueError, match="pads its infos already"):
        SlotInfos(SafetyShield(visform_env.parallel_env("paper_triangle", padded_infos=True)))


def test_pettingzoo_agent_names_give_the_same_episode():
    plain = visform_env.parallel_env("paper_triangle", max_cycles=20)
    named = visform_env.parallel_env("paper_triangle", max_cycles=20, agent_names="pettingzoo")
    assert named.possible_agents == ["follower_0", "follower_1"]
    assert named.leader_names("follower_1") == ("R1", "R2")  # the robots keep their names
    a, b = _rollout(plain, 20), _rollout(named, 20)
    for (sa, ia), (sb, ib) in zip(a, b, strict=True):
        np.testing.assert_array_equal(sa, sb)
        assert [ia[k]["barrier"].tolist() for k in ("R2", "R3")] == [
            ib[k]["barrier"].tolist() for k in ("follower_0", "follower_1")
        ]
    with pytest.raises(KeyError, match="unknown agent 'R2'"):
        named.observation_space("R2")


def test_bad_agent_names_and_padding_are_named():
    with pytest.raises(ValueError, match="agent_names: expected one of"):
        visform_env.parallel_env("paper_single", agent_names="robot")
    with pytest.raises(ValueError, match="padded_infos: expected True or False"):
        visform_env.parallel_env("paper_single", padded_infos=1)


@pytest.mark.parametrize("shield", [False, True])
def test_pettingzoo_api_test_with_the_options(pz_test, shield):
    env = visform_env.parallel_env(
        "paper_triangle", agent_names="pettingzoo", padded_infos=True, max_cycles=40
    )
    pz_test.parallel_api_test(SafetyShield(env) if shield else env, num_cycles=40)
