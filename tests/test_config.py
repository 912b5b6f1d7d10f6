"""Scenario configuration: validation messages, TOML loading, dotted overrides, bundled files."""

from __future__ import annotations

import dataclasses
import math

import pytest

import visform_env
from visform_env.config import (
    SECTIONS,
    BarrierConfig,
    CameraConfig,
    ConfigError,
    ControllerConfig,
    EpisodeConfig,
    EstimatorConfig,
    FormationConfig,
    InitialConfig,
    LeaderConfig,
    NoiseConfig,
    RewardConfig,
    RobotConfig,
    ScenarioConfig,
    ShieldConfig,
)
from visform_env.scenario import (
    SCENARIO_DIR,
    apply,
    list_scenarios,
    load_scenario,
    overrides_to_data,
    parse_override,
    scenario_path,
)

BUNDLED = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
NAN, INF = math.nan, math.inf
SECTION_CLASSES = {
    "camera": CameraConfig,
    "noise": NoiseConfig,
    "barrier": BarrierConfig,
    "robot": RobotConfig,
    "leader": LeaderConfig,
    "formation": FormationConfig,
    "initial": InitialConfig,
    "episode": EpisodeConfig,
    "reward": RewardConfig,
    "estimator": EstimatorConfig,
    "shield": ShieldConfig,
    "controller": ControllerConfig,
}


def value_reprs(value) -> set[str]:
    """How a bad value may appear in a message: as given, or after int -> float conversion."""
    out = {repr(value)}
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        out.add(repr(float(value)))
    if isinstance(value, list):
        out.add(repr(tuple(value)))
    return out


def assert_names(err: pytest.ExceptionInfo, path: str, value, expected: str | None = None):
    msg = str(err.value)
    assert path in msg, msg
    assert "expected" in msg, msg
    assert any(r in msg for r in value_reprs(value)), (msg, value)
    if expected is not None:
        assert expected in msg, msg


# ------------------------------------------------------------------- range validation

# (dotted field, bad value, a phrase of what was expected)
BAD_VALUES = [
    ("camera.width", 641, "even integer"),
    ("camera.width", 0, "even integer"),
    ("camera.width", -640, "even integer"),
    ("camera.height", 1, "even integer"),
    ("camera.height", 479, "even integer"),
    ("camera.fov_deg", 0.0, "(0, 90)"),
    ("camera.fov_deg", 90.0, "(0, 90)"),
    ("camera.fov_deg", -55.0, "(0, 90)"),
    ("camera.fov_deg", 120, "(0, 90)"),
    ("camera.fov_deg", NAN, "(0, 90)"),
    ("camera.fov_deg", INF, "(0, 90)"),
    ("camera.feature_height", 0.0, "> 0"),
    ("camera.feature_height", -0.5, "> 0"),
    ("camera.feature_height", NAN, "> 0"),
    ("camera.feature_height", INF, "> 0"),
    ("noise.pixel_std", -1.0, ">= 0"),
    ("noise.pixel_std", NAN, ">= 0"),
    ("noise.pixel_std", INF, ">= 0"),
    ("noise.dropout", 1.0, "[0, 1)"),
    ("noise.dropout", -0.1, "[0, 1)"),
    ("noise.dropout", NAN, "[0, 1)"),
    ("noise.focal_scale", 0.05, "[0.1, 10]"),
    ("noise.focal_scale", 11.0, "[0.1, 10]"),
    ("noise.focal_scale", NAN, "[0.1, 10]"),
    ("noise.delay_frames", -1, "[0, 100]"),
    ("noise.delay_frames", 101, "[0, 100]"),
    ("barrier.k", 3, "even integer"),
    ("barrier.k", 1, "even integer"),
    ("barrier.k", 0, "even integer"),
    ("barrier.k", -2, "even integer"),
    ("barrier.k", 5, "even integer"),
    ("barrier.k", 66, "even integer"),
    ("robot.v_max", 0.0, "> 0"),
    ("robot.v_max", -1.0, "> 0"),
    ("robot.v_max", NAN, "> 0"),
    ("robot.v_max", INF, "> 0"),
    ("robot.v_min", 1.5, "robot.v_max = 1.5"),
    ("robot.v_min", 2.0, "robot.v_max = 1.5"),
    ("robot.v_min", NAN, "robot.v_max"),
    ("robot.v_min", -INF, "robot.v_max"),
    ("robot.omega_max", 0.0, "> 0"),
    ("robot.omega_max", INF, "> 0"),
    ("leader.trajectory", "spiral", "circle, line, figure_eight, waypoints, stationary"),
    ("leader.trajectory", "", "circle"),
    ("leader.trajectory", "Circle", "circle"),
    ("leader.speed", -0.1, ">= 0"),
    ("leader.speed", NAN, ">= 0"),
    ("leader.speed", INF, ">= 0"),
    ("leader.radius", 0.0, "> 0"),
    ("leader.radius", NAN, "> 0"),
    ("leader.size", -1.0, "> 0"),
    ("leader.start_angle_deg", NAN, "finite angle"),
    ("leader.start_angle_deg", INF, "finite angle"),
    ("leader.heading_deg", -INF, "finite angle"),
    ("formation.scale", 0.0, "> 0"),
    ("formation.scale", NAN, "> 0"),
    ("initial.position_std", -0.1, ">= 0"),
    ("initial.position_std", NAN, ">= 0"),
    ("initial.heading_std_deg", -1.0, ">= 0"),
    ("initial.heading_std_deg", INF, ">= 0"),
    ("initial.max_tries", 0, "integer >= 1"),
    ("episode.dt", 0.0, "(0, 1]"),
    ("episode.dt", 1.5, "(0, 1]"),
    ("episode.dt", -0.05, "(0, 1]"),
    ("episode.dt", NAN, "(0, 1]"),
    ("episode.duration", 0.0, "> 0"),
    ("episode.duration", INF, "> 0"),
    ("episode.max_cycles", -1, "integer >= 0"),
    ("episode.lost_timeout", 0.0, "> 0"),
    ("episode.lost_timeout", -1.0, "> 0"),
    ("episode.lost_timeout", NAN, "> 0"),
    ("episode.lost_timeout", -INF, "> 0"),
    ("reward.formation", -1.0, ">= 0"),
    ("reward.visibility", NAN, ">= 0"),
    ("reward.effort", INF, ">= 0"),
    ("estimator.method", "ekf", "'difference', 'kalman' or 'extrapolate'"),
    ("estimator.smoothing", 1.0, "[0, 1)"),
    ("estimator.smoothing", -0.5, "[0, 1)"),
    ("estimator.accel_std", 0.0, "> 0"),
    ("estimator.accel_std", NAN, "> 0"),
    ("estimator.coast_frames", -1, "[0, 1000]"),
    ("estimator.coast_frames", 1001, "[0, 1000]"),
    ("shield.cbf_rate", 0.0, "cbf_rate > 0"),
    ("shield.cbf_rate", NAN, "cbf_rate > 0"),
    ("shield.margin", 1.0, "[0, 1)"),
    ("shield.margin", -0.01, "[0, 1)"),
    ("shield.condition", "exact", "'discrete' or 'continuous'"),
    ("shield.iterations", 0, "[1, 10]"),
    ("shield.iterations", 11, "[1, 10]"),
    ("shield.solver", "", "qpsolvers"),
    ("shield.slack_weight", 0.0, "> 0"),
    ("shield.slack_weight", INF, "> 0"),
    ("shield.observe", "oracle", "'camera' or 'ground_truth'"),
    ("shield.robust", -1.0, "[0, 10]"),
    ("shield.robust", 11.0, "[0, 10]"),
    ("controller.gain", 0.0, "> 0"),
    ("controller.gain", -0.5, "> 0"),
    ("controller.gain", NAN, "> 0"),
]


def _ids(params):
    return [f"{p[0]}={p[1]!r}" for p in params]


@pytest.mark.parametrize(("path", "value", "expected"), BAD_VALUES, ids=_ids(BAD_VALUES))
def test_bad_value_via_overrides_names_field_value_and_expectation(path, value, expected):
    with pytest.raises(ConfigError) as err:
        load_scenario("paper_single", overrides={path: value})
    assert_names(err, path, value, expected)


@pytest.mark.parametrize(("path", "value", "expected"), BAD_VALUES, ids=_ids(BAD_VALUES))
def test_bad_value_in_dataclass_names_field(path, value, expected):
    section, name = path.split(".")
    cls = SECTION_CLASSES[section]
    kwargs = {name: value}
    if section == "formation":
        kwargs["shape"] = "triangle"
    with pytest.raises(ConfigError) as err:
        cls(**kwargs)
    assert_names(err, path, value, expected)


def test_config_error_is_value_error():
    assert issubclass(ConfigError, ValueError)


def test_message_format():
    with pytest.raises(ConfigError, match=r"^camera\.fov_deg: expected .*\(0, 90\).*, got 0\.0$"):
        CameraConfig(fov_deg=0.0)


# ------------------------------------------------------------------- type validation

# values TOML could carry that have the wrong type for the field
BAD_TYPES = [
    ("camera.width", "640", "an integer"),
    ("camera.width", 640.0, "an integer"),
    ("camera.width", True, "an integer"),
    ("camera.fov_deg", "55", "a number"),
    ("camera.fov_deg", True, "a number"),
    ("camera.fov_deg", [55.0], "a number"),
    ("noise.round_pixels", 1, "true or false"),
    ("noise.round_pixels", "true", "true or false"),
    ("noise.delay_frames", 1.5, "an integer"),
    ("noise.delay_frames", 2.0, "an integer"),
    ("barrier.k", 4.0, "an integer"),
    ("barrier.k", "4", "an integer"),
    ("barrier.k", True, "an integer"),
    ("leader.trajectory", 3, "a string"),
    ("leader.clockwise", "yes", "true or false"),
    ("leader.loop", 0, "true or false"),
    ("leader.center", "origin", "a list"),
    ("leader.center", [0.0, 0.0, 0.0], "a list of 2 values"),
    ("leader.center", [0.0], "a list of 2 values"),
    ("leader.start", {"x": 0.0}, "a list"),
    ("leader.speed", "fast", "a number"),
    ("episode.max_cycles", 10.5, "an integer"),
    ("episode.lost_timeout", "1", "a number"),
    ("initial.random", "yes", "true or false"),
    ("initial.max_tries", 2.5, "an integer"),
    ("controller.feedforward", 1, "true or false"),
    ("shield.iterations", 2.0, "an integer"),
    ("shield.solver", 1, "a string"),
    ("estimator.coast_frames", 2.5, "an integer"),
]


@pytest.mark.parametrize(("path", "value", "expected"), BAD_TYPES, ids=_ids(BAD_TYPES))
def test_wrong_type_names_field(path, value, expected):
    with pytest.raises(ConfigError) as err:
        load_scenario("paper_single", overrides={path: value})
    msg = str(err.value)
    assert msg.startswith(path), msg
    assert expected in msg and repr(value) in msg, msg


@pytest.mark.parametrize(
    ("data", "path", "expected"),
    [
        ({"leader": {"waypoints": [[0.0, 0.0], [1.0]]}}, "leader.waypoints[1]", "2 values"),
        ({"leader": {"waypoints": [[0.0, 0.0], "x"]}}, "leader.waypoints[1]", "a list"),
        ({"leader": {"waypoints": [[0.0, 0.0], [1.0, "a"]]}}, "leader.waypoints[1][1]", "number"),
        ({"formation": {"edges": [["R2", "R1"]]}}, "formation.edges[0]", "3 values"),
        ({"formation": {"edges": [["R2", "R1", "far"]]}}, "formation.edges[0][2]", "number"),
        ({"formation": {"points": [[0.0, 0.0], [1.0, 1.0, 1.0]]}}, "formation.points[1]", "2"),
        ({"initial": {"poses": [1, 2]}}, "initial.poses", "a table"),
        ({"initial": {"poses": {"R2": [0.0, 0.0]}}}, "initial.poses.R2", "3 values"),
        ({"initial": {"poses": {"R2": [0.0, 0.0, NAN]}}}, "initial.poses.R2", "finite"),
        ({"initial": {"poses": {"R2": [INF, 0.0, 0.0]}}}, "initial.poses.R2", "finite"),
        ({"initial": {"poses": {"R2": "here"}}}, "initial.poses.R2", "a list"),
        ({"initial": {"poses": {"R1": [0.0, 0.0, 0.0]}}}, "initial.poses.R1", "follower"),
        ({"initial": {"poses": {"R7": [0.0, 0.0, 0.0]}}}, "initial.poses.R7", "one of R2"),
        ({"leader": 3}, "leader", "a table [leader]"),
        ({"leader": [1, 2]}, "leader", "a table [leader]"),
        ({"name": 3}, "name", "a string"),
        ({"description": ["x"]}, "description", "a string"),
    ],
)
def test_structural_errors_name_the_path(data, path, expected):
    base = load_scenario("paper_single")
    with pytest.raises(ConfigError) as err:
        apply(base, data)
    msg = str(err.value)
    assert msg.startswith(path + ":"), msg
    assert expected in msg, msg


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        ({}, "'nothing'"),
        ({"shape": "triangle", "edges": (("R2", "R1", 1.0),)}, "['shape', 'edges']"),
        ({"shape": "v", "points": ((0.0, 0.0), (-1.0, 0.0))}, "['shape', 'points']"),
    ],
)
def test_formation_needs_exactly_one_description(kwargs, expected):
    with pytest.raises(ConfigError, match="exactly one of shape, points or edges") as err:
        FormationConfig(**kwargs)
    assert str(err.value).startswith("formation:")
    assert expected in str(err.value)


@pytest.mark.parametrize(
    ("formation", "phrase"),
    [
        ({"shape": "hexagram"}, "unknown shape 'hexagram'"),
        ({"points": [[0.0, 0.0], [NAN, 1.0]]}, "finite"),
        ({"edges": [["R2", "R2", 1.0]]}, "R2"),
        ({"shape": "triangle", "min_angle_deg": NAN}, "min_angle_deg"),
    ],
)
def test_formation_errors_become_config_errors(formation, phrase):
    with pytest.raises(ConfigError) as err:
        load_scenario("paper_single", formation=formation)
    assert str(err.value).startswith("formation")
    assert phrase in str(err.value)


@pytest.mark.parametrize(
    ("waypoints", "loop", "phrase"),
    [
        ((), True, "at least two"),
        (((0.0, 0.0),), True, "at least two"),
        (((0.0, 0.0), (0.0, 0.0)), False, "differ"),
        (((0.0, 0.0), (1.0, 0.0), (1.0, 0.0)), False, "differ"),
        (((0.0, 0.0), (1.0, 0.0), (0.0, 0.0)), True, "last to first"),
    ],
)
def test_waypoint_validation(waypoints, loop, phrase):
    with pytest.raises(ConfigError, match="leader.waypoints") as err:
        LeaderConfig(trajectory="waypoints", waypoints=waypoints, loop=loop)
    assert phrase in str(err.value)


def test_waypoints_ending_at_start_allowed_without_loop():
    cfg = LeaderConfig(
        trajectory="waypoints", waypoints=((0.0, 0.0), (1.0, 0.0), (0.0, 0.0)), loop=False
    )
    assert cfg.waypoints[-1] == cfg.waypoints[0]


@pytest.mark.parametrize("k", [2, 4, 6, 64])
def test_valid_barrier_k(k):
    assert BarrierConfig(k=k).k == k


def test_lost_timeout_inf_is_the_default_and_allowed():
    assert EpisodeConfig().lost_timeout == INF
    assert load_scenario("paper_single", episode={"lost_timeout": INF}).episode.lost_timeout == INF
    assert load_scenario("paper_single", episode={"lost_timeout": 1}).episode.lost_timeout == 1.0


def test_episode_steps():
    assert EpisodeConfig(dt=0.05, duration=20.0).steps == 400
    assert EpisodeConfig(dt=0.05, duration=20.0, max_cycles=7).steps == 7
    assert EpisodeConfig(dt=1.0, duration=0.2).steps == 1


def test_defaults_are_valid_and_frozen():
    for cls in SECTION_CLASSES.values():
        if cls is FormationConfig:
            continue
        obj = cls()
        field = dataclasses.fields(obj)[0].name
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(obj, field, getattr(obj, field))
    cfg = ScenarioConfig()
    assert cfg.formation_graph.names == ("R1", "R2")


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("center", [NAN, 0.0]),
        ("start", [0.0, INF]),
        ("waypoints", [[0.0, 0.0], [NAN, 1.0], [2.0, 2.0]]),
    ],
)
def test_leader_points_must_be_finite(field, value):
    overrides = {f"leader.{field}": value}
    if field == "waypoints":
        overrides["leader.trajectory"] = "waypoints"
    with pytest.raises(ConfigError, match=f"leader.{field}"):
        load_scenario("paper_single", overrides=overrides)


@pytest.mark.parametrize(
    ("cls", "field", "value"),
    [
        (CameraConfig, "fov_deg", True),
        (EpisodeConfig, "max_cycles", True),
        (NoiseConfig, "delay_frames", True),
        (RobotConfig, "v_max", True),
        (RewardConfig, "effort", True),
        (LeaderConfig, "clockwise", "yes"),
        (InitialConfig, "random", "no"),
    ],
)
def test_dataclasses_reject_wrong_types(cls, field, value):
    with pytest.raises(ConfigError, match=f"{field}"):
        cls(**{field: value})


# ------------------------------------------------------------------- unknown names


def test_unknown_section():
    with pytest.raises(ConfigError) as err:
        load_scenario("paper_single", overrides={"lidar.range": 3.0})
    msg = str(err.value)
    assert msg.startswith("lidar: unknown section")
    for s in SECTIONS:
        if s not in ("name", "description"):
            assert f"[{s}]" in msg


def test_unknown_field_lists_the_fields():
    with pytest.raises(ConfigError) as err:
        load_scenario("paper_single", leader={"sped": 1.0})
    msg = str(err.value)
    assert msg.startswith("leader.sped: unknown field")
    for f in dataclasses.fields(LeaderConfig):
        assert f.name in msg


def test_unknown_scenario_lists_bundled():
    with pytest.raises(ConfigError) as err:
        load_scenario("paper_double")
    msg = str(err.value)
    assert "'paper_double'" in msg
    for name in BUNDLED:
        assert name in msg
    with pytest.raises(ConfigError, match="unknown name"):
        visform_env.parallel_env("paper_double")


def test_missing_toml_file(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="no such file") as err:
        load_scenario(missing)
    assert str(missing) in str(err.value)


# ------------------------------------------------------------------- overrides


@pytest.mark.parametrize(
    ("item", "expected"),
    [
        ("leader.speed=1.2", ("leader", "speed", 1.2)),
        (" leader.speed = 1.2 ", ("leader", "speed", 1.2)),
        ("episode.max_cycles=50", ("episode", "max_cycles", 50)),
        ("noise.round_pixels=true", ("noise", "round_pixels", True)),
        ("leader.center=[1.0, -2]", ("leader", "center", [1.0, -2])),
        ("leader.waypoints=[[0, 0], [1, 1]]", ("leader", "waypoints", [[0, 0], [1, 1]])),
        ('leader.trajectory="line"', ("leader", "trajectory", "line")),
        ("leader.trajectory=line", ("leader", "trajectory", "line")),
        ("shield.solver=clarabel", ("shield", "solver", "clarabel")),
        ("episode.lost_timeout=inf", ("episode", "lost_timeout", INF)),
        ("leader.speed=1e-3", ("leader", "speed", 0.001)),
        ("leader.trajectory=figure eight", ("leader", "trajectory", "figure eight")),
        ("leader.speed=", ("leader", "speed", "")),
        ("a.b=x=y", ("a", "b", "x=y")),
    ],
)
def test_parse_override(item, expected):
    assert parse_override(item) == expected


@pytest.mark.parametrize(
    "item", ["leader.speed", "=1.2", "speed=1.2", ".speed=1", "leader.=1", "", "leader"]
)
def test_parse_override_malformed(item):
    with pytest.raises(ConfigError, match="expected section.field=value") as err:
        parse_override(item)
    assert repr(item) in str(err.value)


def test_overrides_to_data():
    assert overrides_to_data(["leader.speed=1.2", "leader.radius=4", "camera.fov_deg=50"]) == {
        "leader": {"speed": 1.2, "radius": 4},
        "camera": {"fov_deg": 50},
    }
    assert overrides_to_data({"leader.speed": 1.2, "noise.dropout": 0.1}) == {
        "leader": {"speed": 1.2},
        "noise": {"dropout": 0.1},
    }
    assert overrides_to_data(()) == {}
    # values in a mapping are taken as they are, not parsed
    assert overrides_to_data({"leader.trajectory": "[1]"}) == {"leader": {"trajectory": "[1]"}}


@pytest.mark.parametrize("bad", [{"leader": 1.2}, {"speed": 1.0}])
def test_overrides_to_data_mapping_without_dot(bad):
    key = next(iter(bad))
    with pytest.raises(ConfigError, match="expected section.field") as err:
        overrides_to_data(bad)
    assert repr(key) in str(err.value)


def test_override_values_are_validated():
    with pytest.raises(ConfigError, match="leader.speed: expected a number, got 'fast'"):
        load_scenario("paper_single", overrides=["leader.speed=fast"])
    with pytest.raises(ConfigError, match="leader.speed: expected >= 0"):
        load_scenario("paper_single", overrides=["leader.speed=-1"])
    with pytest.raises(ConfigError, match="expected section.field=value"):
        load_scenario("paper_single", overrides=["leader.speed"])


def test_overrides_as_a_single_string():
    try:
        cfg = load_scenario("paper_single", overrides="leader.speed=0.7")
    except ConfigError as e:
        assert "leader.speed=0.7" in str(e)
    else:
        assert cfg.leader.speed == 0.7


def test_section_kwarg_must_be_a_table():
    with pytest.raises(ConfigError, match=r"leader: expected a table \[leader\], got 3"):
        load_scenario("paper_single", leader=3)


def test_overrides_reach_the_env_config():
    env = visform_env.parallel_env("paper_single", leader={"speed": 1.2})
    assert env.config.leader.speed == 1.2
    env = visform_env.parallel_env("paper_single", overrides={"leader.speed": 1.2})
    assert env.config.leader.speed == 1.2
    env = visform_env.parallel_env("paper_single", overrides=("leader.speed=1.2",))
    assert env.config.leader.speed == 1.2
    env = visform_env.parallel_env(
        "paper_triangle", overrides={"leader.radius": 4.0}, camera={"fov_deg": 60.0}, max_cycles=9
    )
    assert env.config.leader.radius == 4.0 and env.config.camera.fov_deg == 60.0
    assert env.config.episode.max_cycles == 9 and env.max_cycles == 9
    intr = env.core.intr_true
    assert intr.a / intr.a_m == pytest.approx(math.tan(math.radians(60)))
    # untouched fields keep the scenario's values
    assert env.config.leader.speed == 0.9
    assert env.config.formation == load_scenario("paper_triangle").formation
    aec = visform_env.env("paper_single", leader={"speed": 1.3})
    assert aec.unwrapped.config.leader.speed == 1.3
    with pytest.raises(ConfigError, match="leader.speed"):
        visform_env.parallel_env("paper_single", leader={"speed": -3.0})


def test_overrides_apply_to_a_config_object():
    base = load_scenario("paper_single")
    out = load_scenario(base, {"leader.speed": 0.5})
    assert out.leader.speed == 0.5 and base.leader.speed == 0.9
    assert load_scenario(base) is base


def test_choosing_a_formation_description_clears_the_others():
    cfg = load_scenario("paper_single", overrides={"formation.shape": "triangle"})
    assert cfg.formation.shape == "triangle" and cfg.formation.edges == ()
    assert len(cfg.formation_graph.names) == 3


def test_initial_poses_override():
    cfg = load_scenario("paper_single", initial={"poses": {"R2": [0.5, 0.0, -30]}})
    assert cfg.initial.poses == (("R2", (0.5, 0.0, -30.0)),)


# ------------------------------------------------------------------- scenarios on disk


def test_list_scenarios_lists_every_bundled_file():
    listed = list_scenarios()
    assert sorted(listed) == BUNDLED
    assert set(BUNDLED) >= {"paper_single", "paper_triangle", "random_triangle"}
    assert all(isinstance(d, str) and d for d in listed.values())
    assert visform_env.list_scenarios() == listed


@pytest.mark.parametrize("name", BUNDLED)
def test_load_every_bundled_scenario(name):
    cfg = load_scenario(name)
    assert cfg.name == name
    assert cfg.description == list_scenarios()[name]
    assert scenario_path(name) == SCENARIO_DIR / f"{name}.toml"
    assert load_scenario(SCENARIO_DIR / f"{name}.toml") == cfg
    assert load_scenario(str(SCENARIO_DIR / f"{name}.toml")) == cfg
    graph = cfg.formation_graph
    assert graph.names[graph.leader] == "R1"
    # to_dict() is plain data that rebuilds the same config
    assert apply(ScenarioConfig(), cfg.to_dict()) == cfg


def test_paper_scenarios_values():
    single = load_scenario("paper_single")
    assert single.formation.edges == (("R2", "R1", 2.8),)
    assert single.initial.poses == (("R2", (1.0, 0.0, -36.0)),)
    assert single.leader.trajectory == "circle" and single.leader.radius == 3.0
    assert single.camera.fov_deg == 55.0
    tri = load_scenario("paper_triangle")
    assert tri.formation.edges == (("R2", "R1", 2.8), ("R3", "R1", 3.6), ("R3", "R2", 2.1))


FULL_TOML = """
name = "mine"
description = "every section"

[formation]
edges = [["R2", "R1", 2.0], ["R3", "R1", 2.5], ["R3", "R2", 1.5]]

[initial]
random = false
position_std = 0.1
heading_std_deg = 3
max_tries = 10

[initial.poses]
R2 = [-2.0, 0.0, 0.0]
R3 = [-2, 1.5, -20]

[leader]
trajectory = "line"
speed = 0.5
start = [0.0, 0.0]
heading_deg = 10
clockwise = true

[camera]
width = 800
height = 600
fov_deg = 50
feature_height = 0.4

[barrier]
k = 6

[noise]
pixel_std = 0.5
round_pixels = true
dropout = 0.05
focal_scale = 1.1
delay_frames = 2

[robot]
v_max = 1.0
v_min = -0.5
omega_max = 1.5

[episode]
dt = 0.1
duration = 10
max_cycles = 50
lost_timeout = 2.0

[reward]
formation = 2.0
visibility = 0.5
effort = 0

[estimator]
method = "kalman"
smoothing = 0.2
accel_std = 1.0
coast_frames = 3

[shield]
cbf_rate = 1.5
margin = 0.1
condition = "continuous"
iterations = 3
solver = "clarabel"
slack_weight = 100
observe = "ground_truth"
robust = 0

[controller]
gain = 0.8
feedforward = true
"""


def test_toml_file_equals_config_built_in_code(tmp_path):
    path = tmp_path / "custom.toml"
    path.write_text(FULL_TOML)
    expected = ScenarioConfig(
        name="mine",
        description="every section",
        formation=FormationConfig(edges=(("R2", "R1", 2.0), ("R3", "R1", 2.5), ("R3", "R2", 1.5))),
        initial=InitialConfig(
            poses=(("R2", (-2.0, 0.0, 0.0)), ("R3", (-2.0, 1.5, -20.0))),
            random=False,
            position_std=0.1,
            heading_std_deg=3.0,
            max_tries=10,
        ),
        leader=LeaderConfig(
            trajectory="line", speed=0.5, start=(0.0, 0.0), heading_deg=10.0, clockwise=True
        ),
        camera=CameraConfig(width=800, height=600, fov_deg=50.0, feature_height=0.4),
        barrier=BarrierConfig(k=6),
        noise=NoiseConfig(
            pixel_std=0.5, round_pixels=True, dropout=0.05, focal_scale=1.1, delay_frames=2
        ),
        robot=RobotConfig(v_max=1.0, v_min=-0.5, omega_max=1.5),
        episode=EpisodeConfig(dt=0.1, duration=10.0, max_cycles=50, lost_timeout=2.0),
        reward=RewardConfig(formation=2.0, visibility=0.5, effort=0.0),
        estimator=EstimatorConfig(method="kalman", smoothing=0.2, accel_std=1.0, coast_frames=3),
        shield=ShieldConfig(
            cbf_rate=1.5,
            margin=0.1,
            condition="continuous",
            iterations=3,
            solver="clarabel",
            slack_weight=100.0,
            observe="ground_truth",
            robust=0.0,
        ),
        controller=ControllerConfig(gain=0.8, feedforward=True),
    )
    loaded = load_scenario(path)
    assert loaded == expected
    assert load_scenario(str(path)) == expected
    # floats stay floats even where the TOML wrote integers
    assert isinstance(loaded.episode.duration, float) and isinstance(loaded.camera.fov_deg, float)
    assert isinstance(loaded.initial.poses[1][1][0], float)


def test_toml_without_name_takes_the_file_stem(tmp_path):
    path = tmp_path / "short_one.toml"
    path.write_text('[formation]\nedges = [["R2", "R1", 1.5]]\n')
    cfg = load_scenario(path)
    assert cfg.name == "short_one"
    edges = (("R2", "R1", 1.5),)
    assert cfg == ScenarioConfig(name="short_one", formation=FormationConfig(edges=edges))
    # the file's formation replaces the default one entirely
    path.write_text('[formation]\nshape = "triangle"\n')
    assert load_scenario(path).formation == FormationConfig(shape="triangle")


def test_bad_toml_syntax(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("[leader\nspeed = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML") as err:
        load_scenario(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ('[formation]\nshape = "triangle"\n[camera]\nfov_deg = 95\n', "camera.fov_deg"),
        ('[formation]\nshape = "triangle"\n[barrier]\nk = 3\n', "barrier.k"),
        ('[formation]\nshape = "triangle"\n[leader]\ntrajectory = "zigzag"\n', "leader.trajectory"),
        ('[formation]\nshape = "triangle"\n[leader]\nspeeed = 1.0\n', "leader.speeed"),
        ('[formation]\nshape = "triangle"\n[lidar]\nrange = 1.0\n', "lidar"),
        ('[formation]\nshape = "triangle"\n[episode]\ndt = nan\n', "episode.dt"),
        ('[formation]\nshape = "triangle"\n[noise]\ndelay_frames = 1.5\n', "noise.delay_frames"),
    ],
)
def test_bad_values_in_a_file_name_file_and_field(tmp_path, body, field):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: {field}"), msg


def test_renamed_shield_gamma_is_refused_naming_cbf_rate(tmp_path):
    """``shield.gamma`` became ``shield.cbf_rate`` (PPO's discount is ``train.gamma``): the old
    name fails on every path, naming the new one, and is not silently ignored."""
    with pytest.raises(ConfigError, match=r"shield.gamma: renamed to shield.cbf_rate"):
        load_scenario("paper_single", ["shield.gamma=3"])
    with pytest.raises(ConfigError, match=r"shield.gamma: renamed to shield.cbf_rate"):
        load_scenario("paper_single", shield={"gamma": 3.0})
    path = tmp_path / "old.toml"
    path.write_text('[formation]\nshape = "triangle"\n[shield]\ngamma = 3.0\n')
    with pytest.raises(ConfigError, match=r"old.toml: shield.gamma: renamed to shield.cbf_rate"):
        load_scenario(path)
    assert load_scenario("paper_single", ["shield.cbf_rate=3"]).shield.cbf_rate == 3.0
