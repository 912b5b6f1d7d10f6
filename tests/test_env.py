"""The PettingZoo parallel env: API conformance, determinism, spaces, infos, rewards, bad input."""

from __future__ import annotations

import functools
import math
import pickle
import types

import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import visform_env
from visform_env.core import INITIAL_BARRIER_MIN, OBS_DIM
from visform_env.dynamics import unicycle_step

SCENARIOS = sorted(visform_env.list_scenarios())
#: the scenarios whose seeded whole-episode checks take a second or more of CPU (ten robots, long
#: waypoint tracks): those runs are in the slow tier, the other scenarios' in the fast one
LONG = {"dense10", "wedge10", "diamond_waypoints", "v5"}
TIERED = [pytest.param(n, marks=pytest.mark.slow) if n in LONG else n for n in SCENARIOS]
RANDOM_INITIAL = [n for n in SCENARIOS if visform_env.load_scenario(n).initial.random]
NOISE = {"pixel_std": 1.0, "dropout": 0.1}
INFO_KEYS = {
    "barrier", "formation_error", "visible", "leaders", "pose", "cost", "TimeLimit.truncated"
}

# PettingZoo recommends agent names like "player_0"; the paper (and CONTRIBUTING.md) name the
# robots R1..RN, so the AEC api_test's naming advice is expected and allowed.
AGENT_NAMING = pytest.mark.filterwarnings("ignore:We recommend agents to be named:UserWarning")


def random_actions(env, rng: np.random.Generator, scale: float = 1.0) -> dict:
    return {a: rng.uniform(-scale, scale, 2) for a in env.agents}


def assert_same(x, y, path="") -> None:
    """Exact equality of nested dicts / tuples / arrays / scalars."""
    if isinstance(x, dict):
        assert isinstance(y, dict) and x.keys() == y.keys(), path
        for k in x:
            assert_same(x[k], y[k], f"{path}.{k}")
    elif isinstance(x, (list, tuple)):
        assert type(x) is type(y) and len(x) == len(y), path
        for i, (a, b) in enumerate(zip(x, y, strict=True)):
            assert_same(a, b, f"{path}[{i}]")
    elif isinstance(x, np.ndarray):
        assert isinstance(y, np.ndarray) and x.dtype == y.dtype, path
        np.testing.assert_array_equal(x, y, err_msg=path)
    else:
        assert type(x) is type(y) and x == y, (path, x, y)


def run_episode(env, seed: int, action_seed: int, max_steps: int | None = None) -> list:
    rng = np.random.default_rng(action_seed)
    out = [env.reset(seed=seed)]
    while env.agents and (max_steps is None or len(out) <= max_steps):
        out.append(env.step(random_actions(env, rng, 1.2)))
    return out


def state_is_finite(env) -> bool:
    s = env.state_
    return all(
        np.all(np.isfinite(getattr(s, f)))
        for f in (
            "t",
            "poses",
            "vel_world",
            "u_last",
            "lost",
            "pixel_hist",
            "rel_body",
            "barrier",
            "formation_error",
        )
    )


# ------------------------------------------------------------------ PettingZoo conformance


@pytest.mark.parametrize("name", SCENARIOS)
def test_parallel_api(pz_test, name):
    pz_test.parallel_api_test(visform_env.parallel_env(name), num_cycles=60)


@AGENT_NAMING
@pytest.mark.parametrize("name", SCENARIOS)
def test_aec_api(pz_test, name):
    # api_test also checks that every observation lies in its space
    pz_test.api_test(visform_env.env(name, max_cycles=40), num_cycles=40)


@pytest.mark.parametrize("name", TIERED)
def test_parallel_seed(pz_test, name):
    pz_test.parallel_seed_test(lambda: visform_env.parallel_env(name))


@pytest.mark.parametrize("name", SCENARIOS)
def test_max_cycles(pz_test, name):
    mod = types.SimpleNamespace(
        parallel_env=functools.partial(visform_env.parallel_env, name),
        env=functools.partial(visform_env.env, name),
    )
    pz_test.max_cycles_test(mod)


@pytest.mark.parametrize("name", SCENARIOS)
def test_parallel_api_with_noise(pz_test, name):
    pz_test.parallel_api_test(visform_env.parallel_env(name, noise=NOISE), num_cycles=30)


# ------------------------------------------------------------------ determinism


@pytest.mark.parametrize("name", TIERED)
def test_full_episode_deterministic_with_noise(name):
    a = run_episode(visform_env.parallel_env(name, noise=NOISE), seed=7, action_seed=1)
    b = run_episode(visform_env.parallel_env(name, noise=NOISE), seed=7, action_seed=1)
    steps = visform_env.load_scenario(name).episode.steps
    assert len(a) == len(b) == steps + 1  # the whole episode, to truncation
    assert_same(a, b)


@pytest.mark.parametrize("name", ["paper_single", "paper_triangle", *RANDOM_INITIAL])
def test_full_episode_deterministic_without_noise(name):
    a = run_episode(visform_env.parallel_env(name, max_cycles=150), seed=3, action_seed=2)
    b = run_episode(visform_env.parallel_env(name, max_cycles=150), seed=3, action_seed=2)
    assert len(a) == 151
    assert_same(a, b)


@pytest.mark.parametrize("name", ["paper_triangle", *RANDOM_INITIAL])
def test_reset_with_the_same_seed_reproduces_in_one_env(name):
    env = visform_env.parallel_env(name, noise=NOISE, max_cycles=60)
    first = run_episode(env, seed=11, action_seed=5)
    second = run_episode(env, seed=11, action_seed=5)
    assert_same(first, second)


@pytest.mark.parametrize("name", RANDOM_INITIAL)
def test_random_initial_poses_depend_on_seed_and_see_leaders(name):
    env = visform_env.parallel_env(name)
    poses = []
    for seed in range(5):
        _, infos = env.reset(seed=seed)
        poses.append(np.stack([infos[a]["pose"] for a in env.agents]))
        for a in env.agents:
            assert infos[a]["visible"].all()
            assert np.all(infos[a]["barrier"] >= INITIAL_BARRIER_MIN)
    assert len({p.tobytes() for p in poses}) == 5


def test_noise_depends_on_seed():
    env = visform_env.parallel_env("paper_triangle", noise={"pixel_std": 1.0})
    o1, _ = env.reset(seed=1)
    o2, _ = env.reset(seed=2)
    assert not np.array_equal(o1["R3"], o2["R3"])
    clean, _ = visform_env.parallel_env("paper_triangle").reset(seed=1)
    assert not np.array_equal(o1["R3"][:2], clean["R3"][:2])
    np.testing.assert_allclose(o1["R3"][:2], clean["R3"][:2], atol=0.05)


# ------------------------------------------------------------------ property test

extreme = st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False)


@settings(
    max_examples=25, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(
    name=st.sampled_from(SCENARIOS),
    seed=st.integers(0, 2**32 - 1),
    scale=st.sampled_from([0.5, 1.0, 3.0, 1e6]),
    noise=st.sampled_from(
        [
            {},
            {"pixel_std": 2.0, "dropout": 0.2, "round_pixels": True},
            {"pixel_std": 0.5, "delay_frames": 3},
            {"focal_scale": 1.3, "dropout": 0.5},
        ]
    ),
    first=st.lists(st.tuples(extreme, extreme), min_size=10, max_size=10),
)
def test_observations_stay_in_space_and_infos_finite(name, seed, scale, noise, first):
    env = visform_env.parallel_env(name, max_cycles=25, noise=noise)
    obs, infos = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    step = 0
    while True:
        for agent in env.agents:
            space = env.observation_space(agent)
            o = obs[agent]
            assert o.dtype == np.float32 and o.shape == (OBS_DIM,)
            assert np.all(np.isfinite(o))
            assert space.contains(o), (agent, o)
            info = infos[agent]
            for key in ("barrier", "formation_error", "pose"):
                assert np.all(np.isfinite(info[key])), (key, info[key])
        assert state_is_finite(env)
        if not env.agents:
            break
        if step == 0:
            actions = {a: np.array(first[i]) for i, a in enumerate(env.agents)}
        else:
            actions = random_actions(env, rng, scale)
        obs, rew, term, trunc, infos = env.step(actions)
        assert all(math.isfinite(r) for r in rew.values())
        step += 1
    assert step == 25


# ------------------------------------------------------------------ spaces


def test_spaces_are_the_same_object_and_shared_across_scenarios():
    ref_obs = ref_act = None
    for name in SCENARIOS:
        env = visform_env.parallel_env(name)
        for agent in env.possible_agents:
            assert env.observation_space(agent) is env.observation_space(agent)
            assert env.action_space(agent) is env.action_space(agent)
            obs_space, act_space = env.observation_space(agent), env.action_space(agent)
            assert isinstance(obs_space, spaces.Box) and obs_space.shape == (OBS_DIM,)
            assert obs_space.dtype == np.float32
            assert act_space == spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
            if ref_obs is None:
                ref_obs, ref_act = obs_space, act_space
            assert obs_space == ref_obs and act_space == ref_act
        env.reset(seed=0)
        assert env.observation_space(env.agents[0]) is env.observation_spaces[env.agents[0]]


def test_unknown_agent_space():
    env = visform_env.parallel_env("paper_triangle")
    with pytest.raises(KeyError, match="R9.*R2.*R3"):
        env.observation_space("R9")
    with pytest.raises(KeyError, match="R1"):
        env.action_space("R1")  # the leader is scripted, not an agent


@pytest.mark.parametrize("name", SCENARIOS)
def test_agents_are_the_followers(name):
    env = visform_env.parallel_env(name)
    graph = env.config.formation_graph
    assert env.possible_agents == [graph.names[i] for i in graph.followers]
    assert "R1" not in env.possible_agents
    assert env.agents == []
    env.reset(seed=0)
    assert env.agents == env.possible_agents


# ------------------------------------------------------------------ infos, truncation


@pytest.mark.parametrize("name", SCENARIOS)
def test_infos_structure(name):
    env = visform_env.parallel_env(name, max_cycles=3)
    core = env.core
    obs, infos = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(4):
        assert set(infos) == set(obs) == set(env.agents or env.possible_agents)
        for agent, info in infos.items():
            i = env.possible_agents.index(agent)
            leaders = core.leader_names[i]
            n = int(core.slot_mask[i].sum())
            assert INFO_KEYS <= set(info)
            assert info["leaders"].dtype == np.int64 and info["leaders"].shape == (n,)
            assert tuple(core.names[j] for j in info["leaders"]) == leaders
            assert env.leader_names(agent) == leaders
            assert all(name in core.names and name != agent for name in leaders)
            assert isinstance(info["cost"], int)
            assert info["cost"] == int(np.count_nonzero(~info["visible"]))
            assert info["barrier"].shape == info["formation_error"].shape == (n,)
            assert info["visible"].shape == (n,) and info["visible"].dtype == bool
            assert info["pose"].shape == (3,)
            assert isinstance(info["TimeLimit.truncated"], bool)
            # desired distances in the observation match the formation
            d = obs[agent][3::4][:2]
            np.testing.assert_allclose(d[:n], core.slot_distance[i, :n], rtol=1e-6)
        if not env.agents:
            break
        obs, _, _, _, infos = env.step(random_actions(env, rng))


def test_infos_one_entry_per_leader_in_paper_triangle():
    env = visform_env.parallel_env("paper_triangle")
    _, infos = env.reset(seed=0)
    np.testing.assert_array_equal(infos["R2"]["leaders"], [0])
    np.testing.assert_array_equal(infos["R3"]["leaders"], [0, 1])
    assert env.leader_names("R2") == ("R1",) and env.leader_names("R3") == ("R1", "R2")
    assert len(infos["R2"]["barrier"]) == 1 and len(infos["R3"]["barrier"]) == 2
    np.testing.assert_allclose(infos["R2"]["pose"], [1.0, 0.0, math.radians(-36)])
    np.testing.assert_allclose(infos["R3"]["pose"], [0.5, 1.5, math.radians(-50)])


@pytest.mark.parametrize("cycles", [1, 7])
def test_truncated_exactly_on_the_last_step(cycles):
    env = visform_env.parallel_env("paper_triangle", max_cycles=cycles)
    _, infos = env.reset(seed=0)
    assert not any(i["TimeLimit.truncated"] for i in infos.values())
    for step in range(1, cycles + 1):
        _, rew, term, trunc, infos = env.step({a: [0.2, 0.0] for a in env.agents})
        last = step == cycles
        assert set(rew) == set(term) == set(trunc) == set(infos) == {"R2", "R3"}
        assert all(v is last for v in trunc.values())
        assert not any(term.values())
        assert all(i["TimeLimit.truncated"] is last for i in infos.values())
        assert env.agents == ([] if last else ["R2", "R3"])
    assert env.time == pytest.approx(cycles * env.config.episode.dt)


def test_default_episode_length_from_duration():
    env = visform_env.parallel_env("paper_single")
    assert env.max_cycles == 400  # 20 s at dt = 0.05 s


def test_termination_when_a_leader_is_lost():
    env = visform_env.parallel_env("paper_single", episode={"lost_timeout": 0.2})
    env.reset(seed=0)
    steps = 0
    while env.agents:
        _, _, term, trunc, infos = env.step({"R2": [0.0, 1.0]})  # spin away from the leader
        steps += 1
        assert steps < 100
    assert term == {"R2": True} and trunc == {"R2": False}
    assert infos["R2"]["TimeLimit.truncated"] is False
    assert not infos["R2"]["visible"][0]


def test_step_after_the_end_raises_and_reset_revives():
    env = visform_env.parallel_env("paper_single", max_cycles=2)
    env.reset(seed=0)
    env.step({"R2": [0, 0]})
    env.step({"R2": [0, 0]})
    with pytest.raises(RuntimeError, match=r"after the episode ended.*reset\(\)"):
        env.step({"R2": [0, 0]})
    env.reset()
    assert env.agents == ["R2"]
    env.step({"R2": [0, 0]})


def test_max_cycles_setter():
    """The setter checks what the constructor checks (one helper serves both)."""
    env = visform_env.parallel_env("paper_single")
    env.max_cycles = 5
    assert env.max_cycles == 5
    for bad in (0, -1, 2.5, "5", True):
        with pytest.raises(ValueError, match="max_cycles: expected an integer >= 1"):
            env.max_cycles = bad
        with pytest.raises(ValueError, match="max_cycles: expected an integer >= 1"):
            visform_env.parallel_env("paper_single", max_cycles=bad)


def test_bad_render_mode():
    with pytest.raises(ValueError, match="render_mode.*'ascii'"):
        visform_env.parallel_env("paper_single", render_mode="ascii")


# ------------------------------------------------------------------ hand computations


def test_first_observation_of_paper_single():
    env = visform_env.parallel_env("paper_single")
    obs, infos = env.reset(seed=0)
    c, s = math.cos(math.radians(36)), math.sin(math.radians(36))
    x_f, y_f = 2 * c, 2 * s  # R2 at (1, 0) heading -36 deg, R1 at (3, 0)
    a_m = 320 / math.tan(math.radians(55))  # = a_n, 640 x 480 image
    m = -a_m * y_f / x_f
    n = -a_m * 0.5 / x_f
    expected = np.array([m / 320, n / 240, 1, 2.8, 0, 0, 0, 0, 0, 0], dtype=np.float32)
    np.testing.assert_allclose(obs["R2"], expected, rtol=1e-6)
    assert obs["R2"][0] < 0 and obs["R2"][1] < 0  # leader to the left, feature above
    assert obs["R2"][0] == pytest.approx(-math.tan(math.radians(36)) / math.tan(math.radians(55)))
    info = infos["R2"]
    assert info["formation_error"][0] == pytest.approx(2.0 - 2.8)
    assert info["visible"].tolist() == [True]
    h = 1 - (m / 320) ** 4 - (n / 240) ** 4
    assert info["barrier"][0] == pytest.approx(h)


def test_first_observation_of_paper_triangle_second_slot():
    env = visform_env.parallel_env("paper_triangle")
    obs, _ = env.reset(seed=0)
    # R2 has one leader: its second slot is all zeros
    np.testing.assert_array_equal(obs["R2"][4:8], 0.0)
    assert obs["R3"][3] == pytest.approx(3.6) and obs["R3"][7] == pytest.approx(2.1)
    assert obs["R3"][2] == 1.0 and obs["R3"][6] == 1.0


def test_reward_is_the_documented_formula():
    weights = {"formation": 2.0, "visibility": 3.0, "effort": 0.5}
    env = visform_env.parallel_env("paper_triangle", reward=weights)
    env.reset(seed=0)
    rng = np.random.default_rng(4)
    saw_lost = False
    for _ in range(60):
        actions = {a: rng.uniform(-1.5, 1.5, 2) for a in env.agents}
        actions["R3"] = np.array([0.1, 1.0])  # turn away so R3 loses a leader at some point
        _, rew, _, _, infos = env.step(actions)
        for agent, info in infos.items():
            a = np.clip(actions[agent], -1, 1)
            lost = int(np.sum(~info["visible"]))
            saw_lost |= lost > 0
            expected = -(
                2.0 * np.sum(np.abs(info["formation_error"])) + 3.0 * lost + 0.5 * float(a @ a)
            )
            assert rew[agent] == pytest.approx(expected, rel=1e-12, abs=1e-12)
            assert isinstance(rew[agent], float)
    assert saw_lost


def test_formation_error_is_distance_minus_desired():
    env = visform_env.parallel_env("paper_triangle")
    _, infos = env.reset(seed=0)
    # R3 at (0.5, 1.5), R1 at (3, 0), R2 at (1, 0)
    e31 = math.hypot(2.5, -1.5) - 3.6
    e32 = math.hypot(0.5, -1.5) - 2.1
    np.testing.assert_allclose(infos["R3"]["formation_error"], [e31, e32], rtol=1e-12)


# ------------------------------------------------------------------ actions


def test_out_of_range_actions_are_clipped():
    env = visform_env.parallel_env("paper_triangle")
    _, infos = env.reset(seed=0)
    before = {a: infos[a]["pose"] for a in env.agents}
    actions = {"R2": [5.0, -3.0], "R3": np.array([-1e6, 0.5], dtype=np.float32)}
    obs, rew, _, _, infos = env.step(actions)
    robot = env.config.robot
    u = {"R2": np.array([robot.v_max, -robot.omega_max]), "R3": np.array([robot.v_min, 1.0])}
    np.testing.assert_array_equal(env.state_.u_last[0], np.stack([u["R2"], u["R3"]]))
    for a in ("R2", "R3"):
        np.testing.assert_allclose(
            infos[a]["pose"], unicycle_step(before[a], u[a], env.config.episode.dt), atol=1e-15
        )
    np.testing.assert_array_equal(obs["R2"][-2:], [1.0, -1.0])
    np.testing.assert_allclose(obs["R3"][-2:], [-1.0, 0.5])
    # the effort term sees the clipped action
    e = infos["R2"]["formation_error"]
    lost = np.sum(~infos["R2"]["visible"])
    assert rew["R2"] == pytest.approx(-(np.abs(e).sum() + lost + 0.01 * 2.0))


def test_action_rescaling_to_physical_inputs():
    env = visform_env.parallel_env("paper_single", robot={"v_min": -0.5, "v_max": 1.0})
    env.reset(seed=0)
    env.step({"R2": [0.0, 0.5]})
    np.testing.assert_allclose(env.state_.u_last[0, 0], [0.25, 1.0])
    env.step({"R2": [-1.0, -1.0]})
    np.testing.assert_allclose(env.state_.u_last[0, 0], [-0.5, -2.0])


@pytest.mark.parametrize(
    ("actions", "exc", "pattern"),
    [
        ({"R2": [math.nan, 0.0], "R3": [0.0, 0.0]}, ValueError, r"R2.*finite"),
        ({"R2": [0.0, 0.0], "R3": [0.0, math.inf]}, ValueError, r"R3.*finite"),
        ({"R2": [0.0, 0.0], "R3": [-math.inf, 0.0]}, ValueError, r"R3.*finite"),
        ({"R2": [0.0, 0.0, 0.0], "R3": [0.0, 0.0]}, ValueError, r"R2.*shape \(2,\).*\(3,\)"),
        ({"R2": [[0.0, 0.0]], "R3": [0.0, 0.0]}, ValueError, r"R2.*shape"),
        ({"R2": 0.5, "R3": [0.0, 0.0]}, ValueError, r"R2.*shape"),
        ({"R2": [0.0, 0.0], "R3": []}, ValueError, r"R3.*shape"),
        ({"R2": ["a", "b"], "R3": [0.0, 0.0]}, ValueError, r"R2.*real numbers"),
        ({"R2": [0.0, 0.0], "R3": "go"}, ValueError, r"R3.*real numbers"),
        ({"R2": np.array([0.0, 1.0], dtype=object), "R3": [0, 0]}, ValueError, r"R2.*dtype"),
        ({"R2": None, "R3": [0.0, 0.0]}, ValueError, r"R2.*real numbers"),
        ({"R2": [0.0, 1j], "R3": [0.0, 0.0]}, ValueError, r"R2.*real numbers"),
        ({"R2": [0.0, 0.0], "R3": [0.0, 0.0], "R9": [0.0, 0.0]}, ValueError, r"unknown.*R9"),
        ({"R1": [0.0, 0.0], "R2": [0.0, 0.0], "R3": [0.0, 0.0]}, ValueError, r"unknown.*R1"),
        ({"R2": [0.0, 0.0]}, ValueError, r"no action.*R3"),
        ({}, ValueError, r"no action.*R2.*R3"),
        ([[0.0, 0.0], [0.0, 0.0]], TypeError, r"expected a dict"),
        (np.zeros((2, 2)), TypeError, r"expected a dict"),
    ],
)
def test_bad_actions_raise_naming_agent_and_problem(actions, exc, pattern):
    env = visform_env.parallel_env("paper_triangle")
    obs0, _ = env.reset(seed=0)
    poses = env.state_.poses.copy()
    with pytest.raises(exc, match=pattern):
        env.step(actions)
    # nothing was applied: the env is untouched and still usable
    np.testing.assert_array_equal(env.state_.poses, poses)
    assert env.state_.steps[0] == 0 and env.agents == ["R2", "R3"]
    env.step({"R2": [0.0, 0.0], "R3": [0.0, 0.0]})
    assert state_is_finite(env)


def test_ragged_action_names_the_agent():
    env = visform_env.parallel_env("paper_triangle")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="R3"):
        env.step({"R2": [0.0, 0.0], "R3": [0.0, [1.0, 2.0]]})


def test_step_before_reset_raises():
    env = visform_env.parallel_env("paper_single")
    with pytest.raises(RuntimeError, match=r"before reset\(\)"):
        env.step({"R2": [0.0, 0.0]})


def test_integer_and_float32_actions_accepted():
    env = visform_env.parallel_env("paper_triangle")
    env.reset(seed=0)
    env.step({"R2": [1, 0], "R3": np.array([0.5, -0.5], dtype=np.float32)})
    np.testing.assert_allclose(env.state_.u_last[0], [[1.5, 0.0], [0.75, -1.0]])


def test_state_never_nan_under_extreme_actions():
    env = visform_env.parallel_env("wedge10", max_cycles=200, noise=NOISE)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    while env.agents:
        obs, _, _, _, infos = env.step(random_actions(env, rng, 1e9))
        assert state_is_finite(env)
        for a in obs:
            assert np.all(np.isfinite(obs[a]))


# ------------------------------------------------------------------ construction


@pytest.mark.parametrize(
    ("name", "pose", "agent", "leader"),
    [
        ("paper_single", {"R2": [1.0, 0.0, 120.0]}, "R2", "R1"),  # facing away
        ("paper_single", {"R2": [1.0, 0.0, 60.0]}, "R2", "R1"),  # just outside the FOV
        ("paper_single", {"R2": [2.6, 0.0, 0.0]}, "R2", "R1"),  # closer than min range
        ("paper_single", {"R2": [4.0, 0.0, 0.0]}, "R2", "R1"),  # leader behind
        ("paper_triangle", {"R3": [0.5, 1.5, 90.0]}, "R3", "R1"),
    ],
)
def test_initial_pose_without_view_fails_naming_the_agent(name, pose, agent, leader):
    with pytest.raises(ValueError, match=f"{agent} does not see its leader {leader}") as err:
        visform_env.parallel_env(name, initial={"poses": pose})
    assert f"initial.poses.{agent}" in str(err.value)


def test_pickle_fresh_env():
    env = visform_env.parallel_env("paper_triangle", leader={"speed": 1.1}, max_cycles=20)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.config == env.config and clone.max_cycles == 20
    assert clone.possible_agents == env.possible_agents
    assert_same(run_episode(clone, seed=2, action_seed=3), run_episode(env, seed=2, action_seed=3))


def test_pickle_random_scenario_with_overrides():
    env = visform_env.parallel_env(
        "random_triangle", overrides={"noise.pixel_std": 0.5}, max_cycles=10
    )
    clone = pickle.loads(pickle.dumps(env))
    assert clone.config == env.config
    assert_same(run_episode(clone, seed=5, action_seed=0), run_episode(env, seed=5, action_seed=0))


def test_env_accepts_a_config_object():
    cfg = visform_env.load_scenario("paper_triangle", leader={"speed": 0.5})
    env = visform_env.parallel_env(cfg)
    assert env.config == cfg
    assert isinstance(env, visform_env.FormationEnv)


def test_too_long_edge_names_edge_and_value():
    with pytest.raises(ValueError, match=r"R2.*150") as err:
        visform_env.parallel_env("paper_single", formation={"edges": [["R2", "R1", 150.0]]})
    assert "formation" in str(err.value)


def test_action_space_seeding_is_per_agent():
    samples = []
    for seed_r2 in (0, 1):
        env = visform_env.parallel_env("paper_triangle")
        env.reset(seed=0)
        env.action_space("R3").seed(42)
        env.action_space("R2").seed(seed_r2)
        samples.append(env.action_space("R3").sample())
    np.testing.assert_array_equal(samples[0], samples[1])



def test_the_slow_tier_names_bundled_scenarios():
    """``LONG`` names scenarios that exist: a renamed one would silently enter the fast tier."""
    assert LONG <= set(SCENARIOS), LONG - set(SCENARIOS)
