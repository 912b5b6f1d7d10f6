"""``visform.train.residual``: the applied action is the nominal controller's plus the policy's, in
training (``ResidualVecEnv``) and at evaluation (``ResidualPolicy``), and a residual run is
loaded back as one."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra.numpy import arrays  # noqa: E402

from visform.baselines.nominal import NominalController  # noqa: E402
from visform.baselines.policy import Policy  # noqa: E402
from visform.baselines.rollout import episode_metrics, rollout  # noqa: E402
from visform.train.ppo import TrainConfig, train  # noqa: E402
from visform.train.residual import (  # noqa: E402
    ResidualPolicy,
    ResidualVecEnv,
    learned_shield_penalty,
    residual_action,
    residual_factory,
)
from visform.train.vecenv import FormationVecEnv  # noqa: E402
from visform_env.scenario import load_scenario  # noqa: E402

SHORT = ("initial.random=true", "episode.duration=1.0", "episode.lost_timeout=100.0")


@pytest.fixture(scope="module")
def triangle():
    return load_scenario("paper_triangle", SHORT)


unit = st.floats(-3, 3, allow_nan=False)


@given(arrays(float, (5, 2), elements=unit), arrays(float, (5, 2), elements=unit))
def test_residual_action_is_the_clipped_sum(nominal, correction):
    a = residual_action(nominal, correction)
    np.testing.assert_array_equal(a, np.clip(nominal + correction, -1, 1))
    assert np.all(np.abs(a) <= 1)


class _Zero(Policy):
    """A learned part that adds nothing."""

    def act_batch(self, obs):
        return np.zeros(obs.shape[:-1] + (2,), np.float32)


@pytest.mark.parametrize("shield", [False, True])
def test_zero_correction_applies_the_nominal_controller(triangle, shield):
    """ResidualVecEnv with a zero policy output steps exactly like the nominal controller
    driving the same env, episode ends (tracker resets) included."""
    copies = 3
    res = ResidualVecEnv(FormationVecEnv(triangle, copies, shield=shield, seed=4))
    ref = FormationVecEnv(triangle, copies, shield=shield, seed=4)
    nominal = NominalController(triangle, ["R2", "R3"], num_envs=copies)
    obs_r, obs_n = res.reset(), ref.reset()
    F = ref.followers
    ended_once = False
    for _ in range(int(triangle.episode.steps * 1.5)):
        a = nominal.act_batch(obs_n.reshape(copies, F, -1)).reshape(-1, 2)
        obs_n, rew_n, done_n, info_n = ref.step(a)
        obs_r, rew_r, done_r, info_r = res.step(np.zeros((copies * F, 2)))
        np.testing.assert_array_equal(obs_r, obs_n)
        np.testing.assert_array_equal(rew_r, rew_n)
        for x, y in zip(info_r, info_n, strict=True):
            np.testing.assert_array_equal(x["applied_action"], y["applied_action"])
        if done_n.any():
            ended_once = True
            nominal.reset(done_n.reshape(copies, F).any(axis=1))
    assert ended_once


def test_residual_policy_with_zero_correction_is_the_nominal_controller(triangle):
    seeds = [0, 1]
    nominal = rollout(triangle, NominalController.for_env, seeds, shield=True)
    residual = rollout(
        triangle, lambda env: ResidualPolicy.for_env(env, learned=_Zero.for_env(env)), seeds,
        shield=True,
    )  # fmt: skip
    for b in range(len(seeds)):
        a, r = episode_metrics(nominal, b), episode_metrics(residual, b)
        for key in ("final_formation_error", "rms_formation_error", "return", "episode_cost"):
            assert a[key] == r[key], key


def test_a_correction_moves_the_action(triangle):
    """A constant correction shifts the applied action by it (before clipping)."""
    res = ResidualVecEnv(FormationVecEnv(triangle, 1, seed=0))
    obs = res.reset()
    nominal = NominalController(triangle, ["R2", "R3"], num_envs=1)
    expected = nominal.act_batch(obs.reshape(1, 2, -1)).reshape(-1, 2)
    _, _, _, infos = res.step(np.full((2, 2), 0.25))
    applied = np.stack([i["applied_action"] for i in infos])
    np.testing.assert_allclose(applied, np.clip(expected + 0.25, -1, 1), atol=1e-6)


def test_bad_residual_options_are_named():
    with pytest.raises(ValueError, match="train.policy"):
        TrainConfig(policy="resid")
    for bad in (1.01, -0.5, float("nan"), True):
        msg = r"^train\.residual_scale: expected a number in \[0, 1\]"
        with pytest.raises(ValueError, match=msg):
            TrainConfig(policy="residual", residual_scale=bad)
        with pytest.raises(ValueError, match=r"^train\.residual_scale"):
            residual_factory(lambda env: None, bad)
    with pytest.raises(ValueError, match=r"^train\.shield_penalty_on='learned' needs"):
        TrainConfig(shield_penalty_on="learned")


@given(arrays(float, (5, 2), elements=unit), arrays(float, (5, 2), elements=st.floats(-1, 1)),
       st.floats(0, 1))  # fmt: skip
def test_the_scale_bounds_the_correction(nominal, correction, scale):
    nominal = np.clip(nominal, -1, 1)
    a = residual_action(nominal, correction, scale)
    assert np.all(np.abs(a - nominal) <= scale * np.abs(correction) + 1e-12)
    np.testing.assert_array_equal(residual_action(nominal, correction, 0.0), nominal)


@given(arrays(float, (6, 2), elements=unit), arrays(float, (6, 2), elements=unit),
       arrays(float, (6, 2), elements=unit))  # fmt: skip
def test_the_learned_penalty_charges_only_what_the_correction_added(safe, applied, nominal):
    p = learned_shield_penalty(safe, applied, nominal)
    assert np.all(p >= 0)
    # no correction, no charge, however much the shield corrected the nominal action
    np.testing.assert_array_equal(learned_shield_penalty(safe, nominal, nominal), 0.0)
    # never more than the correction itself (triangle inequality)
    assert np.all(p <= np.linalg.norm(applied - nominal, axis=-1) + 1e-9)


class _Const(Policy):
    def act_batch(self, obs):
        return np.full(obs.shape[:-1] + (2,), 0.5, np.float32)


def test_scale_regulariser_and_learned_penalty_in_the_reward(triangle):
    """The same seeded steps: scale s moves the applied action by s c; the regulariser
    subtracts exactly l2 ||s c||^2; the learned-part penalty is computed from the step's own
    nominal, applied and shielded actions."""
    c = np.full((2, 2), 0.5)

    def run(**kw):
        env = ResidualVecEnv(FormationVecEnv(triangle, 1, shield=True, seed=3), **kw)
        obs = env.reset()
        nominal = NominalController(triangle, ["R2", "R3"], num_envs=1)
        nom = nominal.act_batch(obs.reshape(1, 2, -1)).reshape(-1, 2)
        _, rew, _, infos = env.step(c)
        return nom, rew, np.stack([i["applied_action"] for i in infos])

    nom, r0, _ = run(scale=0.3)
    _, r1, _ = run(scale=0.3, l2=2.0)
    np.testing.assert_allclose(r0 - r1, 2.0 * np.sum((0.3 * c) ** 2, axis=-1), rtol=1e-5)
    _, r2, safe = run(scale=0.3, learned_penalty=0.7)
    applied = residual_action(nom, c, 0.3)
    want = 0.7 * learned_shield_penalty(safe.astype(float), applied, nom)
    np.testing.assert_allclose(r0 - r2, want, rtol=1e-5, atol=1e-6)
    _, _, s0 = run(scale=0.0)
    _, _, ref = run(scale=0.0, l2=1.0)
    np.testing.assert_array_equal(s0, ref)
    policy = ResidualPolicy(triangle, ["R2", "R3"], learned=_Const(triangle, ["R2", "R3"]),
                            scale=0.3)  # fmt: skip
    obs = FormationVecEnv(triangle, 1, seed=3).reset().reshape(1, 2, -1)
    want = residual_action(NominalController(triangle, ["R2", "R3"]).act_batch(obs), 0.5, 0.3)
    np.testing.assert_allclose(policy.act_batch(obs), want, atol=1e-6)


def test_step_before_reset_is_refused(triangle):
    res = ResidualVecEnv(FormationVecEnv(triangle, 1, seed=0))
    with pytest.raises(RuntimeError, match="before reset"):
        res.step(np.zeros((2, 2)))


@pytest.mark.training
def test_a_residual_run_is_loaded_as_residual(tmp_path):
    from visform.train.policy import load_learned_policy

    cfg = TrainConfig(
        scenario="paper_single", sets=SHORT, timesteps=256, copies=4, n_steps=64, batch_size=64,
        n_epochs=1, eval_every=0, eval_episodes=1, checkpoint_every=0, policy="residual",
        residual_scale=0.4,
    )  # fmt: skip
    _, summary = train(cfg, tmp_path / "run", progress_bar=False)
    assert summary["train_violations"] == 0
    factory = load_learned_policy(tmp_path / "run" / "model.zip")
    scen = load_scenario("paper_single", SHORT)
    rec = rollout(scen, factory, [0], shield=True)
    assert rec.length[0] > 0
    policy = factory(type("E", (), {"config": scen, "possible_agents": ["R2"], "num_envs": 1}))
    assert isinstance(policy, ResidualPolicy) and policy.scale == 0.4


def test_the_annealed_scale_ramps_then_holds():
    from visform.train.residual import annealed_scale

    assert annealed_scale(0.0, 0.8, 0.0, 0.0) == 0.8  # off: the final scale throughout
    assert annealed_scale(0.2, 0.8, 0.5, 0.0) == 0.2
    assert annealed_scale(0.2, 0.8, 0.5, 0.25) == pytest.approx(0.5)
    assert annealed_scale(0.2, 0.8, 0.5, 0.5) == pytest.approx(0.8)
    assert annealed_scale(0.2, 0.8, 0.5, 1.0) == 0.8
    assert annealed_scale(1.0, 0.3, 1.0, 0.5) == pytest.approx(0.65)  # down works too


@given(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1), st.floats(0, 1), st.floats(0, 1))
def test_the_annealed_scale_stays_between_its_ends(start, final, anneal, p, q):
    from visform.train.residual import annealed_scale

    s = annealed_scale(start, final, anneal, p)
    assert min(start, final) - 1e-12 <= s <= max(start, final) + 1e-12
    lo, hi = sorted((p, q))  # monotone in progress, toward the final scale
    a, b = annealed_scale(start, final, anneal, lo), annealed_scale(start, final, anneal, hi)
    assert abs(final - b) <= abs(final - a) + 1e-12


def test_bad_anneal_options_are_named():
    for bad in (1.5, -0.1, float("nan"), True):
        with pytest.raises(ValueError, match=r"^train\.residual_scale_start: expected a number "
                                             r"in \[0, 1\]"):  # fmt: skip
            TrainConfig(policy="residual", residual_anneal=0.5, residual_scale_start=bad)
        with pytest.raises(ValueError, match=r"^train\.residual_anneal: expected a number "
                                             r"in \[0, 1\]"):  # fmt: skip
            TrainConfig(policy="residual", residual_anneal=bad)
    with pytest.raises(ValueError, match=r"^train\.residual_anneal > 0 needs train\.policy"):
        TrainConfig(residual_anneal=0.5)
    # at their defaults the fields stay out of config.json (earlier runs keep their keys)
    assert "residual_anneal" not in TrainConfig().to_dict()


def test_a_mixture_sets_the_scale_of_its_groups_and_of_the_next():
    from visform.train.mixture import MixtureVecEnv
    from visform.train.residual import set_residual_scale
    from visform_env.distribution import ScenarioDistribution

    dist = ScenarioDistribution(robots=(3, 4), sets=("episode.max_cycles=3",))
    env = MixtureVecEnv(dist, 2, 1, residual={"scale": 0.1, "l2": 0.5}, seed=0)
    assert set_residual_scale(env, 0.6)
    assert [g.scale for g in env.groups] == [0.6, 0.6]
    env.reset()
    for _ in range(4):  # past an episode's end: the groups are redrawn
        env.step(np.zeros((env.num_envs, 2)))
    assert env.redraws >= 2 and [g.scale for g in env.groups] == [0.6, 0.6]
    assert env.residual == {"scale": 0.6, "l2": 0.5}
    plain = MixtureVecEnv(dist, 2, 1, seed=0)
    with pytest.raises(RuntimeError, match="not residual"):
        set_residual_scale(plain, 0.5)
    assert not set_residual_scale(FormationVecEnv(load_scenario("paper_single"), 1), 0.5)


@pytest.mark.training
def test_an_annealed_run_sets_the_scale_before_each_rollout(tmp_path, monkeypatch):
    """Four rollouts of 256 steps, the scale from 0 to 0.8 over the first half: 0, 0.4, 0.8,
    0.8 at the rollouts' starts; the model is evaluated (and loaded) at 0.8."""
    from visform.train.policy import load_learned_policy

    seen = []
    original = ResidualVecEnv.set_residual_scale

    def spy(self, scale):
        seen.append(scale)
        original(self, scale)

    monkeypatch.setattr(ResidualVecEnv, "set_residual_scale", spy)
    cfg = TrainConfig(
        scenario="paper_single", sets=SHORT, timesteps=1024, copies=4, n_steps=64,
        batch_size=64, n_epochs=1, eval_every=0, eval_episodes=1, checkpoint_every=0,
        policy="residual", residual_scale=0.8, residual_anneal=0.5, residual_scale_start=0.0,
    )  # fmt: skip
    model, _ = train(cfg, tmp_path / "run", progress_bar=False)
    assert seen == pytest.approx([0.0, 0.4, 0.8, 0.8])
    env = model.get_env()
    while not isinstance(env, ResidualVecEnv):  # under VecNormalize, CostShapedVecEnv
        env = env.venv
    assert env.scale == 0.8
    factory = load_learned_policy(tmp_path / "run" / "model.zip")
    scen = load_scenario("paper_single", SHORT)
    policy = factory(type("E", (), {"config": scen, "possible_agents": ["R2"], "num_envs": 1}))
    assert policy.scale == 0.8
