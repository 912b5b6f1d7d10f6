"""Bad input that used to end in a traceback or a silent wrong value (issue 12), each case a
test: seeds, ``--hp`` values, far-away formation points, ended copies of the batched env."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

import visform
from visform.train.hparams import MAX_ROLLOUT, MAX_SEED
from visform.train.ppo import TrainConfig, train_config_from
from visform_env.formation import MAX_COORDINATE, Formation, FormationError
from visform_env.scenario import load_scenario

# ----------------------------------------------------------------------------- seeds


@pytest.mark.parametrize("seed", [-1, "abc", 1.5, True, np.float64(2.0), [0]])
def test_reset_with_a_bad_seed_names_it(seed):
    env = visform.parallel_env("paper_single")
    with pytest.raises(ValueError, match=r"seed must be a non-negative integer, got") as exc:
        env.reset(seed=seed)
    assert repr(seed) in str(exc.value)


@pytest.mark.parametrize(
    ("seed", "named"),
    [(-1, "seed"), ("abc", "seed"), (1.5, "seed"), ([0, -3], "seed[1]"), ([0, "x"], "seed[1]")],
)
def test_batched_reset_with_a_bad_seed_names_it(seed, named):
    env = visform.BatchedFormationEnv("paper_single", 2)
    with pytest.raises(ValueError, match=rf"{re.escape(named)} must be a non-negative integer"):
        env.reset(seed=seed)


def test_good_seeds_still_work_and_agree():
    a = visform.parallel_env("paper_single").reset(seed=np.int64(7))[0]
    b = visform.parallel_env("paper_single").reset(seed=7)[0]
    assert all(np.array_equal(a[k], b[k]) for k in a)
    env = visform.BatchedFormationEnv("paper_single", 2)
    o1 = env.reset(seed=np.arange(3, 5))[0]
    o2 = env.reset(seed=3)[0]  # copy b gets 3 + b
    assert np.array_equal(o1, o2)


# ----------------------------------------------------------------------------- --hp


@pytest.mark.parametrize(
    ("hp", "field", "expected"),
    [
        ("gamma=abc", "gamma", "(0, 1]"),
        ("seed=abc", "seed", f"[0, {MAX_SEED}]"),
        ("seed=-1", "seed", f"[0, {MAX_SEED}]"),
        (f"seed={2**32}", "seed", f"[0, {MAX_SEED}]"),
        ("max_grad_norm=-1", "max_grad_norm", "(0, 1e6]"),
        ("max_grad_norm=0", "max_grad_norm", "(0, 1e6]"),
        ("normalize_obs=3", "normalize_obs", "true or false"),
        ("normalize_reward='yes'", "normalize_reward", "true or false"),
        ("shield=1", "shield", "true or false"),
        ("ent_coef=nan", "ent_coef", "[0, 10]"),
        ("ent_coef=inf", "ent_coef", "[0, 10]"),
        ("vf_coef=-0.5", "vf_coef", "[0, 10]"),
        ("log_std_init=1e300", "log_std_init", "[-20, 2]"),
        ("learning_rate=2.0", "learning_rate", "(0, 1]"),
        ("clip_range=nan", "clip_range", "(0, 10]"),
        ("timesteps=1e6", "timesteps", "an integer"),
        ("timesteps=true", "timesteps", "an integer"),
        ("copies=100000", "copies", "at most 4096"),
        ("n_epochs=0", "n_epochs", "an integer >= 1"),
        ("torch_threads=1.0", "torch_threads", "an integer"),
        ("eval_seed=-5", "eval_seed", f"[0, {MAX_SEED}]"),
        ("net_arch=[64, 'a']", "net_arch", "layer widths"),
        ("net_arch=[]", "net_arch", "layer widths"),
        ("net_arch=[100000]", "net_arch", "[1, 4096]"),
        ("scenario=3", "scenario", "scenario name"),
        ("sets=[1]", "sets", "section.field=value"),
    ],
)
def test_every_hp_field_is_type_and_range_checked(hp, field, expected):
    with pytest.raises(ValueError) as exc:
        train_config_from(None, hp=[hp])
    msg = str(exc.value)
    assert msg.startswith(f"train.{field}: expected") and expected in msg, msg
    assert "got" in msg


def test_rollout_size_is_bounded_with_the_budget_in_the_error():
    with pytest.raises(
        ValueError, match=rf"copies x train.n_steps: expected at most {MAX_ROLLOUT:,}"
    ):
        TrainConfig(copies=1024, n_steps=2048)
    TrainConfig(copies=1024, n_steps=1024)  # exactly the budget


def test_every_train_field_has_a_check():
    import dataclasses

    import visform.train.hparams as hparams

    checked = set(hparams.TRAIN_FIELDS) | {"sets", "net_arch"}
    assert checked == {f.name for f in dataclasses.fields(TrainConfig)}


def test_defaults_and_integers_for_floats_are_accepted():
    TrainConfig()
    cfg = train_config_from(None, hp=["gamma=1", "ent_coef=0", "max_grad_norm=10"])
    assert cfg.gamma == 1 and cfg.max_grad_norm == 10


# ----------------------------------------------------------------------------- formation points


def test_far_points_are_refused_not_said_to_coincide():
    with pytest.raises(FormationError) as exc:
        Formation.from_points([[0, 0], [-1e200, 0], [-1e200, 1e200]])
    msg = str(exc.value)
    assert "coincide" not in msg
    assert "point 1 (R2)" in msg and f"{MAX_COORDINATE:g}" in msg and "-1e+200" in msg


def test_points_that_do_coincide_are_still_named():
    with pytest.raises(FormationError, match=r"points 1 and 2 \(R2, R3\) coincide"):
        Formation.from_points([[0, 0], [3, 1], [3, 1]])
    # a large but admissible formation is fine
    Formation.from_points([[0, 0], [-MAX_COORDINATE, 0], [-MAX_COORDINATE, 10.0]])


# ----------------------------------------------------------------------------- autoreset=False


def test_an_ended_copy_is_not_simulated_or_rewarded_without_autoreset():
    env = visform.BatchedFormationEnv(
        "paper_triangle", 2, autoreset=False, overrides=["episode.duration=1"]
    )
    env.reset(seed=0)
    env.state.steps[0] = env.core.max_steps - 1  # copy 0 ends (truncated) at the next step
    act = np.full((2, env.n_followers, 2), 0.5)
    obs, rew, term, trunc, info = env.step(act)
    assert trunc[0] and not trunc[1] and not term.any()
    end_obs, end_poses, end_t = obs[0].copy(), env.state.poses[0].copy(), env.state.t[0]
    rng_state = env.rngs[0].bit_generator.state
    for _ in range(5):
        obs, rew, term, trunc, info = env.step(act)
        assert np.all(rew[0] == 0.0) and np.all(rew[1] != 0.0)
        assert np.all(info["cost"][0] == 0)
        assert trunc[0] and not term[0]  # still reported as it ended
        assert np.array_equal(obs[0], end_obs) and np.array_equal(info["poses"][0], end_poses)
        assert info["t"][0] == end_t and info["t"][1] > end_t
    assert env.rngs[0].bit_generator.state == rng_state
    assert not np.array_equal(env.state.poses[1], end_poses)  # the other copy went on
    env.reset(seed=0)  # a reset clears the ended flags
    _, rew, _, trunc, _ = env.step(act)
    assert not trunc.any() and np.all(rew != 0.0)


def test_freezing_leaves_the_rollout_metrics_unchanged():
    """A rollout of copies of different lengths: each copy's metrics equal its own episode."""
    from visform.baselines.registry import resolve_policy
    from visform.baselines.rollout import episode_metrics, rollout

    # a follower that stands still loses its leader, at a time that depends on the start
    sets = ["episode.duration=10", "episode.lost_timeout=0.2", "initial.random=true"]
    cfg = visform.load_scenario("paper_single", sets)
    factory, shielded, _ = resolve_policy("zero", False, 0)
    seeds = [0, 1, 2]
    both = rollout(cfg, factory, seeds, shield=shielded)
    assert len(set(both.length.tolist())) == 3, both.length  # three different lengths
    for b, seed in enumerate(seeds):
        alone = rollout(cfg, factory, [seed], shield=shielded)
        m, m1 = episode_metrics(both, b), episode_metrics(alone, 0)
        for k in m:
            if not k.startswith("wall_time"):
                assert m[k] == m1[k] or (math.isnan(m[k]) and math.isnan(m1[k])), k
        n = int(alone.length[0])
        assert np.array_equal(both.t[: n + 1], alone.t[: n + 1])


# ----------------------------------------------------------------------------- scenario bounds

#: Each failing value issue 12 lists (and a few neighbours), with what the error must say.
SCENARIO_BOUNDS = [
    ("episode.max_cycles=1000000000", "episode.max_cycles", "at most 1000000"),
    ("episode.dt=1e-300", "episode.dt", "at least 0.0001 s"),
    ("episode.duration=1e300", "episode.duration", "at most 100000 s"),
    ("episode.duration=100000", "episode.duration / episode.dt", "at most 1,000,000 steps"),
    ("noise.pixel_std=1e300", "noise.pixel_std", "at most 1000 pixels"),
    ("estimator.accel_std=1e300", "estimator.accel_std", "at most 1000 m/s^2"),
    ("shield.follower_leader_accel=1e300", "shield.follower_leader_accel", "at most 1000"),
    ("robot.v_min=-1e300", "robot.v_min", "at least -100"),
    ("robot.v_max=1e300", "robot.v_max", "at most 100 m/s"),
    ("robot.omega_max=1e300", "robot.omega_max", "at most 100 rad/s"),
    ("leader.center=[1e300,0]", "leader.center", "within +-1e+06"),
    ("leader.start=[0,-1e7]", "leader.start", "within +-1e+06"),
    ("leader.waypoints=[[0,0],[1e300,0]]", "leader.waypoints", "within +-1e+06"),
    ("leader.speed=1e300", "leader.speed", "at most 100 m/s"),
    ("leader.radius=1e300", "leader.radius", "at most 1e+06 m"),
    ("leader.size=1e300", "leader.size", "at most 1e+06 m"),
    ("leader.heading_deg=1e300", "leader.heading_deg", "at most 3600 deg"),
    ("leader.start_angle_deg=-1e300", "leader.start_angle_deg", ">= -3600"),
    ("initial.poses={R2=[1e300,0,0]}", "initial.poses.R2", "within +-1e+06 m"),
    ("initial.poses={R2=[0,0,1e300]}", "initial.poses.R2", "within +-3600 deg"),
    ("initial.position_std=1e300", "initial.position_std", "at most 100 m"),
    ("initial.heading_std_deg=1e300", "initial.heading_std_deg", "at most 360 deg"),
    ("initial.max_tries=1000000000", "initial.max_tries", "at most 100000"),
    ("camera.width=1000000", "camera.width", "at most 8192"),
    ("camera.feature_height=1e300", "camera.feature_height", "at most 100 m"),
    ("reward.formation=1e300", "reward.formation", "at most 1e+06"),
    ("shield.cbf_rate=1e300", "shield.cbf_rate", "at most 1000"),
    ("shield.slack_weight=1e300", "shield.slack_weight", "at most 1e+12"),
    ("controller.gain=1e300", "controller.gain", "at most 1000"),
    ("formation.scale=1e300", "formation.scale", "at most 10000"),
]


@pytest.mark.parametrize(("item", "field", "expected"), SCENARIO_BOUNDS)
def test_every_scenario_field_is_bounded_with_the_range_in_the_error(item, field, expected):
    from visform_env.config import ConfigError
    from visform_env.scenario import load_scenario

    with pytest.raises(ConfigError) as exc:
        load_scenario("paper_single", [item])
    msg = str(exc.value)
    assert field in msg and expected in msg, msg


def test_episode_steps_times_robots_within_the_memory_budget():
    from visform_env.config import MAX_RECORDED, ConfigError, check_recorded
    from visform_env.scenario import load_scenario

    # wedge10: 10 robots x the longest episode is exactly the budget
    load_scenario("wedge10", ["episode.max_cycles=1000000"])
    with pytest.raises(ConfigError, match=rf"steps x robots: expected at most {MAX_RECORDED:,}"):
        check_recorded(1_000_000, 11, 1, "")


def test_rollout_copies_within_the_memory_budget():
    from visform.baselines.registry import resolve_policy
    from visform.baselines.rollout import rollout
    from visform_env.config import MAX_RECORDED
    from visform_env.scenario import load_scenario

    cfg = load_scenario("wedge10", ["episode.max_cycles=1000000"])
    factory, shielded, _ = resolve_policy("zero", False, 0)
    match = rf"rollout: episode steps x robots x copies: expected at most {MAX_RECORDED:,}"
    with pytest.raises(ValueError, match=match) as exc:
        rollout(cfg, factory, [0, 1], shield=shielded)
    assert "1,000,000 x 10 x 2 = 20,000,000" in str(exc.value)


def test_every_bundled_scenario_is_within_the_bounds():
    from visform_env.scenario import list_scenarios, load_scenario

    for name in list_scenarios():
        load_scenario(name)


def test_set_value_with_a_newline_is_an_error():
    from visform_env.config import ConfigError
    from visform_env.scenario import load_scenario

    with pytest.raises(ConfigError, match="line break"):
        load_scenario("paper_single", ["leader.speed=0.5\nepisode.duration=1"])


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"\xef\xbb\xbf[formation]\nshape = 'triangle'\n", "byte-order mark"),
        (b"[formation]\nshape = '\xff\xfe'\n", "not UTF-8"),
    ],
    ids=["bom", "invalid-utf8"],
)
def test_scenario_file_encoding_errors_name_the_file(tmp_path, content, message):
    from visform_env.config import ConfigError
    from visform_env.scenario import load_scenario

    path = tmp_path / "mine.toml"
    path.write_bytes(content)
    with pytest.raises(ConfigError, match=message) as exc:
        load_scenario(path)
    assert str(path) in str(exc.value)


# ----------------------------------------------------------------------------- issue 26 item 8


@pytest.mark.parametrize(
    "override, field",
    [("contract.pixel_std=1e308", "contract.pixel_std"),
     ("formation.min_angle_deg=nan", "formation.min_angle_deg"),
     ("formation.min_angle_deg=-5", "formation.min_angle_deg"),
     ("formation.max_angle_deg=inf", "formation.max_angle_deg"),
     ("formation.max_angle_deg=1e9", "formation.max_angle_deg"),
     ('formation.min_angle_deg="20"', "formation.min_angle_deg"),
     ("formation.min_angle_deg=120", "formation.max_angle_deg")],
)  # fmt: skip
def test_out_of_range_fields_are_config_errors_naming_the_field(override, field):
    from typer.testing import CliRunner

    from visform.cli import app
    from visform_env.config import ConfigError

    with pytest.raises(ConfigError, match=re.escape(field)):
        load_scenario("paper_triangle", [override])
    args = ["run", "--scenario", "paper_triangle", "--set", override, "--out", "/nonexistent/x"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2 and field in res.stderr, res.output


def test_from_points_refuses_angle_bounds_that_are_not_numbers():
    pts = [(0.0, 0.0), (-1.0, 1.0), (-1.0, -1.0)]
    with pytest.raises(FormationError, match="must be numbers"):
        Formation.from_points(pts, min_angle_deg="20")
    with pytest.raises(FormationError, match="must be numbers"):
        Formation.from_points(pts, max_angle_deg=None)


def test_float16_actions_are_cast_not_a_numba_error():
    from visform.safety.filter import SafetyFilter
    from visform_env.core import FormationCore

    cfg = load_scenario("paper_triangle")
    core = FormationCore(cfg)
    state = core.new_state(2)
    core.reset(state, [np.random.default_rng(i) for i in range(2)])
    obs = core.observe(state)
    action = np.full((2, 2, 2), 0.25)
    want = SafetyFilter(cfg, (2, 2)).filter(obs, action).action
    got = SafetyFilter(cfg, (2, 2)).filter(obs.astype(np.float16), action.astype(np.float16))
    assert got.action.shape == (2, 2, 2) and np.isfinite(got.action).all()
    np.testing.assert_allclose(got.action, want, atol=1e-2)


def test_a_shield_around_something_else_is_its_type_error():
    from visform.safety.shield import SafetyShield

    with pytest.raises(TypeError, match="SafetyShield wraps visform envs, got object"):
        SafetyShield(object())


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_extra_rows_are_refused_not_dropped(bad):
    from visform.safety.filter import SafetyFilter
    from visform_env.core import FormationCore

    cfg = load_scenario("paper_single")
    core = FormationCore(cfg)
    state = core.new_state(1)
    core.reset(state, [np.random.default_rng(0)])
    obs = core.observe(state)
    A = np.array([[[[1.0, 0.0]]]])
    b = np.array([[[bad]]])
    active = np.ones((1, 1, 1), bool)
    filt = SafetyFilter(cfg, (1, 1))
    with pytest.raises(ValueError, match=r"extra row \(0, 0, 0\).*not finite"):
        filt.filter(obs, np.zeros((1, 1, 2)), extra=(A, b, active))
    # inactive, it is not a constraint: accepted
    filt.filter(obs, np.zeros((1, 1, 2)), extra=(A, b, np.zeros((1, 1, 1), bool)))
