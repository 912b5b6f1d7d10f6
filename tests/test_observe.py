"""``train.observe``: the follower's own leader-velocity estimate as an observation option, in
training (``VelocityObsVecEnv``) and at evaluation (``VelocityObsPolicy``), the run's
``config.json`` re-applying it on load, and trial keys of runs from before the option."""

from __future__ import annotations

import copy
import json
import shutil

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra.numpy import arrays  # noqa: E402

from visform.baselines.nominal import NominalController  # noqa: E402
from visform.baselines.policy import Policy  # noqa: E402
from visform.baselines.rollout import rollout  # noqa: E402
from visform.safety.estimation import LeaderTracker, decode_observation  # noqa: E402
from visform.train.hparams import TrainConfig  # noqa: E402
from visform.train.observe import (  # noqa: E402
    VEL_BOUND,
    VelocityObserver,
    VelocityObsPolicy,
    bounds,
    observation_dim,
    observe_of,
    velocity_features,
)
from visform.train.ppo import train  # noqa: E402
from visform.train.residual import ResidualPolicy, ResidualVecEnv  # noqa: E402
from visform.train.vecenv import FormationVecEnv, VelocityObsVecEnv  # noqa: E402
from visform_env.core import OBS_DIM  # noqa: E402
from visform_env.scenario import load_scenario  # noqa: E402

SHORT = ("initial.random=true", "episode.duration=1.0", "episode.lost_timeout=100.0")


@pytest.fixture(scope="module")
def triangle():
    return load_scenario("paper_triangle", SHORT)


speed = st.floats(-10, 10, allow_nan=False)


@given(arrays(float, (3, 2, 2), elements=speed), arrays(bool, (3, 2)))
def test_features_are_the_scaled_clipped_velocity_and_the_flag(vel, valid):
    f = velocity_features(vel, valid, 1.5).reshape(3, 2, 3)
    for i in range(3):
        for s in range(2):
            want = np.clip(vel[i, s] / 1.5, -VEL_BOUND, VEL_BOUND) if valid[i, s] else (0, 0)
            np.testing.assert_allclose(f[i, s, :2], want, rtol=1e-6, atol=1e-7)  # float32
            assert f[i, s, 2] == valid[i, s]


def _tracker_features(config, obs, tracker):
    """The features an independent tracker gives for env observations ``(B, F, OBS_DIM)``."""
    t = tracker.update(decode_observation(obs, tracker.model))
    return velocity_features(t.vel_body, t.vel_valid, config.robot.v_max)


def test_vecenv_appends_the_trackers_estimate(triangle):
    """Over more than one episode (tracks forgotten at each end), the appended values are an
    independent ``LeaderTracker``'s on the raw observations, the env's part is unchanged,
    and each ended slot's terminal observation carries its own episode's estimate."""
    copies = 2
    env = VelocityObsVecEnv(ResidualVecEnv(FormationVecEnv(triangle, copies, seed=3)))
    ref = FormationVecEnv(triangle, copies, seed=3)
    F = ref.followers
    assert env.observation_space.shape == (observation_dim("velocity"),) == (OBS_DIM + 6,)
    np.testing.assert_array_equal(env.observation_space.low, bounds("velocity")[0])
    tracker = LeaderTracker.from_config(triangle, (copies, F))
    nominal = NominalController(triangle, ["R2", "R3"], num_envs=copies)
    obs, raw = env.reset(), ref.reset()
    ended, valid_seen = 0, False
    for _ in range(int(triangle.episode.steps * 2.5)):
        want = _tracker_features(triangle, raw.reshape(copies, F, -1), tracker)
        np.testing.assert_array_equal(obs[:, :OBS_DIM], raw)
        np.testing.assert_allclose(obs[:, OBS_DIM:], want.reshape(copies * F, -1), atol=1e-6)
        valid_seen |= bool(want[..., 2].any())
        a = nominal.act_batch(raw.reshape(copies, F, -1)).reshape(-1, 2)
        obs, _, done, infos = env.step(np.zeros_like(a))
        raw, _, _, ref_infos = ref.step(a)
        if done.any():
            ended += 1
            last = np.stack([i["terminal_observation"] for i in ref_infos])
            term = _tracker_features(triangle, last.reshape(copies, F, -1), copy.deepcopy(tracker))
            got = np.stack([i["terminal_observation"] for i in infos])
            np.testing.assert_allclose(got[:, OBS_DIM:], term.reshape(copies * F, -1), atol=1e-6)
            tracker.reset(done.reshape(copies, F).any(axis=1))
            nominal.reset(done.reshape(copies, F).any(axis=1))
    assert ended >= 2 and valid_seen


class _Echo(Policy):
    """Records what it is given; stands still."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.seen: list[np.ndarray] = []

    def act_batch(self, obs):
        self.seen.append(np.array(obs))
        return np.zeros(obs.shape[:-1] + (2,), np.float32)


def test_policy_gives_the_learned_part_the_trackers_estimate(triangle):
    made = []

    def factory(env):
        echo = _Echo.for_env(env)
        made.append(VelocityObsPolicy.for_env(env, learned=echo))
        return made[-1]

    rec = rollout(triangle, factory, [5], shield=True)
    seen = made[0].learned.seen
    assert len(seen) == rec.length[0] and seen[0].shape == (1, 2, OBS_DIM + 6)
    tracker = LeaderTracker.from_config(triangle, (1, 2))
    for obs in seen:
        want = _tracker_features(triangle, obs[..., :OBS_DIM], tracker)
        np.testing.assert_allclose(obs[..., OBS_DIM:], want, atol=1e-6)


def test_observer_names_a_misshaped_frame(triangle):
    with pytest.raises(ValueError, match=r"shape \(2, 2, 16\).*\(2, 2\) followers x \(10,\)"):
        VelocityObserver(triangle, (2, 2)).augment(np.zeros((2, 2, 16)))
    with pytest.raises(ValueError, match="train.observe"):
        TrainConfig(observe="speed")


#: A trial of ``visform learned``'s residual_shield sweep (seed 0): its key must not move when
#: an option is added at its default (``TrainConfig.observe``, then issue 29's algorithm and
#: residual options). It moved once on purpose: issue 30 keys a trial by its scenario's
#: contents (the resolved scenario, a file by its bytes' SHA-256), no longer by its path; it
#: was "d39edf45255cde41" before. And once more on purpose: issue 23 left
#: ``shield.follower_leader_accel`` unset by default (the delay's default: 10 m/s^2 without
#: delay, 5.0 from one frame on), so the resolved scenario the key hashes holds null where it
#: held 10.0 and a run trained under the old bound is not resumed as if it were the new one
#: (it was "0ab25f8637e663b6"; the only difference in what is hashed is that one field).
RESIDUAL_SHIELD_SEED0 = "6ea28afdc83dcec3"


def test_keys_of_runs_from_before_the_option_are_unchanged():
    from visform.train.learned import LearnedSpec, sweep_specs
    from visform.train.sweep.run import plan_sweep

    specs = sweep_specs(LearnedSpec(methods=("residual_shield", "residual_shield_velocity")))
    old = plan_sweep(specs["residual_shield"], "unused").trials
    new = plan_sweep(specs["residual_shield_velocity"], "unused").trials
    assert [t.key for t in old if t.seed == 0] == [RESIDUAL_SHIELD_SEED0]
    assert "observe" not in old[0].config.to_dict()  # at its default: not in the key
    assert new[0].config.to_dict()["observe"] == "velocity"
    assert {t.key for t in old}.isdisjoint(t.key for t in new)
    cfg = new[0].config
    assert TrainConfig(**{k: tuple(v) if isinstance(v, list) else v
                          for k, v in cfg.to_dict().items()}) == cfg  # fmt: skip
    assert observe_of({"train": old[0].config.to_dict()}) == "env"


@pytest.fixture(scope="module")
def velocity_run(tmp_path_factory):
    """A tiny residual, velocity-observing run (256 steps)."""
    out = tmp_path_factory.mktemp("obs") / "run"
    cfg = TrainConfig(
        scenario="paper_triangle", sets=SHORT, timesteps=256, copies=2, n_steps=64,
        batch_size=64, n_epochs=1, eval_every=0, eval_episodes=1, checkpoint_every=0,
        policy="residual", observe="velocity",
    )  # fmt: skip
    train(cfg, out, progress_bar=False)
    return out


@pytest.mark.training
def test_a_loaded_velocity_run_reapplies_the_option(velocity_run, triangle):
    from visform.train.policy import LearnedPolicy, load_learned_policy, model_shapes

    assert model_shapes(velocity_run)[0] == (OBS_DIM + 6,)
    assert json.loads((velocity_run / "config.json").read_text())["train"]["observe"] == "velocity"
    factory = load_learned_policy(velocity_run / "model.zip")
    env = type("E", (), {"config": triangle, "possible_agents": ["R2", "R3"], "num_envs": 1})
    policy = factory(env)
    assert isinstance(policy, ResidualPolicy)  # residual outside: the nominal reads the env's
    assert isinstance(policy.learned, VelocityObsPolicy)
    assert isinstance(policy.learned.learned, LearnedPolicy)
    assert policy.learned.learned.obs_rms[0].shape == (OBS_DIM + 6,)
    rec = rollout(triangle, factory, [0], shield=True)
    assert rec.length[0] == triangle.episode.steps


@pytest.mark.training
def test_a_model_whose_run_does_not_say_velocity_is_refused_naming_both_shapes(
    velocity_run, tmp_path
):
    from visform.train.policy import ModelError, load_model

    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(velocity_run / "model.zip", bare / "model.zip")  # no config.json beside it
    # read from the archive before anything is unpickled (or the manifest is asked for)
    with pytest.raises(ModelError, match=r"shape \(16,\) does not fit visform's \(10,\)"):
        load_model(bare / "model.zip")


@pytest.mark.training
def test_benchmark_accepts_a_velocity_model(velocity_run):
    from visform.train.benchmark import BenchmarkSpec
    from visform.train.benchmark.plan import plan_benchmark

    spec = BenchmarkSpec(scenarios=("paper_triangle",), policies=(str(velocity_run),),
                         episodes=1, sweeps=("none",))  # fmt: skip
    assert len(plan_benchmark(spec).cells) == 1
