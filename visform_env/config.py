"""Scenario parameters: the schema, frozen dataclasses validated in one place.

A scenario file has one table per dataclass below (``[camera]``, ``[leader]``, ...). The same
fields are reachable from Python (``parallel_env(scenario, leader={"speed": 1.0})``) and from
the command line (``--set leader.speed=1.0``); all three paths end in ``dataclasses.replace``
(``visform_env.scenario``, the TOML loader), so ``__post_init__`` validates every value however
it arrived. Errors name the field, the value and what was expected. Degrees appear only here,
at the user-facing edge. The loader's names (``load_scenario``, ``list_scenarios``, ...) are
re-exported here, so ``from visform_env.config import load_scenario`` keeps working.

(Over 400 lines: one job, the thirteen sections' fields, defaults and checks side by side.)

The choices the paper leaves open (docs/design.md) are the defaults below, each with its reason.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from visform_env import formation as fm
from visform_env.camera import Intrinsics
from visform_env.dynamics import Drive
from visform_env.shapes import build_formation
from visform_env.trajectories import leader_state, trajectory_bounds, waypoint_pieces

TRAJECTORIES = ("circle", "line", "figure_eight", "waypoints", "stationary")
SOLVER_EXACT = "exact"
#: Upper bound of the desired-distance observation feature (m), the same for every scenario.
MAX_DISTANCE = 100.0
#: Largest coordinate anywhere in a scenario (m): the leader's track, waypoints, initial poses,
#: formation points. Far beyond any robot formation; small enough that squared distances stay
#: exact to many digits (at 1e300 they overflowed: formation error inf).
MAX_COORDINATE = fm.MAX_COORDINATE
#: Largest angle in degrees a scenario may give (ten turns either way).
MAX_DEGREES = 3600.0
#: Longest episode (steps). With ``MAX_RECORDED`` it bounds what a rollout allocates.
MAX_EPISODE_STEPS = 1_000_000
#: Memory budget of a recorded rollout: episode steps x robots x copies at most this many. A
#: recorded copy-robot-step is at most 157 bytes (``baselines.rollout.Recording``: 24 for the
#: pose, 133 per follower), so the budget is about 1.6 GB; ``episode.max_cycles=10^9`` asked
#: for 67 GiB and ended in a MemoryError.
MAX_RECORDED = 10_000_000


class ConfigError(ValueError):
    """A scenario value that is missing, of the wrong type or out of range."""


def _fail(path: str, value: Any, expected: str) -> None:
    raise ConfigError(f"{path}: expected {expected}, got {value!r}")


def _check(cond: bool, path: str, value: Any, expected: str) -> None:
    if not cond:
        _fail(path, value, expected)


def _finite(x: float) -> bool:
    """A finite real number (``True``/``False`` are not numbers here)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _bounded(
    value: Any,
    path: str,
    lo: float,
    hi: float,
    expected: str,
    unit: str = "",
    *,
    open_lo: bool = False,
    integer: bool = False,
) -> None:
    """``lo <= value <= hi`` (``lo < value`` with ``open_lo``), finite (an integer with
    ``integer``), or a ``ConfigError``: ``expected`` says the lower bound, the upper is added."""
    ok = (_int(value) if integer else _finite(value)) and (
        (lo < value if open_lo else lo <= value) and value <= hi
    )
    top = str(int(hi)) if integer else f"{hi:g}"
    _check(ok, path, value, f"{expected} and at most {top}" + (f" {unit}" if unit else ""))


def _point(p: Any, n: int = 2) -> bool:
    """``n`` finite numbers, the first two (x, y) within ``MAX_COORDINATE``; a third (a heading
    in degrees) within ``MAX_DEGREES``."""
    return (
        isinstance(p, (tuple, list))
        and len(p) == n
        and all(_finite(c) for c in p)
        and all(abs(c) <= MAX_COORDINATE for c in p[:2])
        and all(abs(c) <= MAX_DEGREES for c in p[2:])
    )


@dataclass(frozen=True)
class CameraConfig:
    """The camera, eqs. (4) to (6). 640 x 480 with a horizontal half-FOV of 55 deg (paper)
    gives a_m = a_n = 224.1 px and a vertical half-FOV of 47 deg. The paper does not give the
    feature height; 0.5 m keeps a leader visible down to 0.47 m range."""

    width: int = 640
    height: int = 480
    fov_deg: float = 55.0
    feature_height: float = 0.5

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            _check(
                _int(v) and 2 <= v <= 8192 and v % 2 == 0,
                f"camera.{name}",
                v,
                "an even integer >= 2 (pixels) and at most 8192",
            )
        _check(
            _finite(self.fov_deg) and 0 < self.fov_deg < 90,
            "camera.fov_deg",
            self.fov_deg,
            "a half field of view in (0, 90) degrees",
        )
        _bounded(
            self.feature_height, "camera.feature_height", 0, 100, "a height > 0 (m)", "m",
            open_lo=True,
        )  # fmt: skip

    def intrinsics(self, focal_scale: float = 1.0) -> Intrinsics:
        return Intrinsics.from_fov(
            self.width, self.height, self.fov_deg, self.feature_height, focal_scale
        )


@dataclass(frozen=True)
class NoiseConfig:
    """Camera imperfections, all off by default. ``focal_scale`` is the ratio of the focal
    length the follower assumes to the true one (calibration mismatch); the image itself is
    unaffected, only what the follower reconstructs from it."""

    pixel_std: float = 0.0
    round_pixels: bool = False
    dropout: float = 0.0
    focal_scale: float = 1.0
    delay_frames: int = 0

    def __post_init__(self) -> None:
        _bounded(
            self.pixel_std, "noise.pixel_std", 0, 1000, "a standard deviation >= 0 (pixels)",
            "pixels",
        )  # fmt: skip
        _check(
            isinstance(self.round_pixels, bool),
            "noise.round_pixels",
            self.round_pixels,
            "true or false",
        )
        _check(
            _finite(self.dropout) and 0 <= self.dropout < 1,
            "noise.dropout",
            self.dropout,
            "a probability in [0, 1)",
        )
        _check(
            _finite(self.focal_scale) and 0.1 <= self.focal_scale <= 10,
            "noise.focal_scale",
            self.focal_scale,
            "a ratio in [0.1, 10]",
        )
        _check(
            _int(self.delay_frames) and 0 <= self.delay_frames <= 100,
            "noise.delay_frames",
            self.delay_frames,
            "an integer in [0, 100]",
        )

    @property
    def any(self) -> bool:
        """Whether a step draws random numbers (pixel noise or dropout)."""
        return self.pixel_std > 0 or self.dropout > 0


@dataclass(frozen=True)
class BarrierConfig:
    """eq. (12). k = 4: the superellipse hugs the image rectangle more closely than the
    ellipse (k = 2) while keeping the gradient moderate at the border."""

    k: int = 4

    def __post_init__(self) -> None:
        _check(
            _int(self.k)
            and not isinstance(self.k, bool)
            and self.k >= 2
            and self.k % 2 == 0
            and self.k <= 64,
            "barrier.k",
            self.k,
            "an even integer in [2, 64]",
        )


@dataclass(frozen=True)
class RobotConfig:
    """Actuator limits of every follower (the paper gives none)."""

    v_max: float = 1.5
    v_min: float = -1.5
    omega_max: float = 2.0

    def __post_init__(self) -> None:
        _bounded(self.v_max, "robot.v_max", 0, 100, "> 0 (m/s)", "m/s", open_lo=True)
        _check(
            _finite(self.v_min) and -100 <= self.v_min < self.v_max,
            "robot.v_min",
            self.v_min,
            f"< robot.v_max = {self.v_max} (m/s) and at least -100",
        )
        _bounded(self.omega_max, "robot.omega_max", 0, 100, "> 0 (rad/s)", "rad/s", open_lo=True)

    @property
    def lower(self) -> tuple[float, float]:
        return (self.v_min, -self.omega_max)

    @property
    def upper(self) -> tuple[float, float]:
        return (self.v_max, self.omega_max)


@dataclass(frozen=True)
class LeaderConfig:
    """The scripted leader. Fields a trajectory does not use are ignored by it.

    circle: ``center``, ``radius``, ``start_angle_deg``, ``clockwise``; line: ``start``,
    ``heading_deg``; figure_eight: ``start`` (its centre), ``size``, ``heading_deg``;
    waypoints: ``waypoints``, ``loop``, ``turn_rate``; stationary: ``start``, ``heading_deg``.
    ``speed`` in m/s. A waypoint path turns its corners on arcs at ``turn_rate`` (rad/s), so its
    acceleration stays bounded (``speed * turn_rate``; a sharp corner would need an unbounded
    one), and without ``loop`` it brakes to a stop at its last point at that same rate.
    ``turn_rate = inf`` (the default) keeps the corners sharp and the stop instant: outside
    any ``[contract]``, which then asks for a finite rate.
    """

    trajectory: str = "circle"
    speed: float = 0.9
    center: tuple[float, float] = (0.0, 0.0)
    radius: float = 3.0
    start_angle_deg: float = 0.0
    clockwise: bool = False
    start: tuple[float, float] = (0.0, 0.0)
    heading_deg: float = 0.0
    size: float = 6.0
    waypoints: tuple[tuple[float, float], ...] = ()
    loop: bool = True
    turn_rate: float = math.inf

    def __post_init__(self) -> None:
        _check(
            self.trajectory in TRAJECTORIES,
            "leader.trajectory",
            self.trajectory,
            f"one of {', '.join(TRAJECTORIES)}",
        )
        _bounded(self.speed, "leader.speed", 0, 100, ">= 0 (m/s)", "m/s")
        _bounded(self.radius, "leader.radius", 0, MAX_COORDINATE, "> 0 (m)", "m", open_lo=True)
        _bounded(self.size, "leader.size", 0, MAX_COORDINATE, "> 0 (m)", "m", open_lo=True)
        _check(
            (_finite(self.turn_rate) or self.turn_rate == math.inf) and self.turn_rate > 0,
            "leader.turn_rate",
            self.turn_rate,
            "> 0 (rad/s; inf: sharp corners)",
        )
        for name in ("start_angle_deg", "heading_deg"):
            _bounded(
                getattr(self, name), f"leader.{name}", -MAX_DEGREES, MAX_DEGREES,
                f"a finite angle (degrees) >= {-MAX_DEGREES:g}", "deg",
            )  # fmt: skip
        within = f"finite numbers (m) within +-{MAX_COORDINATE:g}"
        for name in ("center", "start"):
            v = getattr(self, name)
            _check(_point(v), f"leader.{name}", v, f"[x, y] with {within}")
        _check(
            all(_point(p) for p in self.waypoints),
            "leader.waypoints",
            self.waypoints,
            f"a list of [x, y] with {within}",
        )
        for name in ("clockwise", "loop"):
            _check(
                isinstance(getattr(self, name), bool),
                f"leader.{name}",
                getattr(self, name),
                "true or false",
            )
        if self.trajectory == "waypoints":
            _check(
                len(self.waypoints) >= 2,
                "leader.waypoints",
                self.waypoints,
                "at least two [x, y] points",
            )
            pairs = list(zip(self.waypoints[:-1], self.waypoints[1:], strict=True))
            if self.loop:
                pairs.append((self.waypoints[-1], self.waypoints[0]))
            _check(
                all(p != q for p, q in pairs),
                "leader.waypoints",
                self.waypoints,
                "consecutive points that differ (including last to first when loop)",
            )
            try:
                waypoint_pieces(self.waypoints, self.loop, self.speed / self.turn_rate)
            except ValueError as e:
                raise ConfigError(str(e)) from e

    def start_pose(self) -> tuple[float, float, float]:
        pos, heading, _ = leader_state(self, 0.0)
        return float(pos[0]), float(pos[1]), float(heading)


@dataclass(frozen=True)
class FormationConfig:
    """The formation: a named ``shape`` (scaled by ``scale``), explicit ``points``, or explicit
    ``edges`` ``[follower, leader, distance]`` with robot names R1..RN (R1 the leader)."""

    shape: str = ""
    scale: float = 1.0
    points: tuple[tuple[float, float], ...] = ()
    edges: tuple[tuple[str, str, float], ...] = ()
    min_angle_deg: float = 20.0
    max_angle_deg: float = 100.0

    def __post_init__(self) -> None:
        given = [n for n in ("shape", "points", "edges") if getattr(self, n)]
        _check(
            len(given) == 1,
            "formation",
            given or "nothing",
            "exactly one of shape, points or edges",
        )
        _bounded(self.scale, "formation.scale", 0, 10_000, "> 0", open_lo=True)

    def build(self):
        """The validated ``Formation`` (Proposition 1), built by ``shapes.build_formation``."""
        try:
            f = build_formation(self)
        except fm.FormationError as e:
            raise ConfigError(f"formation: {e}") from e
        for e, (i, j) in enumerate(f.edges):
            # the observation's distance feature is bounded so every scenario shares one space
            _check(
                f.distances[e] <= MAX_DISTANCE,
                f"formation: edge {f.names[i]} -> {f.names[j]}",
                f.distances[e],
                f"a distance <= {MAX_DISTANCE:g} m",
            )
        return f


@dataclass(frozen=True)
class InitialConfig:
    """Initial follower poses. ``poses`` maps robot names to ``[x, y, heading_deg]``; robots not
    listed start at their place in the formation's shape, placed behind the leader's start and
    facing their leaders. ``random`` perturbs those places (seeded by ``reset``) and keeps a draw
    only if every follower sees its leaders."""

    poses: tuple[tuple[str, tuple[float, float, float]], ...] = ()
    random: bool = False
    position_std: float = 0.3
    heading_std_deg: float = 10.0
    max_tries: int = 200

    def __post_init__(self) -> None:
        _check(isinstance(self.random, bool), "initial.random", self.random, "true or false")
        for name, pose in self.poses:
            _check(
                _point(pose, 3),
                f"initial.poses.{name}",
                pose,
                f"[x, y, heading_deg] with finite numbers, x and y within +-{MAX_COORDINATE:g} m, "
                f"the heading within +-{MAX_DEGREES:g} deg",
            )
        _bounded(self.position_std, "initial.position_std", 0, 100, ">= 0 (m)", "m")
        _bounded(self.heading_std_deg, "initial.heading_std_deg", 0, 360, ">= 0 (degrees)", "deg")
        _bounded(self.max_tries, "initial.max_tries", 1, 100_000, "an integer >= 1", integer=True)


@dataclass(frozen=True)
class EpisodeConfig:
    """Time step and length. dt = 0.05 s is a 20 Hz camera; the paper gives neither."""

    dt: float = 0.05
    duration: float = 30.0
    max_cycles: int = 0
    lost_timeout: float = math.inf

    def __post_init__(self) -> None:
        _check(
            _finite(self.dt) and 1e-4 <= self.dt <= 1,
            "episode.dt",
            self.dt,
            "a step in (0, 1] s and at least 0.0001 s",
        )
        _bounded(self.duration, "episode.duration", 0, 100_000, "> 0 (s)", "s", open_lo=True)
        _bounded(
            self.max_cycles,
            "episode.max_cycles",
            0,
            MAX_EPISODE_STEPS,
            "an integer >= 0 (0: duration / dt)",
            integer=True,
        )
        _check(
            isinstance(self.lost_timeout, (int, float))
            and not isinstance(self.lost_timeout, bool)
            and self.lost_timeout > 0,
            "episode.lost_timeout",
            self.lost_timeout,
            "> 0 s (inf: never terminate)",
        )
        _check(
            self.steps <= MAX_EPISODE_STEPS,
            "episode.duration / episode.dt",
            f"{self.duration:g} / {self.dt:g} = {self.duration / self.dt:.6g} steps",
            f"at most {MAX_EPISODE_STEPS:,} steps",
        )

    @property
    def steps(self) -> int:
        return self.max_cycles or max(1, round(self.duration / self.dt))


@dataclass(frozen=True)
class RewardConfig:
    """Per follower and step: ``-formation * sum_j |e_j| - visibility * (leaders out of view)
    - effort * |a|^2`` with ``a`` the normalised action, ``e_j = ||r_j|| - d_j``."""

    formation: float = 1.0
    visibility: float = 1.0
    effort: float = 0.01

    def __post_init__(self) -> None:
        for name in ("formation", "visibility", "effort"):
            v = getattr(self, name)
            _bounded(v, f"reward.{name}", 0, 1e6, "a weight >= 0")


@dataclass(frozen=True)
class EstimatorConfig:
    """How a follower tracks its leaders from its images (``safety.estimation``).

    ``method = "difference"``: the leader velocity from two successive frames and odometry
    (Sec. 3.2), optionally smoothed (``smoothing`` = weight of the previous estimate);
    ``"extrapolate"``: the two-frame velocity extrapolated by the change since the previous
    pair to the middle of the coming step (``2 w_k - w_{k-1}``, aware of the leader's
    acceleration; no smoothing);
    ``"kalman"``: a constant-velocity Kalman filter with odometry as the known input, leader
    acceleration noise ``accel_std`` (m/s^2) and pixel noise from ``[noise]``. A leader missed
    for at most ``coast_frames`` frames is carried forward by dead reckoning and still counts as
    tracked (rows of the shield); a longer gap drops it until it is seen again."""

    method: str = "difference"
    smoothing: float = 0.0
    accel_std: float = 2.0
    coast_frames: int = 5

    def __post_init__(self) -> None:
        _check(
            self.method in ("difference", "kalman", "extrapolate"),
            "estimator.method",
            self.method,
            "'difference', 'kalman' or 'extrapolate'",
        )
        _check(
            _finite(self.smoothing) and 0 <= self.smoothing < 1,
            "estimator.smoothing",
            self.smoothing,
            "a weight in [0, 1)",
        )
        _bounded(
            self.accel_std, "estimator.accel_std", 0, 1000, "> 0 (m/s^2)", "m/s^2", open_lo=True
        )
        _check(
            _int(self.coast_frames) and 0 <= self.coast_frames <= 1000,
            "estimator.coast_frames",
            self.coast_frames,
            "an integer in [0, 1000]",
        )


@dataclass(frozen=True)
class ShieldConfig:
    """The CBF-QP of eq. (13); see ``safety.filter`` for the meaning of each field.

    ``cbf_rate`` is the rate of the class-K function ``alpha(h) = cbf_rate h`` (the paper's
    gamma; renamed so it is not mistaken for PPO's discount ``train.gamma``; ``shield.gamma`` is
    refused with a message naming the new field). ``condition = "discrete"`` enforces
    ``h(r_{k+1}) >= margin + (1 - cbf_rate dt)(h - margin)`` on the exact one-step prediction
    (linearised ``iterations`` times); ``"continuous"`` is eq. (13) as written.
    ``observe = "camera"`` uses only what the follower measures (tracked by
    ``[estimator]``); ``"ground_truth"`` the true relative state and leader velocity (ablation).
    ``robust`` tightens the discrete condition by that many standard deviations of the
    predicted barrier, from the estimator's covariance (0: off). ``follower_leader_accel``
    (m/s^2) bounds how hard a leader that is itself a follower may manoeuvre between two frames:
    the discrete condition is tightened against a displacement of up to ``1.5 a dt^2`` of those
    leaders, whose next move a camera cannot predict (0: off; combined with ``robust``, see
    ``safety.barrier.barrier_tightening``). Without it a manoeuvring R2 pushed R3's barrier
    below zero on random_triangle (1 seed in 10, nominal controller); with 10 m/s^2 no
    violation remained in 5 scenarios x 2 policies x 10 seeds. ``margin`` is in barrier units:
    with k = 4, h = 0.05 sits 1.3% of the half-width inside the image edge. With ``recovery``
    a follower that has lost a leader (no row) is proposed, instead of its policy's input, to
    stop translating and turn towards the leader's last estimated bearing at up to
    ``recovery_turn_rate`` (rad/s) until it sees it again; its other leader's row still holds."""

    cbf_rate: float = 2.0
    margin: float = 0.05
    condition: str = "discrete"
    iterations: int = 2
    solver: str = SOLVER_EXACT
    slack_weight: float = 1e4
    observe: str = "camera"
    robust: float = 2.0
    follower_leader_accel: float = 10.0
    recovery: bool = True
    recovery_turn_rate: float = 1.0

    def __post_init__(self) -> None:
        _bounded(
            self.cbf_rate, "shield.cbf_rate", 0, 1000, "alpha(h) = cbf_rate h with cbf_rate > 0",
            "1/s", open_lo=True,
        )  # fmt: skip
        _check(
            _finite(self.margin) and 0 <= self.margin < 1,
            "shield.margin",
            self.margin,
            "a barrier margin in [0, 1)",
        )
        _check(
            self.condition in ("discrete", "continuous"),
            "shield.condition",
            self.condition,
            "'discrete' or 'continuous'",
        )
        _check(
            _int(self.iterations) and 1 <= self.iterations <= 10,
            "shield.iterations",
            self.iterations,
            "an integer in [1, 10]",
        )
        _check(
            isinstance(self.solver, str) and self.solver != "",
            "shield.solver",
            self.solver,
            "'exact' or a qpsolvers solver name",
        )
        _bounded(self.slack_weight, "shield.slack_weight", 0, 1e12, "> 0", open_lo=True)
        _check(
            self.observe in ("camera", "ground_truth"),
            "shield.observe",
            self.observe,
            "'camera' or 'ground_truth'",
        )
        _check(
            _finite(self.robust) and 0 <= self.robust <= 10,
            "shield.robust",
            self.robust,
            "a number of standard deviations in [0, 10]",
        )
        _bounded(
            self.follower_leader_accel, "shield.follower_leader_accel", 0, 1000,
            ">= 0 (m/s^2, 0: off)", "m/s^2",
        )  # fmt: skip
        _check(isinstance(self.recovery, bool), "shield.recovery", self.recovery, "true or false")
        _check(
            _finite(self.recovery_turn_rate) and self.recovery_turn_rate > 0,
            "shield.recovery_turn_rate",
            self.recovery_turn_rate,
            "> 0 (rad/s)",
        )


@dataclass(frozen=True)
class ContractConfig:
    """The assumptions under which the shield promises ``h >= 0`` for every leader whose QP was
    feasible (``safety.filter`` derives the tightening from them; README, "The contract").

    The scripted leader: speed at most ``leader_speed`` (m/s), acceleration (centripetal
    included) at most ``leader_accel`` (m/s^2), heading rate at most ``leader_turn_rate``
    (rad/s); a leader that is itself a follower is bounded by ``shield.follower_leader_accel``.
    The camera: pixel noise of standard deviation at most ``pixel_std`` (px), at most
    ``missed_frames`` consecutive missed detections, a latency of at most ``delay_frames``
    frames, a focal length assumed within ``[focal_scale_min, focal_scale_max]`` of the true
    one, and a time step of at most ``max_dt`` (s). Camera fields left unset take the
    scenario's own ``[noise]`` (and ``estimator.coast_frames``): the contract then covers
    exactly the camera the scenario simulates. A scenario outside its contract is rejected
    before any step, naming the field."""

    leader_speed: float = 1.5
    leader_accel: float = 1.0
    leader_turn_rate: float = 1.0
    pixel_std: float | None = None
    missed_frames: int | None = None
    delay_frames: int | None = None
    focal_scale_min: float | None = None
    focal_scale_max: float | None = None
    max_dt: float = 0.1

    def __post_init__(self) -> None:
        for name, unit in (("leader_speed", "m/s"), ("leader_accel", "m/s^2"),
                           ("leader_turn_rate", "rad/s")):  # fmt: skip
            v = getattr(self, name)
            _check(_finite(v) and v >= 0, f"contract.{name}", v, f"a bound >= 0 ({unit})")
        if self.pixel_std is not None:
            _check(
                _finite(self.pixel_std) and self.pixel_std >= 0,
                "contract.pixel_std",
                self.pixel_std,
                "a standard deviation >= 0 (pixels)",
            )
        for name in ("missed_frames", "delay_frames"):
            v = getattr(self, name)
            if v is not None:
                _check(_int(v) and 0 <= v <= 100, f"contract.{name}", v, "an integer in [0, 100]")
        for name in ("focal_scale_min", "focal_scale_max"):
            v = getattr(self, name)
            if v is not None:
                _check(_finite(v) and 0.1 <= v <= 10, f"contract.{name}", v, "a ratio in [0.1, 10]")
        lo, hi = self.focal_scale_min, self.focal_scale_max
        if lo is not None and hi is not None:
            _check(lo <= hi, "contract.focal_scale_min", lo, f"<= contract.focal_scale_max = {hi}")
        _check(
            _finite(self.max_dt) and 0 < self.max_dt <= 1,
            "contract.max_dt",
            self.max_dt,
            "a step in (0, 1] s",
        )


@dataclass(frozen=True)
class Contract:
    """``ContractConfig`` resolved against its scenario: every bound a number (``resolve``)."""

    leader_speed: float
    leader_accel: float
    leader_turn_rate: float
    follower_accel: float
    pixel_std: float
    round_pixels: bool
    missed_frames: int
    delay_frames: int
    focal_scale_min: float
    focal_scale_max: float
    max_dt: float

    @property
    def focal_error(self) -> float:
        """The largest relative error of the assumed focal length, ``max |1 - s|``."""
        return max(abs(1.0 - self.focal_scale_min), abs(1.0 - self.focal_scale_max))


def resolve_contract(config: ScenarioConfig) -> Contract:
    """The scenario's contract with its unset camera fields taken from ``[noise]``, checked
    against the scenario: a scenario that breaks its own contract fails naming the field."""
    c, noise = config.contract, config.noise
    pick = lambda v, default: default if v is None else v  # noqa: E731
    out = Contract(
        leader_speed=c.leader_speed,
        leader_accel=c.leader_accel,
        leader_turn_rate=c.leader_turn_rate,
        follower_accel=config.shield.follower_leader_accel,
        pixel_std=pick(c.pixel_std, noise.pixel_std),
        round_pixels=noise.round_pixels,
        missed_frames=pick(c.missed_frames, config.estimator.coast_frames),
        delay_frames=pick(c.delay_frames, noise.delay_frames),
        focal_scale_min=pick(c.focal_scale_min, min(noise.focal_scale, 1.0)),
        focal_scale_max=pick(c.focal_scale_max, max(noise.focal_scale, 1.0)),
        max_dt=c.max_dt,
    )
    speed, accel, turn = trajectory_bounds(config.leader)
    slack = 1e-9  # sampled bounds of an exactly bounded path may round above the bound
    for name, value, bound in (
        ("leader_speed", speed, out.leader_speed),
        ("leader_accel", accel, out.leader_accel),
        ("leader_turn_rate", turn, out.leader_turn_rate),
    ):
        _check(
            value <= bound * (1 + slack) + slack,
            f"contract.{name}",
            bound,
            f"a bound >= the scenario's leader ({config.leader.trajectory}) {value:.4g}"
            + ("; its corners are sharp: set leader.turn_rate" if math.isinf(value) else ""),
        )
    _check(
        noise.pixel_std <= out.pixel_std,
        "contract.pixel_std",
        out.pixel_std,
        f"a bound >= noise.pixel_std = {noise.pixel_std}",
    )
    _check(
        noise.delay_frames <= out.delay_frames,
        "contract.delay_frames",
        out.delay_frames,
        f"a bound >= noise.delay_frames = {noise.delay_frames}",
    )
    _check(
        out.missed_frames <= config.estimator.coast_frames,
        "contract.missed_frames",
        out.missed_frames,
        f"at most estimator.coast_frames = {config.estimator.coast_frames} (the tracker "
        "drops a leader after that many missed frames)",
    )
    _check(
        out.focal_scale_min <= noise.focal_scale <= out.focal_scale_max,
        "contract.focal_scale_min",
        (out.focal_scale_min, out.focal_scale_max),
        f"a range holding noise.focal_scale = {noise.focal_scale}",
    )
    _check(
        config.episode.dt <= out.max_dt,
        "contract.max_dt",
        out.max_dt,
        f"a bound >= episode.dt = {config.episode.dt}",
    )
    return out


@dataclass(frozen=True)
class ControllerConfig:
    """The nominal controller, eq. (14) with ``f_i = gain sum_j (||r_j||^2 - d_j^2) r_j``."""

    gain: float = 0.5
    feedforward: bool = False

    def __post_init__(self) -> None:
        _bounded(self.gain, "controller.gain", 0, 1000, "> 0", open_lo=True)
        _check(
            isinstance(self.feedforward, bool),
            "controller.feedforward",
            self.feedforward,
            "true or false",
        )


@dataclass(frozen=True)
class ScenarioConfig:
    name: str = "custom"
    description: str = ""
    formation: FormationConfig = field(
        default_factory=lambda: FormationConfig(edges=(("R2", "R1", 2.8),))
    )
    initial: InitialConfig = field(default_factory=InitialConfig)
    leader: LeaderConfig = field(default_factory=LeaderConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    barrier: BarrierConfig = field(default_factory=BarrierConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    shield: ShieldConfig = field(default_factory=ShieldConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    contract: ContractConfig = field(default_factory=ContractConfig)

    def __post_init__(self) -> None:
        formation = self.formation.build()
        object.__setattr__(self, "_formation", formation)
        check_recorded(self.episode.steps, len(formation.names), 1, "")
        object.__setattr__(self, "_contract", resolve_contract(self))
        followers = ", ".join(formation.names[i] for i in formation.followers)
        for name, _ in self.initial.poses:
            _check(
                name in formation.names and name != formation.names[formation.leader],
                f"initial.poses.{name}",
                name,
                f"a follower's name, one of {followers} (the leader's pose comes from [leader])",
            )

    def drive(self) -> Drive:
        """The followers' input box and control period, the one place ``episode.dt`` is read
        for the maths (the env, the tracker and the filter all take it from here)."""
        return Drive(np.array(self.robot.lower), np.array(self.robot.upper), self.episode.dt)

    @property
    def resolved_contract(self) -> Contract:
        """``[contract]`` with every bound a number, checked against this scenario."""
        return self._contract

    @property
    def formation_graph(self):
        """The validated ``Formation`` built from ``[formation]``."""
        return self._formation

    def to_dict(self) -> dict[str, Any]:
        """Plain data (TOML-compatible apart from ``inf``), e.g. to save a resolved config."""
        out = dataclasses.asdict(self)
        out["initial"]["poses"] = {n: list(p) for n, p in self.initial.poses}
        return out


def check_recorded(steps: int, robots: int, copies: int, where: str) -> None:
    """Episode steps x robots x copies within ``MAX_RECORDED``, the memory budget of a recorded
    rollout, or a ``ConfigError`` giving the product and the budget."""
    n = steps * robots * copies
    if n > MAX_RECORDED:
        parts = "steps x robots" + (" x copies" if copies > 1 or where else "")
        nums = f"{steps:,} x {robots}" + (f" x {copies}" if copies > 1 or where else "")
        raise ConfigError(
            f"{where}episode {parts}: expected at most {MAX_RECORDED:,} (the memory budget of a "
            f"recorded rollout, about 1.6 GB), got {nums} = {n:,}; shorten the episode "
            "(episode.duration, episode.max_cycles)" + (" or run fewer copies" if where else "")
        )


SECTIONS = {f.name: f.type for f in dataclasses.fields(ScenarioConfig)}

#: fields that were renamed: ``{(section, old): new}``; the old name is refused naming the new
RENAMED = {("shield", "gamma"): "cbf_rate"}


#: the loader's names, kept importable from here (``visform_env.scenario`` imports this module,
#: so they are looked up on first use rather than imported at the top)
_LOADER = ("SCENARIO_DIR", "apply", "list_scenarios", "load_scenario", "overrides_to_data",
           "parse_override", "scenario_path", "tomllib")  # fmt: skip


def __getattr__(name: str) -> Any:
    if name in _LOADER:
        from visform_env import scenario

        return getattr(scenario, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
