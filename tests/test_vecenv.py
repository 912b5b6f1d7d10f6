"""``visform.train.vecenv``: the SB3 ``VecEnv`` over the batched env (slot ``b * F + f``); and the
speed bench's per-env path over PettingZoo envs and timing wrapper (``visform.train.bench.vecenv``),
checked against it."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import VecEnv, VecNormalize  # noqa: E402

from visform.safety.shield import BatchedSafetyShield  # noqa: E402
from visform.train.bench.vecenv import PettingZooVecEnv, TimedVecEnv  # noqa: E402
from visform.train.vecenv import FormationVecEnv  # noqa: E402
from visform_env.batched import BatchedFormationEnv  # noqa: E402
from visform_env.core import OBS_DIM  # noqa: E402
from visform_env.scenario import load_scenario  # noqa: E402

# random initial poses, so a new episode's first observation differs from the last one's
RANDOM = ("initial.random=true",)


@pytest.fixture(scope="module")
def single():
    return load_scenario("paper_single", RANDOM)


@pytest.fixture(scope="module")
def triangle():
    return load_scenario("paper_triangle", RANDOM)


@pytest.fixture(scope="module")
def triangle5():
    """Episodes of exactly 5 steps (truncated by the time limit)."""
    return load_scenario("paper_triangle", RANDOM + ("episode.max_cycles=5",))


def _actions(rng, n: int, steps: int, scale: float = 1.2) -> np.ndarray:
    """SB3-like actions: float32, partly outside [-1, 1] (a Gaussian policy's samples)."""
    return rng.uniform(-scale, scale, size=(steps, n, 2)).astype(np.float32)


def _rollout(venv, actions):
    out = [venv.reset().copy()]
    rewards, dones, applied = [], [], []
    for a in actions:
        obs, rew, done, infos = venv.step(a)
        out.append(obs.copy())
        rewards.append(rew.copy())
        dones.append(done.copy())
        applied.append(np.stack([i["applied_action"] for i in infos]))
    return np.stack(out), np.stack(rewards), np.stack(dones), np.stack(applied)


# ----------------------------------------------------------------------------- basic contract


@pytest.mark.parametrize("shield", [False, True], ids=["bare", "shield"])
def test_reset_and_step_contract(triangle, shield):
    copies = 3
    venv = FormationVecEnv(triangle, copies, shield=shield, seed=0)
    F = venv.followers
    assert isinstance(venv, VecEnv)
    assert F == 2 and venv.num_envs == copies * F
    assert venv.observation_space.shape == (OBS_DIM,)
    assert venv.action_space.shape == (2,)
    obs = venv.reset()
    assert obs.shape == (copies * F, OBS_DIM) and obs.dtype == np.float32
    assert all(venv.observation_space.contains(o) for o in obs)
    rng = np.random.default_rng(1)
    for a in _actions(rng, venv.num_envs, 4):
        obs, rew, done, infos = venv.step(a)
        assert obs.shape == (venv.num_envs, OBS_DIM) and obs.dtype == np.float32
        assert all(venv.observation_space.contains(o) for o in obs)
        assert rew.shape == (venv.num_envs,) and rew.dtype == np.float32
        assert np.isfinite(rew).all()
        assert done.shape == (venv.num_envs,) and done.dtype == np.bool_
        assert isinstance(infos, list) and len(infos) == venv.num_envs
        assert all(isinstance(i, dict) for i in infos)
        for i in infos:
            assert i["applied_action"].shape == (2,)
            assert isinstance(i["violation"], bool)
            assert isinstance(i["cost"], int) and 0 <= i["cost"] <= 2


def test_slots_are_copy_major(triangle):
    """Slot ``b * F + f`` is follower ``f`` of copy ``b``: the batched env's observation
    ``(B, F, OBS_DIM)`` flattened."""
    venv = FormationVecEnv(triangle, 3, seed=4)
    twin = BatchedFormationEnv(triangle, 3, autoreset=True)
    obs = venv.reset()
    ref, _ = twin.reset(seed=4)
    np.testing.assert_array_equal(obs, ref.reshape(-1, OBS_DIM))
    a = _actions(np.random.default_rng(0), venv.num_envs, 1, scale=1.0)[0]
    obs, rew, _, infos = venv.step(a)
    ref, ref_rew, _, _, ref_info = twin.step(a.reshape(3, 2, 2))
    assert [i["cost"] for i in infos] == ref_info["cost"].reshape(-1).tolist()
    np.testing.assert_array_equal(obs, ref.reshape(-1, OBS_DIM))
    np.testing.assert_array_equal(rew, ref_rew.reshape(-1).astype(np.float32))


def test_applied_action_is_the_shields_action(triangle):
    copies = 2
    venv = FormationVecEnv(triangle, copies, shield=True, seed=3)
    twin = BatchedSafetyShield(BatchedFormationEnv(triangle, copies, autoreset=True))
    venv.reset()
    twin.reset(seed=3)
    rng = np.random.default_rng(2)
    corrected = 0
    for a in _actions(rng, venv.num_envs, 20):
        _, _, _, infos = venv.step(a)
        proposed = np.clip(a, -1, 1).reshape(copies, 2, 2)
        _, _, _, _, info = twin.step(proposed)
        applied = np.stack([i["applied_action"] for i in infos])
        np.testing.assert_array_equal(applied, info["shield"].action.reshape(-1, 2))
        assert np.all(np.abs(applied) <= 1.0)
        corrected += int(np.any(np.abs(applied - proposed.reshape(-1, 2)) > 1e-6))
    assert corrected > 0, "random actions should make the shield step in at least once"


def test_without_shield_applied_is_the_clipped_proposal(triangle):
    venv = FormationVecEnv(triangle, 2, shield=False, seed=3)
    venv.reset()
    rng = np.random.default_rng(5)
    for a in _actions(rng, venv.num_envs, 5, scale=2.0):
        _, _, _, infos = venv.step(a)
        applied = np.stack([i["applied_action"] for i in infos])
        np.testing.assert_array_equal(applied, np.clip(a, -1.0, 1.0))


def test_shield_penalty_is_subtracted_from_the_reward(triangle):
    w = 0.5
    pen = FormationVecEnv(triangle, 2, shield=True, shield_penalty=w, seed=1)
    free = FormationVecEnv(triangle, 2, shield=True, shield_penalty=0.0, seed=1)
    pen.reset()
    free.reset()
    for a in _actions(np.random.default_rng(8), pen.num_envs, 10):
        _, r1, _, infos = pen.step(a)
        _, r0, _, _ = free.step(a)
        applied = np.stack([i["applied_action"] for i in infos]).astype(np.float64)
        expected = r0 - w * np.linalg.norm(applied - np.clip(a, -1, 1), axis=-1)
        np.testing.assert_allclose(r1, expected, atol=1e-5)


def test_negative_shield_penalty_is_refused(triangle):
    with pytest.raises(ValueError, match="shield_penalty"):
        FormationVecEnv(triangle, 1, shield=True, shield_penalty=-0.1)


def test_step_wait_without_step_async_is_refused(triangle):
    venv = FormationVecEnv(triangle, 1, seed=0)
    venv.reset()
    with pytest.raises(RuntimeError, match="step_async"):
        venv.step_wait()


# ----------------------------------------------------------------------------- truncation


def test_time_limit_truncates_every_slot_of_a_copy(triangle5):
    copies = 2
    venv = FormationVecEnv(triangle5, copies, seed=11)
    twin = BatchedFormationEnv(triangle5, copies, autoreset=False)  # the same episodes, by hand
    venv.reset()
    twin.reset(seed=11)
    acts = _actions(np.random.default_rng(3), venv.num_envs, 5, scale=1.0)
    for k, a in enumerate(acts, start=1):
        obs, rew, done, infos = venv.step(a)
        last, _, term, trunc, _ = twin.step(a.reshape(copies, 2, 2))
        if k < 5:
            assert not done.any()
            assert all("terminal_observation" not in i for i in infos)
            assert not trunc.any()
    assert done.all()
    assert trunc.all() and not term.any()
    first, _ = twin.reset()  # no seed: each copy's own generator, as the autoreset does
    last, first = last.reshape(-1, OBS_DIM), first.reshape(-1, OBS_DIM)
    for i, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        np.testing.assert_array_equal(info["terminal_observation"], last[i])
        assert info["episode"]["l"] == 5
    # the returned observation is the new episode's first, not the old one's last
    np.testing.assert_array_equal(obs, first)
    assert not np.array_equal(obs, last)
    assert all(venv.observation_space.contains(o) for o in obs)


def test_episode_info_reports_return_and_length(triangle5):
    venv = FormationVecEnv(triangle5, 2, seed=2)
    venv.reset()
    total = np.zeros(venv.num_envs)
    for a in _actions(np.random.default_rng(0), venv.num_envs, 5):
        _, rew, done, infos = venv.step(a)
        total += rew
    assert done.all()
    for i, info in enumerate(infos):
        assert info["episode"]["l"] == 5
        assert info["episode"]["r"] == pytest.approx(total[i], abs=1e-4)
    # and the counters restart with the new episode
    _, rew, done, infos = venv.step(np.zeros((venv.num_envs, 2), np.float32))
    assert not done.any() and all("episode" not in i for i in infos)


# ----------------------------------------------------------------------------- seeding


def test_same_seed_same_rollout(triangle5):
    acts = _actions(np.random.default_rng(7), 4, 12)
    a = _rollout(FormationVecEnv(triangle5, 2, shield=True, seed=5), acts)
    b = _rollout(FormationVecEnv(triangle5, 2, shield=True, seed=5), acts)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_seed_method_applies_to_the_next_reset(triangle5):
    acts = _actions(np.random.default_rng(7), 4, 8)
    venv = FormationVecEnv(triangle5, 2, seed=None)
    seeds = venv.seed(9)
    assert seeds == [9, 10, 11, 12]
    first = _rollout(venv, acts)
    venv.seed(9)
    again = _rollout(venv, acts)
    other = _rollout(FormationVecEnv(triangle5, 2, seed=9), acts)
    for x, y, z in zip(first, again, other, strict=True):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)
    different = _rollout(FormationVecEnv(triangle5, 2, seed=10), acts)
    assert not np.array_equal(first[0], different[0])


def test_a_seed_applies_once(triangle):
    venv = FormationVecEnv(triangle, 2, seed=1)
    o1 = venv.reset()
    o2 = venv.reset()  # no new seed: the generators go on, so new random initial poses
    assert not np.array_equal(o1, o2)


# ----------------------------------------------------------------------------- SB3 API


@pytest.mark.training
@pytest.mark.parametrize("normalize", [False, True], ids=["raw", "vecnormalize"])
def test_sb3_ppo_learns_on_it(single, normalize):
    venv = FormationVecEnv(single, 2, shield=True, seed=0)
    env = VecNormalize(venv) if normalize else venv
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, device="cpu", seed=0)
    model.learn(64)
    assert model.num_timesteps == 64


@pytest.mark.training
def test_sb3_ppo_learns_on_the_per_env_path(single):
    venv = PettingZooVecEnv(single, 2, shield=True, seed=0)
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=32, n_epochs=1, device="cpu", seed=0)
    model.learn(64)
    assert model.num_timesteps == 64


def test_get_attr_and_unsupported_methods(triangle):
    venv = FormationVecEnv(triangle, 2)
    assert venv.get_attr("render_mode") == [None] * venv.num_envs
    assert venv.get_attr("num_envs", indices=[0, 1]) == [2, 2]
    assert venv.env_is_wrapped(object) == [False] * venv.num_envs
    with pytest.raises(AttributeError):
        venv.set_attr("x", 1)
    with pytest.raises(AttributeError):
        venv.env_method("reset")


# ----------------------------------------------------------------------------- the per-env path


@pytest.mark.parametrize("shield", [False, True], ids=["bare", "shield"])
def test_per_env_path_matches_the_batched_one(triangle5, shield):
    """Same physics, same seeds, same actions: the same observations, rewards, dones, applied
    actions and terminal observations, across the automatic resets too."""
    copies = 3
    batched = FormationVecEnv(triangle5, copies, shield=shield, seed=7)
    per_env = PettingZooVecEnv(triangle5, copies, shield=shield, seed=7)
    assert per_env.num_envs == batched.num_envs
    assert per_env.observation_space.shape == batched.observation_space.shape
    np.testing.assert_allclose(per_env.reset(), batched.reset(), atol=1e-6)
    rng = np.random.default_rng(0)
    for a in _actions(rng, batched.num_envs, 12):  # 12 steps: two resets of 5-step episodes
        ob, rb, db, ib = batched.step(a)
        op, rp, dp, ip = per_env.step(a)
        np.testing.assert_allclose(op, ob, atol=1e-6)
        np.testing.assert_allclose(rp, rb, atol=1e-6)
        np.testing.assert_array_equal(dp, db)
        for x, y in zip(ib, ip, strict=True):
            np.testing.assert_allclose(y["applied_action"], x["applied_action"], atol=1e-6)
            assert y["violation"] == x["violation"]
            assert ("terminal_observation" in y) == ("terminal_observation" in x)
            if "terminal_observation" in x:
                np.testing.assert_allclose(
                    y["terminal_observation"], x["terminal_observation"], atol=1e-6
                )
                assert y["TimeLimit.truncated"] == x["TimeLimit.truncated"]


def test_per_env_path_reports_finished_episodes(triangle5):
    venv = PettingZooVecEnv(triangle5, 2, seed=0)
    venv.reset()
    for a in _actions(np.random.default_rng(0), venv.num_envs, 5):
        _, _, done, infos = venv.step(a)
    assert done.all()
    assert all(i["episode"]["l"] == 5 for i in infos)


# ----------------------------------------------------------------------------- pickling


def _continue_after_pickle(cfg, shield: bool, steps: int = 30):
    venv = FormationVecEnv(cfg, 2, shield=shield, seed=0)
    venv.reset()
    rng = np.random.default_rng(1)
    for a in _actions(rng, venv.num_envs, 7):
        venv.step(a)
    copy = pickle.loads(pickle.dumps(venv))
    worst = 0.0
    for a in _actions(rng, venv.num_envs, steps):
        o1, r1, d1, _ = venv.step(a)
        o2, r2, d2, _ = copy.step(a)
        np.testing.assert_array_equal(d1, d2)
        worst = max(worst, float(np.abs(o1 - o2).max()), float(np.abs(r1 - r2).max()))
    return worst


def test_pickled_env_continues_identically_without_shield(triangle5):
    """``visform.train.ppo`` checkpoints the env by pickling it (``env.pkl``)."""
    assert _continue_after_pickle(triangle5, shield=False) == 0.0


def test_pickled_env_continues_identically_with_shield(triangle5):
    assert _continue_after_pickle(triangle5, shield=True) == 0.0


# ----------------------------------------------------------------------------- timing


def test_timed_vecenv_accumulates_env_time(single):
    venv = TimedVecEnv(FormationVecEnv(single, 2, shield=True, seed=0))
    assert venv.env_time == 0.0
    obs = venv.reset()
    after_reset = venv.env_time
    assert after_reset > 0.0
    assert obs.shape == (2, OBS_DIM)
    for _ in range(3):
        obs, rew, done, infos = venv.step(np.zeros((2, 2), np.float32))
    assert venv.env_time > after_reset
    assert rew.shape == (2,) and len(infos) == 2
    assert venv.num_envs == 2


def test_late_weight_adds_the_error_term_in_the_last_window(triangle5):
    """``late=(w, window)``: on the steps ending in the episode's last ``window`` seconds, ends
    included as in the metric (5 steps of 0.05 s ending at 0.25 s, window 0.1 s: the states at
    0.15, 0.2 and 0.25 s) the reward loses ``w * reward.formation *
    sum_j |e_j|``, the formation errors the env reports; elsewhere it is unchanged."""
    rng = np.random.default_rng(2)
    acts = _actions(rng, 2 * 2, 10)
    plain = FormationVecEnv(triangle5, 2, seed=5)
    late = FormationVecEnv(triangle5, 2, late=(2.0, 0.1), seed=5)
    ref = BatchedFormationEnv(triangle5, 2, autoreset=True)
    plain.reset(), late.reset(), ref.reset(seed=5)
    for k, a in enumerate(acts):
        _, r0, _, _ = plain.step(a)
        _, r1, _, _ = late.step(a)
        _, _, _, _, info = ref.step(np.clip(a, -1, 1).reshape(2, 2, 2).astype(np.float64))
        err = np.abs(info["formation_error"]).sum(axis=-1).reshape(-1)
        in_window = k % 5 >= 2
        want = 2.0 * triangle5.reward.formation * err if in_window else np.zeros(4)
        np.testing.assert_allclose(r0 - r1, want, rtol=1e-5, atol=1e-6)
        assert in_window == bool(np.any(r0 != r1))


@pytest.mark.parametrize("late, field", [((-1.0, 5.0), "train.late_weight"),
                                         ((1.0, 0.0), "train.late_window")])  # fmt: skip
def test_bad_late_options_are_named(triangle, late, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        FormationVecEnv(triangle, 1, late=late)


def _spied(env: FormationVecEnv, edit):
    """``env`` whose batched env's ``step`` passes its info through ``edit`` first."""
    step = env.env.step

    def spy(actions):
        out = step(actions)
        edit(out[-1])
        return out

    env.env.step = spy
    return env


def test_training_violations_are_counted_in_and_out_of_the_contract(triangle):
    """Two follower-steps end with a leader out of the image (set here, after the step): one
    whose QP was optimal with every row and no broken assumption (within the contract: the
    shield's promise broke, counted as a contract violation) and one whose QP relaxed
    (outside it); both are logged, with the cause of the second."""
    from visform.safety.qp import QPStatus

    def edit(info):
        info["barrier"][0, 0, 0] = -0.5
        info["barrier"][1, 1, 1] = -0.1
        res = info["shield"]
        res.status[0, 0], res.assumption_violated[0, 0] = QPStatus.OPTIMAL, False
        res.status[1, 1] = QPStatus.RELAXED

    env = _spied(FormationVecEnv(triangle, 2, shield=True, seed=0), edit)
    env.reset()
    env.step_async(np.zeros((env.num_envs, 2)))
    env.step_wait()
    assert env.violations == 2 and env.contract_violations == 1
    # paper_triangle's camera has no pixel noise: the promise broken was a certain one
    assert triangle.resolved_contract.pixel_std == 0 and env.exact_contract_violations == 1
    first, second = env.violation_log
    assert first["in_contract"] and first["cause"] is None and first["h"][0] == -0.5
    assert (first["copy"], first["follower"], first["train_step"]) == (0, 0, 0)
    assert not second["in_contract"] and second["cause"] == "relaxed"
    assert second["status"] == "relaxed" and second["scenario"] == triangle.name
    import json

    json.dumps(env.violation_log, allow_nan=False)  # plain JSON, no NaN


def test_with_pixel_noise_an_in_contract_violation_is_not_an_exact_one(triangle):
    """With pixel noise the contract's promise is a probability (docs/contract.md): such a
    violation counts within the contract, not among the exact ones, and its entry says the
    noise bound."""
    from visform_env.scenario import load_scenario as load

    noisy = load(triangle, ["noise.pixel_std=0.3"])

    def edit(info):
        info["barrier"][0, 0, 0] = -0.01
        info["shield"].status[0, 0], info["shield"].assumption_violated[0, 0] = 0, False

    env = _spied(FormationVecEnv(noisy, 1, shield=True, seed=0), edit)
    env.reset()
    env.step_async(np.zeros((env.num_envs, 2)))
    env.step_wait()
    assert env.contract_violations == 1 and env.exact_contract_violations == 0
    assert env.violation_log[0]["pixel_std"] == 0.3


def test_a_broken_assumption_puts_a_violation_out_of_contract(triangle):
    def edit(info):
        info["barrier"][0, 1, 0] = -0.2
        info["shield"].status[0, 1] = 0  # OPTIMAL
        info["shield"].assumption_violated[0, 1] = True

    env = _spied(FormationVecEnv(triangle, 1, shield=True, seed=0), edit)
    env.reset()
    env.step_async(np.zeros((env.num_envs, 2)))
    env.step_wait()
    assert env.violations == 1 and env.contract_violations == 0
    assert env.violation_log[0]["cause"] == "assumption"


def test_unshielded_violations_are_never_in_contract_and_the_log_is_capped(triangle):
    from visform.train.vecenv import VIOLATION_LOG

    env = FormationVecEnv(triangle, 4, shield=False, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(200):  # random actions lose leaders within a few seconds
        env.step_async(rng.uniform(-1, 1, (env.num_envs, 2)))
        env.step_wait()
    assert env.violations > VIOLATION_LOG and env.contract_violations == 0
    assert len(env.violation_log) == VIOLATION_LOG
    assert {e["cause"] for e in env.violation_log} == {"unshielded"}
    steps = [e["train_step"] for e in env.violation_log]
    assert steps == sorted(steps) and all(min(e["h"]) < 0 for e in env.violation_log)
