"""``visform.train.lagrangian``: the multiplier's dual ascent, the cost-shaped reward, the callback,
and the penalty and Lagrangian methods through ``visform.train.ppo``."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from visform.train.lagrangian import (  # noqa: E402
    CostShapedVecEnv,
    LagrangianCallback,
    find_cost_env,
    update_multiplier,
)
from visform.train.ppo import TrainConfig, train  # noqa: E402
from visform.train.vecenv import FormationVecEnv  # noqa: E402
from visform_env.scenario import load_scenario  # noqa: E402

SHORT = ("initial.random=true", "episode.duration=1.0", "episode.lost_timeout=100.0")
FAST = (
    "initial.random=true",
    "episode.duration=3.0",
    "episode.lost_timeout=100.0",
    "leader.speed=1.5",
)
pos = st.floats(0, 1e3, allow_nan=False)


@given(lam=pos, cost=pos, limit=pos, lr=st.floats(1e-3, 10))
def test_multiplier_rises_above_the_limit_and_falls_below(lam, cost, limit, lr):
    new = update_multiplier(lam, cost, limit, lr)
    assert new >= 0
    if cost > limit:
        assert new >= lam
        assert new == pytest.approx(lam + lr * (cost - limit))
    elif cost < limit:
        assert new <= lam
        assert new == pytest.approx(max(0.0, lam - lr * (limit - cost)))
    else:
        assert new == lam


def test_multiplier_never_goes_negative():
    assert update_multiplier(0.1, 0.0, 5.0, 1.0) == 0.0


@pytest.mark.parametrize(
    "args, name",
    [
        ((math.nan, 0.0, 0.0, 0.1), "lambda"),
        ((-1.0, 0.0, 0.0, 0.1), "lambda"),
        ((0.0, math.inf, 0.0, 0.1), "episode_cost"),
        ((0.0, -1.0, 0.0, 0.1), "episode_cost"),
        ((0.0, 1.0, -2.0, 0.1), "cost_limit"),
        ((0.0, 1.0, 0.0, -0.1), "lagrangian_lr"),
        ((0.0, True, 0.0, 0.1), "episode_cost"),
        ((0.0, "1", 0.0, 0.1), "episode_cost"),
    ],
)
def test_bad_multiplier_input_names_the_argument(args, name):
    with pytest.raises(ValueError, match=f"^{name}: expected"):
        update_multiplier(*args)


@pytest.mark.parametrize(
    "kw",
    [
        {"method": "cpo"},
        {"cost_limit": -1.0},
        {"lagrangian_lr": math.nan},
        {"cost_penalty": -0.5},
        {"lagrangian_init": math.inf},
    ],  # fmt: skip
)
def test_bad_method_fields_are_named(kw):
    name = next(iter(kw))
    with pytest.raises(ValueError, match=f"^train.{name}: expected"):
        TrainConfig(**kw)


@pytest.fixture(scope="module")
def triangle():
    # a leader too fast to follow with zero actions: leaders leave the image, cost > 0
    return load_scenario("paper_triangle", FAST)


def test_shaped_reward_is_reward_minus_lambda_cost(triangle):
    lam = 0.7
    shaped = CostShapedVecEnv(FormationVecEnv(triangle, 2, seed=3), lam)
    plain = FormationVecEnv(triangle, 2, seed=3)
    shaped.reset(), plain.reset()
    total = np.zeros(shaped.num_envs)
    seen_cost, ended = False, []
    for _ in range(triangle.episode.steps + 3):
        a = np.zeros((shaped.num_envs, 2))
        _, r_s, done, infos = shaped.step(a)
        _, r_p, _, _ = plain.step(a)
        c = np.array([i["cost"] for i in infos], float)
        seen_cost |= bool(c.any())
        np.testing.assert_allclose(r_s, r_p - lam * c, rtol=1e-6)
        total += c
        if done.any():
            ended += total[done].tolist()
            total[done] = 0
    assert seen_cost, "the scenario should lose leaders with zero actions"
    assert shaped.pop_episode_costs() == ended and ended
    assert shaped.pop_episode_costs() == []


class _FakeModel:
    def __init__(self, env):
        self.env, self.logger = env, self
        self.records: dict[str, float] = {}

    def get_env(self):
        return self.env

    def record(self, key, value):
        self.records[key] = value


@pytest.mark.parametrize("cost, limit, direction", [(5.0, 1.0, 1), (0.0, 1.0, -1)])
def test_callback_moves_lambda_with_the_episode_cost(triangle, cost, limit, direction,
                                                     monkeypatch):
    env = CostShapedVecEnv(FormationVecEnv(triangle, 1, seed=0), lam=1.0)
    cb = LagrangianCallback(limit, lr=0.1)
    cb.model = _FakeModel(env)
    ended = iter([[cost, cost]])  # two slots' episodes ended, then none
    monkeypatch.setattr(env, "pop_episode_costs", lambda: next(ended, []))
    cb.on_rollout_end()
    assert np.sign(env.lam - 1.0) == direction
    assert cb.model.records["cost/lambda"] == env.lam
    assert cb.model.records["cost/episode_cost"] == cost
    before = env.lam
    cb.on_rollout_end()  # no episode ended since: no step
    assert env.lam == before


@pytest.mark.training
@pytest.mark.parametrize("method", ["penalty", "lagrangian"])
def test_methods_train_and_report_cost(tmp_path, method):
    cfg = TrainConfig(
        scenario="paper_triangle", sets=FAST, timesteps=1024, copies=4,
        n_steps=32, batch_size=64, n_epochs=1, eval_every=0, eval_episodes=1,
        checkpoint_every=0, shield=False, method=method, cost_limit=0.0, lagrangian_lr=0.5,
        cost_penalty=2.0,
    )  # fmt: skip
    model, summary = train(cfg, tmp_path / "run", progress_bar=False)
    assert summary["train_cost_rate"] > 0  # unshielded, a fast leader: leaders were lost
    lam = find_cost_env(model.get_env()).lam
    assert summary["cost_multiplier"] == lam
    if method == "penalty":
        assert lam == 2.0
    else:  # the constraint (no cost at all) was violated: the multiplier rose from 0
        assert lam > 0
    assert "episode_cost" in summary["final_eval"]
