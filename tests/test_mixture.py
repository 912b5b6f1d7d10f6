"""``visform.train.mixture``: a VecEnv over groups of formations drawn from a distribution, one
shared observation space, redrawn when a group's episode ends; and training on a distribution."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from visform.train.mixture import MixtureVecEnv, group_sizes  # noqa: E402
from visform.train.ppo import TrainConfig, train  # noqa: E402
from visform_env.core import OBS_DIM  # noqa: E402
from visform_env.distribution import ScenarioDistribution  # noqa: E402

BUNDLED = "visform_env/distributions/generalist.toml"


@pytest.fixture(scope="module")
def dist():
    return ScenarioDistribution(robots=(3, 5), sets=("episode.max_cycles=4",))


def test_group_sizes_spread_over_the_range(dist):
    assert group_sizes(dist, 3) == [3, 4, 5]
    assert group_sizes(ScenarioDistribution(), 8) == list(range(3, 11))


def test_slots_are_every_follower_of_every_group(dist):
    env = MixtureVecEnv(dist, 3, 2, seed=0)
    assert env.num_envs == 2 * (2 + 3 + 4)
    assert env.observation_space.shape == (OBS_DIM,)
    obs = env.reset()
    assert obs.shape == (env.num_envs, OBS_DIM)


def test_groups_are_redrawn_when_their_episode_ends_and_seeded(dist):
    def run(seed):
        env = MixtureVecEnv(dist, 3, 2, shield=True, seed=seed)
        env.reset()
        names, out = [], []
        for _ in range(9):  # episodes of 4 steps: two redraws per group
            obs, rew, done, infos = env.step(np.zeros((env.num_envs, 2)))
            out.append(obs.copy())
            names.append(tuple(g.config.to_dict()["leader"]["speed"] for g in env.groups))
        return env, np.stack(out), names

    env, obs, names = run(3)
    assert env.redraws == 6
    assert len(set(names)) == 3  # each end drew new leaders
    assert env.steps == 9 * env.num_envs  # counted across retired groups
    _, obs2, names2 = run(3)
    np.testing.assert_array_equal(obs, obs2)
    assert names == names2


def test_violations_are_counted_across_redraws_with_this_envs_step():
    """Unshielded random actions lose leaders: every group's violations count (the groups
    redrawn included), none within a contract, and each logged step carries the mixture's own
    follower-step count (a multiple of its slots), in order."""
    from visform.train.vecenv import VIOLATION_LOG

    env = MixtureVecEnv(ScenarioDistribution(robots=(3, 4), sets=("episode.max_cycles=40",)),
                        2, 2, seed=0)  # fmt: skip
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(100):
        env.step(rng.uniform(-1, 1, (env.num_envs, 2)))
    assert env.redraws >= 4 and env.violations > VIOLATION_LOG
    assert env.contract_violations == 0 and env.exact_contract_violations == 0
    log = env.violation_log
    assert len(log) == VIOLATION_LOG and all(e["cause"] == "unshielded" for e in log)
    steps = [e["train_step"] for e in log]
    assert steps == sorted(steps) and all(s % env.num_envs == 0 for s in steps)


def test_bad_groups_is_refused(dist):
    with pytest.raises(ValueError, match="groups: expected an integer >= 1"):
        MixtureVecEnv(dist, 0, 1)


@pytest.mark.training
def test_training_on_a_distribution(tmp_path):
    cfg = TrainConfig(
        scenario=BUNDLED, sets=("episode.max_cycles=16",), timesteps=600, copies=1, n_steps=16,
        batch_size=176, n_epochs=1, eval_every=0, eval_episodes=1, checkpoint_every=0, groups=2,
        policy="residual",
    )  # fmt: skip
    model, summary = train(cfg, tmp_path / "run", progress_bar=False)
    assert summary["num_timesteps"] >= 600
    assert summary["train_violations"] == 0
    assert model.get_env().num_envs == 2 + 9  # a 3-robot and a 10-robot formation


def test_a_pickled_mixture_continues_as_the_original(dist):
    """What a checkpoint's env.pkl holds: mid-episode, the copy steps on exactly as the
    original, redraws included."""
    import pickle

    env = MixtureVecEnv(dist, 2, 1, residual=True, seed=1)
    env.reset()
    a = np.full((env.num_envs, 2), 0.1)
    for _ in range(3):
        env.step(a)
    twin = pickle.loads(pickle.dumps(env))
    for _ in range(6):  # past the episode end (4 steps): both redraw the same scenarios
        o1, r1, d1, _ = env.step(a)
        o2, r2, d2, _ = twin.step(a)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)
    assert env.scenarios() == twin.scenarios() and env.redraws == twin.redraws > 0
