"""The scenario's physical sections: ``[bodies]`` (robot sizes) and ``[collision]`` (the shield's
collision rows, ``visform.safety.collision``), and the checks that tie them to the formation.

Part of the schema of ``visform_env.config`` (which assembles ``ScenarioConfig``), validated in
the same way. ``check_bodies`` runs when a scenario is built, before any step: a per-robot
override naming no robot, a desired distance (edge) or a place in the formation's shape closer
than the two bodies (and, with ``[collision]`` on, its margin and lookaheads) allow, and a
sensing range too short to see a robot before it can reach the barrier are errors naming the
robots or the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from visform_env.checks import bounded, check, is_finite
from visform_env.range_sensor import RangeSensor, scan_period

if TYPE_CHECKING:  # pragma: no cover
    from visform_env.config import ScenarioConfig

#: ``collision.sensing``: the simulator's positions (the ideal-sensor ablation) or a range
#: sensor (``visform_env.range_sensor``).
SENSING = ("ground_truth", "range")
#: ``collision.neighbours``: how a follower bounds another follower's motion over a step.
NEIGHBOURS = ("reciprocal", "worst_case")


@dataclass(frozen=True)
class BodiesConfig:
    """Every robot's body, an upright cylinder: ``radius`` and ``height`` (m), ``robots`` a list
    of ``[name, radius, height]`` for robots that differ. ``camera_height`` is the optical
    centre's height above the ground (m); the feature point sits ``camera.feature_height``
    above it. 0.15 m x 0.4 m is a small wheeled robot with a mast; the camera at 0.2 m lets a
    body hide a leader's feature point when it stands in the nearer 40% of the line of sight
    (``visform_env.occlusion``)."""

    radius: float = 0.15
    height: float = 0.4
    camera_height: float = 0.2
    robots: tuple[tuple[str, float, float], ...] = ()

    def __post_init__(self) -> None:
        bounded(self.radius, "bodies.radius", 0, 100, "a radius > 0 (m)", "m", open_lo=True)
        bounded(self.height, "bodies.height", 0, 100, "a height > 0 (m)", "m", open_lo=True)
        bounded(self.camera_height, "bodies.camera_height", 0, 100, "a height >= 0 (m)", "m")
        for entry in self.robots:
            name = entry[0] if entry else "?"
            check(
                len(entry) == 3 and all(is_finite(x) and 0 < x <= 100 for x in entry[1:]),
                f"bodies.robots.{name}",
                entry,
                "[name, radius, height] with a radius and a height > 0 (m) and at most 100",
            )

    def arrays(self, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Radii and heights ``(R,)`` in ``names`` order, the overrides applied."""
        radius = np.full(len(names), float(self.radius))
        height = np.full(len(names), float(self.height))
        for name, r, h in self.robots:
            if name in names:
                radius[names.index(name)], height[names.index(name)] = r, h
        return radius, height


@dataclass(frozen=True)
class CollisionConfig:
    """The collision rows of the shield (``visform.safety.collision``): a barrier keeping every two
    bodies at least ``margin`` (m) apart, for the robots within ``sensing_range`` (m) of a
    follower, whose positions a range sensor gives (``sensing = "ground_truth"``); each
    follower is represented by a point ``lookahead`` (m) ahead of its axle, which its input
    moves in any direction. 0.05 m of margin absorbs the float32 action's rounding; 0.1 m of
    lookahead gives a sideways authority of ``lookahead * omega_max`` = 0.2 m/s at the
    defaults, for 0.2 m of inflation per pair. ``enabled = false`` drops the rows (the paper's
    two scenarios).

    ``sensing = "range"``: positions come from a range-and-bearing sensor instead of the
    simulator (``visform_env.range_sensor``): Gaussian errors of ``range_std`` (m) and
    ``bearing_std_deg`` clipped at ``noise_bound`` standard deviations (the stated error bound
    the rows' margin is derived from), each robot missed with probability ``dropout`` per scan,
    ``scan_rate`` scans per second (a rate above the control rate scans every step); a robot
    missed on more than ``max_missed`` scans in a row is forgotten. ``leader_velocity_sigmas``
    is how many standard deviations of the tracker's velocity covariance bound its error about
    the scripted leader (``visform.safety.collision``). ``neighbours``: another follower meets
    its half of the pair's condition (``"reciprocal"``, it runs the same shield) or may move
    anywhere within its speed bound (``"worst_case"``)."""

    enabled: bool = True
    margin: float = 0.05
    sensing_range: float = 3.0
    sensing: str = "ground_truth"
    lookahead: float = 0.1
    range_std: float = 0.01
    bearing_std_deg: float = 0.5
    noise_bound: float = 3.0
    dropout: float = 0.0
    scan_rate: float = 20.0
    max_missed: int = 2
    leader_velocity_sigmas: float = 3.0
    neighbours: str = "reciprocal"

    @property
    def mode(self) -> str:
        """The collision rows' sensing as reports name it per cell: ``sensing``, or ``"off"``
        where the rows are (the stress grid's and the benchmark's ``sensing`` column)."""
        return self.sensing if self.enabled else "off"

    def __post_init__(self) -> None:
        check(isinstance(self.enabled, bool), "collision.enabled", self.enabled, "true or false")
        bounded(self.margin, "collision.margin", 0, 100, "a distance >= 0 (m)", "m")
        bounded(
            self.sensing_range, "collision.sensing_range", 0, 1000, "a range > 0 (m)", "m",
            open_lo=True,
        )  # fmt: skip
        check(
            self.sensing in SENSING,
            "collision.sensing",
            self.sensing,
            "'ground_truth' (the simulator's positions) or 'range' (a range-and-bearing sensor)",
        )
        bounded(self.lookahead, "collision.lookahead", 0, 10, "a distance > 0 (m)", "m",
                open_lo=True)  # fmt: skip
        bounded(self.range_std, "collision.range_std", 0, 10, "a standard deviation >= 0 (m)",
                "m")  # fmt: skip
        bounded(self.bearing_std_deg, "collision.bearing_std_deg", 0, 30,
                "a standard deviation >= 0 (deg)", "deg")  # fmt: skip
        bounded(self.noise_bound, "collision.noise_bound", 0, 10,
                "a number of standard deviations > 0", open_lo=True)  # fmt: skip
        bounded(self.dropout, "collision.dropout", 0, 0.99, "a probability >= 0")
        bounded(self.scan_rate, "collision.scan_rate", 0, 1e4, "a rate > 0 (Hz)", "Hz",
                open_lo=True)  # fmt: skip
        bounded(self.max_missed, "collision.max_missed", 0, 1000, "a number of scans >= 0",
                integer=True)  # fmt: skip
        bounded(self.leader_velocity_sigmas, "collision.leader_velocity_sigmas", 0, 100,
                "a number of standard deviations >= 0")  # fmt: skip
        check(self.neighbours in NEIGHBOURS, "collision.neighbours", self.neighbours,
              "'reciprocal' or 'worst_case'")  # fmt: skip

    def sensor(self, dt: float) -> RangeSensor:
        """The range sensor these fields state, for a control period ``dt`` (s)."""
        return RangeSensor(
            sensing_range=float(self.sensing_range), range_std=float(self.range_std),
            bearing_std=math.radians(self.bearing_std_deg), bound=float(self.noise_bound),
            dropout=float(self.dropout), period=scan_period(self.scan_rate, dt),
        )  # fmt: skip


def clearance(config: ScenarioConfig, start: bool = False) -> float:
    """What two robots' centres must keep beyond the sum of their radii: the collision rows'
    margin and both lookaheads with ``[collision]`` on (their barrier C2 is on the points ahead
    of the axles, ``visform.safety.collision``), else 0. At the ``start`` the barrier must hold
    whatever the headings: the points may sit a lookahead closer each, ``margin + 4 l``."""
    c = config.collision
    return c.margin + (4.0 if start else 2.0) * c.lookahead if c.enabled else 0.0


def check_bodies(config: ScenarioConfig, leader_speed: float) -> None:
    """The scenario-wide checks of ``[bodies]`` and ``[collision]`` (the module docstring);
    ``leader_speed`` is the leader's largest speed (``trajectory_bounds``)."""
    f = config.formation_graph
    names = tuple(f.names)
    for entry in config.bodies.robots:
        check(entry[0] in names, f"bodies.robots.{entry[0]}", entry[0],
              f"a robot's name, one of {', '.join(names)}")  # fmt: skip
    radius, _ = config.bodies.arrays(names)
    extra = clearance(config)
    why = " + the collision margin and lookaheads" if extra else ""
    for e, (i, j) in enumerate(f.edges):
        need = radius[i] + radius[j] + extra
        check(
            f.distances[e] >= need,
            f"formation: edge {f.edge_name(e)}",
            f.distances[e],
            f"a desired distance >= {need:.3g} m (the two bodies' radii{why})",
        )
    pos = np.asarray(f.positions, dtype=float)
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            gap = float(np.hypot(*(pos[i] - pos[j])))
            need = radius[i] + radius[j] + extra
            check(
                gap >= need,
                f"formation: robots {names[i]} and {names[j]}",
                round(gap, 4),
                f"places at least {need:.3g} m apart (the two bodies' radii{why}); scale the "
                "formation up or the bodies down",
            )
    c = config.collision
    if not c.enabled:
        return
    r = config.robot
    point_speed = math.hypot(max(r.v_max, -r.v_min), c.lookahead * r.omega_max)
    dt = config.drive().dt
    closing = (point_speed + max(point_speed, leader_speed)) * dt
    sensed = ""
    if c.sensing == "range":
        sensor = c.sensor(dt)
        # a robot entering range is detected within max_missed + 1 scans; until then it may
        # close in; and the measured position may be eps(range) + a lookahead off
        closing *= sensor.period * (c.max_missed + 1)
        extra += float(sensor.error_bound(c.sensing_range)) + c.lookahead
        sensed = (f", the sensor's error bound at that range and {c.max_missed + 1} scans of "
                  f"{sensor.period} step(s)")
    need = 2.0 * float(radius.max()) + extra + closing
    check(
        c.sensing_range > need,
        "collision.sensing_range",
        c.sensing_range,
        f"a range > {need:.3g} m (two bodies, the margin and lookaheads, and one step of "
        f"closing speed{sensed}: a robot must not enter range inside the barrier)",
    )
    check(
        config.shield.cbf_rate * dt <= 1.0,
        "shield.cbf_rate",
        config.shield.cbf_rate,
        f"at most 1 / episode.dt = {1.0 / dt:.3g} with [collision] on (the "
        "discrete barrier (1 - cbf_rate dt) h must stay >= 0)",
    )
