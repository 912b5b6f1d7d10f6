"""The batched env: B seeded copies reproduce B single PettingZoo envs step for step."""

from __future__ import annotations

import math

import numpy as np
import pytest

import visform_env
from visform.safety.shield import BatchedSafetyShield, SafetyShield, with_shield
from visform_env.batched import BatchedFormationEnv
from visform_env.core import OBS_DIM

NOISE = {"pixel_std": 1.0, "dropout": 0.1}
TOL = 1e-12
CASES = {
    "paper_triangle": {},
    "random_triangle_noisy": {"noise": NOISE},
}
SCENARIO_OF = {"paper_triangle": "paper_triangle", "random_triangle_noisy": "random_triangle"}


def make_singles(name, seeds, kwargs, shield):
    singles = []
    for _ in seeds:
        env = visform_env.parallel_env(name, **kwargs)
        singles.append(SafetyShield(env) if shield else env)
    return singles


def agents_of(env):
    return env.unwrapped.possible_agents


def compare_reset(obs, info, singles, single_resets, tol=TOL):
    for b, (env, (s_obs, s_info)) in enumerate(zip(singles, single_resets, strict=True)):
        core = env.unwrapped.core
        for i, agent in enumerate(agents_of(env)):
            np.testing.assert_allclose(obs[b, i], s_obs[agent], rtol=0, atol=tol)
            mask = core.slot_mask[i]
            np.testing.assert_allclose(
                info["barrier"][b, i, mask], s_info[agent]["barrier"], rtol=0, atol=tol
            )
            np.testing.assert_array_equal(info["visible"][b, i, mask], s_info[agent]["visible"])
        poses = env.unwrapped.state_.poses[0]
        np.testing.assert_allclose(info["poses"][b], poses, rtol=0, atol=tol)


def compare_step(t, batched_out, singles, single_outs, tol=TOL, shield=False):
    obs, rew, term, trunc, info = batched_out
    for b, (env, (s_obs, s_rew, s_term, s_trunc, s_info)) in enumerate(
        zip(singles, single_outs, strict=True)
    ):
        core = env.unwrapped.core
        where = f"step {t}, copy {b}"
        # a copy that just ended was autoreset: its last observation is in final_observation
        last_obs = info["final_observation"][b] if (term[b] or trunc[b]) else obs[b]
        np.testing.assert_allclose(
            info["poses"][b], env.unwrapped.state_.poses[0], rtol=0, atol=tol, err_msg=where
        )
        for i, agent in enumerate(agents_of(env)):
            mask = core.slot_mask[i]
            assert bool(term[b]) == s_term[agent] and bool(trunc[b]) == s_trunc[agent], where
            np.testing.assert_allclose(last_obs[i], s_obs[agent], rtol=0, atol=tol, err_msg=where)
            assert abs(rew[b, i] - s_rew[agent]) <= tol, (where, rew[b, i], s_rew[agent])
            si = s_info[agent]
            for key in ("barrier", "formation_error"):
                np.testing.assert_allclose(
                    info[key][b, i, mask], si[key], rtol=0, atol=tol, err_msg=f"{where} {key}"
                )
            np.testing.assert_array_equal(info["visible"][b, i, mask], si["visible"], where)
            np.testing.assert_allclose(
                info["poses"][b, core.followers[i]], si["pose"], rtol=0, atol=tol, err_msg=where
            )
            if shield:
                res = info["shield"]
                np.testing.assert_allclose(
                    res.action[b, i], si["action_safe"], rtol=0, atol=tol, err_msg=where
                )
                assert abs(res.delta[b, i] - si["shield_delta"]) <= tol, where
                np.testing.assert_allclose(
                    res.barrier_est[b, i, mask], si["barrier_estimate"], rtol=0, atol=tol
                )


def run_equivalence(case, seeds, *, shield=False, max_cycles=None, tol=TOL, dtype=np.float64):
    name = SCENARIO_OF[case]
    kwargs = dict(CASES[case])
    if max_cycles is not None:
        kwargs["episode"] = {"max_cycles": max_cycles}
    B = len(seeds)
    batched = with_shield(BatchedFormationEnv(name, B, **kwargs), shield)
    singles = make_singles(name, seeds, kwargs, shield)
    obs, info = batched.reset(seed=list(seeds))
    resets = [env.reset(seed=s) for env, s in zip(singles, seeds, strict=True)]
    compare_reset(obs, info, singles, resets, tol)
    F = batched.n_followers
    rng = np.random.default_rng(1234)
    steps = batched.core.max_steps
    for t in range(steps):
        actions = rng.uniform(-1.3, 1.3, (B, F, 2)).astype(dtype)
        out = batched.step(actions)
        single_outs = [
            env.step({a: actions[b, i] for i, a in enumerate(agents_of(env))})
            for b, env in enumerate(singles)
        ]
        compare_step(t, out, singles, single_outs, tol, shield)
        if t < steps - 1:
            assert not out[3].any()
    assert out[3].all()  # the whole episode, to truncation
    assert all(not env.agents for env in singles)
    return batched


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_batched_matches_single_envs_for_a_whole_episode(case):
    batched = run_equivalence(case, seeds=[3, 17, 99])
    assert batched.core.max_steps == visform_env.load_scenario(SCENARIO_OF[case]).episode.steps


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_batched_shield_matches_safety_shield(case):
    run_equivalence(case, seeds=[3, 5, 6, 17, 99], shield=True, max_cycles=150)


def test_batched_matches_single_envs_with_float32_actions():
    run_equivalence("paper_triangle", seeds=[1, 2], max_cycles=50, dtype=np.float32)


def test_int_seed_gives_consecutive_seeds():
    batched = BatchedFormationEnv("random_triangle", 3, noise=NOISE)
    obs, info = batched.reset(seed=40)
    for b in range(3):
        env = visform_env.parallel_env("random_triangle", noise=NOISE)
        s_obs, _ = env.reset(seed=40 + b)
        np.testing.assert_array_equal(obs[b], np.stack([s_obs[a] for a in env.possible_agents]))
        np.testing.assert_array_equal(info["poses"][b], env.state_.poses[0])


def test_shapes_and_dtypes():
    batched = BatchedFormationEnv("paper_triangle", 4)
    obs, info = batched.reset(seed=0)
    assert obs.shape == (4, 2, OBS_DIM) and obs.dtype == np.float32
    assert info["poses"].shape == (4, 3, 3) and info["barrier"].shape == (4, 2, 2)
    assert info["visible"].dtype == bool and info["t"].shape == (4,)
    space = visform_env.parallel_env("paper_triangle").observation_space("R2")
    out = batched.step(np.zeros((4, 2, 2)))
    obs, rew, term, trunc, info = out
    assert rew.shape == (4, 2) and term.shape == trunc.shape == (4,)
    assert term.dtype == trunc.dtype == bool
    assert all(space.contains(o) for o in obs.reshape(-1, OBS_DIM))
    # empty slot (R2's second) reads as zeros everywhere
    assert np.all(info["barrier"][:, 0, 1] == 0) and not info["visible"][:, 0, 1].any()
    np.testing.assert_allclose(info["t"], 0.05)


# ------------------------------------------------------------------ autoreset


def test_partial_autoreset_matches_single_envs_reset_without_seed():
    kwargs = {"episode": {"lost_timeout": 0.15, "max_cycles": 40}, "noise": NOISE}
    seeds = [10, 11, 12, 13]
    B = len(seeds)
    batched = BatchedFormationEnv("random_triangle", B, **kwargs)
    singles = [visform_env.parallel_env("random_triangle", **kwargs) for _ in seeds]
    obs, _ = batched.reset(seed=seeds)
    for b, (env, s) in enumerate(zip(singles, seeds, strict=True)):
        s_obs, _ = env.reset(seed=s)
        np.testing.assert_array_equal(obs[b], np.stack([s_obs[a] for a in env.possible_agents]))
    rng = np.random.default_rng(1)
    partial = ends = 0
    for t in range(120):
        actions = rng.uniform(-1, 1, (B, 2, 2)) * np.array([0.3, 1.0])
        obs, rew, term, trunc, info = batched.step(actions)
        done = term | trunc
        partial += bool(done.any() and not done.all())
        assert ("final_observation" in info) == bool(done.any())
        for b, env in enumerate(singles):
            so, sr, st_, su, si = env.step({a: actions[b, i] for i, a in enumerate(env.agents)})
            assert bool(term[b]) == st_["R2"] and bool(trunc[b]) == su["R2"], (t, b)
            for i, a in enumerate(env.possible_agents):
                assert abs(rew[b, i] - sr[a]) <= TOL
                # infos describe the step's end state, before any reset
                mask = env.core.slot_mask[i]
                np.testing.assert_allclose(info["barrier"][b, i, mask], si[a]["barrier"], atol=TOL)
            last = np.stack([so[a] for a in env.possible_agents])
            if not env.agents:
                ends += 1
                np.testing.assert_array_equal(info["final_observation"][b], last)
                so, _ = env.reset()  # no seed: continue with the env's own generator
                last = np.stack([so[a] for a in env.possible_agents])
            np.testing.assert_array_equal(obs[b], last, err_msg=f"step {t}, copy {b}")
            np.testing.assert_allclose(batched.state.poses[b], env.state_.poses[0], atol=TOL)
    assert partial > 0 and ends > B  # copies ended at different times, some more than once


def test_autoreset_returns_the_new_episode_first_observation():
    batched = BatchedFormationEnv("paper_single", 2, episode={"max_cycles": 3})
    first, _ = batched.reset(seed=0)
    for _ in range(2):
        obs, *_ = batched.step(np.full((2, 1, 2), 0.5))
    obs, _, _, trunc, info = batched.step(np.full((2, 1, 2), 0.5))
    assert trunc.all()
    np.testing.assert_array_equal(obs, first)  # fixed initial pose, no noise
    assert not np.array_equal(info["final_observation"], first)
    np.testing.assert_array_equal(batched.state.steps, 0)
    np.testing.assert_allclose(info["t"], 0.15)  # infos are from before the reset


def test_no_autoreset_stops_after_every_copy_ended():
    batched = BatchedFormationEnv("paper_single", 2, autoreset=False, episode={"max_cycles": 2})
    batched.reset(seed=0)
    batched.step(np.zeros((2, 1, 2)))
    _, _, _, trunc, info = batched.step(np.zeros((2, 1, 2)))
    assert trunc.all() and "final_observation" not in info
    with pytest.raises(RuntimeError, match=r"every copy.*reset\(\)"):
        batched.step(np.zeros((2, 1, 2)))
    batched.reset()
    batched.step(np.zeros((2, 1, 2)))


def test_shield_infos_and_autoreset_run():
    batched = BatchedSafetyShield(
        BatchedFormationEnv("paper_triangle", 2, episode={"max_cycles": 3})
    )
    assert batched.shielded
    batched.reset(seed=0)
    for _ in range(4):
        obs, rew, term, trunc, info = batched.step(np.ones((2, 2, 2)))
        assert info["shield"].action.shape == (2, 2, 2)
        assert np.all(np.abs(info["shield"].action) <= 1)
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
    assert not BatchedFormationEnv("paper_triangle", 2).shielded


def test_shield_options_mapping():
    batched = with_shield(BatchedFormationEnv("paper_triangle", 1), {"cbf_rate": 3.0})
    assert batched.filter.options.cbf_rate == 3.0
    with pytest.raises(visform_env.ConfigError, match="shield.cbf_rate"):
        with_shield(BatchedFormationEnv("paper_triangle", 1), {"cbf_rate": -1.0})


def test_batched_shield_is_a_wrapper_over_the_env():
    env = BatchedFormationEnv("paper_triangle", 3, episode={"max_cycles": 5})
    shielded = BatchedSafetyShield(env, cbf_rate=3.0)
    assert shielded.unwrapped is env and shielded.env is env
    assert shielded.config is env.config and shielded.core is env.core
    assert shielded.num_envs == 3 and shielded.n_followers == 2
    assert shielded.filter.options.cbf_rate == 3.0 and shielded.options is shielded.filter.options
    assert shielded.filter.batch_shape == (3, 2)
    assert with_shield(env, False) is env
    with pytest.raises(AttributeError, match="_obs"):
        shielded._obs_typo  # noqa: B018
    with pytest.raises(AttributeError, match="no_such"):
        shielded.no_such  # noqa: B018


def test_batched_shield_bad_input():
    env = BatchedFormationEnv("paper_triangle", 2)
    with pytest.raises(TypeError, match="BatchedFormationEnv"):
        BatchedSafetyShield(visform_env.parallel_env("paper_triangle"))
    with pytest.raises(ValueError, match=r"unknown option.*'gama'") as exc:
        BatchedSafetyShield(env, gama=1.0)
    assert "cbf_rate" in str(exc.value)
    with pytest.raises(TypeError, match="shield"):
        with_shield(env, "yes")
    shielded = BatchedSafetyShield(env)
    with pytest.raises(RuntimeError, match="before reset"):
        shielded.step(np.zeros((2, 2, 2)))
    shielded.reset(seed=0)
    with pytest.raises(ValueError, match=r"expected shape \(2, 2, 2\)"):
        shielded.step(np.zeros((2, 1, 2)))
    bad = np.zeros((2, 2, 2))
    bad[1, 0, 1] = np.nan
    with pytest.raises(ValueError, match="copy 1, agent R2"):
        shielded.step(bad)


# ------------------------------------------------------------------ bad input


@pytest.fixture
def triangle():
    env = BatchedFormationEnv("paper_triangle", 3)
    env.reset(seed=0)
    return env


@pytest.mark.parametrize(
    ("where", "value"), [((1, 1, 0), math.nan), ((2, 0, 1), math.inf), ((0, 1, 1), -math.inf)]
)
def test_non_finite_action_names_copy_and_agent(triangle, where, value):
    actions = np.zeros((3, 2, 2))
    actions[where] = value
    poses = triangle.state.poses.copy()
    b, f, _ = where
    agent = triangle.possible_agents[f]
    with pytest.raises(ValueError, match=f"non-finite.*copy {b}, agent {agent}"):
        triangle.step(actions)
    np.testing.assert_array_equal(triangle.state.poses, poses)  # nothing applied
    triangle.step(np.zeros((3, 2, 2)))


@pytest.mark.parametrize("shape", [(3, 2), (2, 2, 2), (3, 3, 2), (3, 2, 3), (6, 2), ()])
def test_wrong_action_shape(triangle, shape):
    with pytest.raises(ValueError, match=r"expected shape \(3, 2, 2\)"):
        triangle.step(np.zeros(shape))


@pytest.mark.parametrize(
    "actions",
    [np.full((3, 2, 2), "a"), np.zeros((3, 2, 2), dtype=object), np.zeros((3, 2, 2), complex)],
)
def test_wrong_action_dtype(triangle, actions):
    with pytest.raises(ValueError, match="real numbers"):
        triangle.step(actions)


def test_out_of_range_actions_clipped(triangle):
    triangle.step(np.full((3, 2, 2), 7.0))
    robot = triangle.config.robot
    np.testing.assert_array_equal(triangle.state.u_last, np.broadcast_to(robot.upper, (3, 2, 2)))


def test_step_before_reset():
    env = BatchedFormationEnv("paper_single", 2)
    with pytest.raises(RuntimeError, match=r"before reset\(\)"):
        env.step(np.zeros((2, 1, 2)))


@pytest.mark.parametrize("n", [0, -1, 2.5, "2", None])
def test_bad_num_envs(n):
    with pytest.raises(ValueError, match="num_envs"):
        BatchedFormationEnv("paper_single", n)


def test_wrong_number_of_seeds():
    env = BatchedFormationEnv("paper_single", 3)
    with pytest.raises(ValueError, match="2 seeds for 3 copies"):
        env.reset(seed=[1, 2])


def test_overrides_reach_batched_config():
    env = BatchedFormationEnv(
        "paper_single", 2, overrides={"leader.speed": 1.2}, camera={"fov_deg": 50.0}
    )
    assert env.config.leader.speed == 1.2 and env.config.camera.fov_deg == 50.0


def test_numpy_integer_seed():
    env = BatchedFormationEnv("random_triangle", 2)
    obs, _ = env.reset(seed=np.int64(3))
    ref, _ = BatchedFormationEnv("random_triangle", 2).reset(seed=3)
    np.testing.assert_array_equal(obs, ref)


def test_a_non_finite_action_from_the_filter_stops_before_the_physics(monkeypatch):
    """The batched shield hands the filter's actions to the physics without the env's own
    check (the caller's were checked): a non-finite one, which would be a filter bug, is an
    error naming the copy and the follower instead of a NaN pose."""
    import dataclasses

    env = with_shield(BatchedFormationEnv("paper_triangle", 3), True)
    env.reset(seed=0)
    real = env.filter.filter

    def broken(*args):
        res = real(*args)
        action = res.action.copy()
        action[2, 1, 0] = np.nan
        return dataclasses.replace(res, action=action)

    monkeypatch.setattr(env.filter, "filter", broken)
    before = env.env.unwrapped.state.poses.copy()
    with pytest.raises(RuntimeError, match=r"non-finite action .* copy 2, follower R3"):
        env.step(np.zeros((3, 2, 2)))
    np.testing.assert_array_equal(env.env.unwrapped.state.poses, before)


@pytest.mark.parametrize("autoreset", [True, False])
@pytest.mark.parametrize("shield", [False, True])
def test_get_state_set_state_continues_bit_for_bit(shield, autoreset):
    """A snapshot taken mid-run, restored after the run went on (across automatic resets, or
    copies that ended and froze), gives the same future: observations, rewards, flags, infos
    and the global state, bit for bit; with the shield its tracks and contract state too."""

    env = with_shield(
        BatchedFormationEnv(
            "paper_triangle", 8, autoreset=autoreset, noise={"pixel_std": 1.0},
            episode={"max_cycles": 15},
        ),
        shield,
    )  # fmt: skip
    env.reset(seed=[3 * b for b in range(8)])
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (40, 8, 2, 2))
    for a in acts[:10]:
        env.step(a)
    snap = env.get_state()

    def future():
        out = []
        for a in acts[10:]:
            if not autoreset and env.unwrapped.episode_flags()[1].all():
                break
            obs, rew, term, trunc, info = env.step(a)
            out.append((obs.copy(), rew.copy(), term.copy(), trunc.copy(),
                        info["barrier"].copy(), env.unwrapped.global_state()))  # fmt: skip
        return out

    first = future()
    env.set_state(snap)
    again = future()
    assert len(first) == len(again) and len(first) >= 5  # the run crossed ends at step 15
    for x, y in zip(first, again, strict=True):
        for p, q in zip(x, y, strict=True):
            np.testing.assert_array_equal(p, q)
    with pytest.raises(TypeError, match="set_state: expected"):
        env.set_state(object())


def test_set_state_refuses_another_batch_or_scenario():
    env = BatchedFormationEnv("paper_triangle", 4)
    env.reset(seed=0)
    for other in (BatchedFormationEnv("paper_triangle", 2), BatchedFormationEnv("paper_single", 4)):
        other.reset(seed=0)
        with pytest.raises(ValueError, match="copies of"):
            env.set_state(other.get_state())
    delayed = BatchedFormationEnv("paper_triangle", 4, noise={"delay_frames": 2})
    delayed.reset(seed=0)
    with pytest.raises(ValueError, match="pixel_hist"):
        env.set_state(delayed.get_state())


def test_global_state_matches_the_pettingzoo_envs():
    env = BatchedFormationEnv("paper_triangle", 3)
    env.reset(seed=5)
    rng = np.random.default_rng(1)
    pz = visform_env.parallel_env("paper_triangle")
    pz.reset(seed=6)  # copy 1 is seeded 5 + 1
    assert env.global_state().shape == (3, env.state_dim)
    for _ in range(5):
        a = rng.uniform(-1, 1, (3, 2, 2))
        env.step(a)
        pz.step({"R2": a[1, 0], "R3": a[1, 1]})
        np.testing.assert_array_equal(env.global_state()[1], pz.state())


@pytest.mark.parametrize("shield", [False, True])
def test_reset_mask_resets_only_those_copies(shield):
    env = with_shield(BatchedFormationEnv("paper_triangle", 3, autoreset=False), shield)
    env.reset(seed=0)
    for _ in range(4):
        env.step(np.zeros((3, 2, 2)))
    before = env.unwrapped.state.poses.copy()
    obs, info = env.reset(mask=np.array([False, True, False]))
    assert env.unwrapped.state.steps.tolist() == [4, 0, 4]
    np.testing.assert_array_equal(env.unwrapped.state.poses[[0, 2]], before[[0, 2]])
    assert obs.shape == (3, 2, OBS_DIM) and info["cost"].shape == (3, 2)
    with pytest.raises(ValueError, match="a seed or a mask, not both"):
        env.reset(seed=1, mask=np.ones(3, bool))
    with pytest.raises(ValueError, match=r"mask must be a bool array of shape \(3,\)"):
        env.reset(mask=np.ones(2, bool))
