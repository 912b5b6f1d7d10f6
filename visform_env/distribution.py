"""A distribution of scenarios: random formations, leader motions, start poses and camera noise.

Declared in TOML like a scenario, in one ``[distribution]`` table (``load_distribution``)::

    [distribution]
    name = "generalist"
    base = "paper_triangle"          # every field not drawn comes from this scenario
    sets = ["episode.duration=20.0"] # overrides applied to the base first
    robots = [3, 10]                 # robots per formation, leader included (inclusive)
    row_step = [1.2, 2.4]            # m between a robot and the one ahead of it, along -x
    lateral = [0.6, 1.6]             # m, the largest sideways offset of a robot, +-
    trajectories = ["circle", "line", "figure_eight"]
    speed = [0.3, 0.9]               # m/s
    radius = [4.0, 15.0]             # m, circle radius
    size = [6.0, 12.0]               # m, figure-eight size
    position_std = [0.0, 0.3]        # m, random start poses around the shape (initial.random)
    heading_std_deg = [0.0, 10.0]
    pixel_std = [0.0, 0.0]           # px, camera noise (0: off)

Every ``[lo, hi]`` is drawn uniformly (``robots`` as an integer); ``trajectories`` uniformly
among the names. A formation is a point set built front to back (each robot ``row_step``
behind the previous one, ``lateral`` to either side) and turned into a graph by
``Formation.from_points`` (Proposition 1, the leaders' bearing limits of ``[formation]``).

Invalid draws are resampled, documented here: a point set ``from_points`` refuses (no pair of
leaders within the bearing limits), or a start where a follower does not see its leaders (the
shape's own poses checked by ``FormationCore``, then one seeded random start). After
``max_tries`` refused draws ``sample`` raises ``DistributionError`` naming the last reason,
so a distribution that cannot produce valid scenarios fails before training, not during it.
``sample(rng)`` is seeded by the generator passed in: the same seed, the same scenarios.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from visform_env.config import TRAJECTORIES, ConfigError, ScenarioConfig
from visform_env.formation import Formation, FormationError
from visform_env.scenario import apply, load_scenario, read_scenario_text, tomllib

#: Trajectories a distribution may draw (waypoints need a path, not a range).
DRAWABLE = tuple(t for t in TRAJECTORIES if t != "waypoints")
#: Most robots in a drawn formation.
MAX_ROBOTS = 64


class DistributionError(ConfigError):
    """A scenario distribution that is malformed or cannot produce a valid scenario."""


def _range(path: str, v: Any, lo: float, hi: float, integer: bool = False) -> None:
    ok = (
        isinstance(v, tuple)
        and len(v) == 2
        and all(
            not isinstance(x, bool) and isinstance(x, int if integer else (int, float)) for x in v
        )
        and all(math.isfinite(x) and lo <= x <= hi for x in v)
        and v[0] <= v[1]
    )
    if not ok:
        kind = "integers" if integer else "numbers"
        raise DistributionError(
            f"distribution.{path}: expected [low, high], {kind} with {lo:g} <= low <= high <= "
            f"{hi:g}, got {list(v) if isinstance(v, tuple) else v!r}"
        )


@dataclass(frozen=True)
class ScenarioDistribution:
    """The fields of a ``[distribution]`` table (see the module notes), validated here."""

    name: str = "distribution"
    base: str = "paper_triangle"
    sets: tuple[str, ...] = ()
    robots: tuple[int, int] = (3, 10)
    row_step: tuple[float, float] = (1.2, 2.4)
    lateral: tuple[float, float] = (0.6, 1.6)
    trajectories: tuple[str, ...] = ("circle", "line", "figure_eight")
    speed: tuple[float, float] = (0.3, 0.9)
    radius: tuple[float, float] = (4.0, 15.0)
    size: tuple[float, float] = (6.0, 12.0)
    position_std: tuple[float, float] = (0.0, 0.3)
    heading_std_deg: tuple[float, float] = (0.0, 10.0)
    pixel_std: tuple[float, float] = (0.0, 0.0)
    max_tries: int = 200

    def __post_init__(self) -> None:
        for name in ("name", "base"):
            v = getattr(self, name)
            if not isinstance(v, str) or not v.strip():
                raise DistributionError(f"distribution.{name}: expected a name, got {v!r}")
        if not isinstance(self.sets, tuple) or not all(isinstance(s, str) for s in self.sets):
            raise DistributionError(
                f"distribution.sets: expected a list of 'section.field=value', got {self.sets!r}"
            )
        _range("robots", self.robots, 2, MAX_ROBOTS, integer=True)
        _range("row_step", self.row_step, 0.5, 20.0)
        _range("lateral", self.lateral, 0.0, 20.0)
        _range("speed", self.speed, 0.0, 100.0)
        _range("radius", self.radius, 0.5, 1e4)
        _range("size", self.size, 0.5, 1e4)
        _range("position_std", self.position_std, 0.0, 100.0)
        _range("heading_std_deg", self.heading_std_deg, 0.0, 360.0)
        _range("pixel_std", self.pixel_std, 0.0, 1000.0)
        bad = [t for t in self.trajectories if t not in DRAWABLE] if isinstance(
            self.trajectories, tuple
        ) else [self.trajectories]  # fmt: skip
        if bad or not self.trajectories:
            raise DistributionError(
                f"distribution.trajectories: expected a non-empty list of {', '.join(DRAWABLE)}, "
                f"got {self.trajectories!r}"
            )
        m = self.max_tries
        if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= 100_000:
            raise DistributionError(
                f"distribution.max_tries: expected an integer in [1, 100000], got {m!r}"
            )
        try:
            base = load_scenario(self.base, self.sets)
        except ConfigError as e:
            raise DistributionError(f"distribution.base / distribution.sets: {e}") from None
        object.__setattr__(self, "_base", base)

    @property
    def base_config(self) -> ScenarioConfig:
        return self._base

    def to_dict(self) -> dict[str, Any]:
        """The table's fields, and the resolved base scenario every draw starts from."""
        out = dataclasses.asdict(self)
        out["base_scenario"] = self.base_config.to_dict()
        return out

    # ------------------------------------------------------------------ sampling

    def sample_points(self, rng: np.random.Generator, robots: int) -> np.ndarray:
        """``(robots, 2)`` points front (the leader, at the origin) to back, each robot
        ``row_step`` behind the one before and ``lateral`` to the side opposite to it."""
        pts = np.zeros((robots, 2))
        side = 1.0 if rng.integers(2) else -1.0
        for i in range(1, robots):
            # sides alternate, so a robot's two nearest robots ahead are apart, not in line
            pts[i, 0] = pts[i - 1, 0] - rng.uniform(*self.row_step)
            pts[i, 1] = side * rng.uniform(*self.lateral)
            side = -side
        return pts

    def sample(
        self, rng: np.random.Generator, robots: int | None = None, name: str | None = None
    ) -> ScenarioConfig:
        """One valid scenario (resampling invalid draws, see the module notes); ``robots``
        fixes the formation's size (within ``robots``' range)."""
        if robots is not None and not self.robots[0] <= robots <= self.robots[1]:
            raise DistributionError(
                f"robots: expected a count in distribution.robots {list(self.robots)}, got "
                f"{robots!r}"
            )
        reason = ""
        for _ in range(self.max_tries):
            n = int(rng.integers(self.robots[0], self.robots[1] + 1)) if robots is None else robots
            try:
                return self._draw(rng, n, name)
            except (FormationError, ValueError, RuntimeError) as e:
                reason = str(e)
        raise DistributionError(
            f"distribution {self.name!r}: no valid scenario in {self.max_tries} draws (the last "
            f"refused: {reason}); widen distribution.row_step / lateral, narrow robots, or "
            "raise max_tries"
        )

    def _draw(self, rng: np.random.Generator, robots: int, name: str | None) -> ScenarioConfig:
        from visform_env.batched import BatchedFormationEnv
        from visform_env.core import FormationCore

        base = self.base_config
        pts = self.sample_points(rng, robots)
        Formation.from_points(  # refused point sets fail here, with the reason
            pts, min_angle_deg=base.formation.min_angle_deg,
            max_angle_deg=base.formation.max_angle_deg,
        )  # fmt: skip
        kind = self.trajectories[int(rng.integers(len(self.trajectories)))]
        leader: dict[str, Any] = {"trajectory": kind, "speed": float(rng.uniform(*self.speed))}
        if kind == "circle":
            r = float(rng.uniform(*self.radius))
            cw = bool(rng.integers(2))
            # start at the origin heading +x, the formation behind in -x
            leader.update(center=[0.0, -r if cw else r], radius=r, clockwise=cw,
                          start_angle_deg=90.0 if cw else -90.0)  # fmt: skip
        elif kind == "figure_eight":
            leader.update(start=[0.0, 0.0], size=float(rng.uniform(*self.size)), heading_deg=0.0)
        else:
            leader.update(start=[0.0, 0.0], heading_deg=0.0)
        data = {
            "name": name or f"{self.name}_{robots}",
            "formation": {"points": [list(map(float, p)) for p in pts]},
            "leader": leader,
            "initial": {"random": False, "poses": {}},
            "noise": {"pixel_std": float(rng.uniform(*self.pixel_std))},
        }
        cfg = apply(base, data)
        FormationCore(cfg)  # the shape's own start: every follower sees its leaders
        pos_std = float(rng.uniform(*self.position_std))
        cfg = apply(cfg, {"initial": {"random": True, "position_std": pos_std,
                                      "heading_std_deg": float(rng.uniform(
                                          *self.heading_std_deg))}})  # fmt: skip
        BatchedFormationEnv(cfg, 1).reset(seed=int(rng.integers(2**31)))  # a random start
        return cfg


def _as_tuples(table: dict[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}


def is_distribution(path: str | Path) -> bool:
    """Whether ``path`` is a ``.toml`` file with a ``[distribution]`` table."""
    p = Path(path)
    if p.suffix != ".toml" or not p.is_file():
        return False
    try:
        return "distribution" in tomllib.loads(read_scenario_text(p))
    except (tomllib.TOMLDecodeError, ConfigError):
        return False


def load_distribution(path: str | Path) -> ScenarioDistribution:
    """The ``[distribution]`` table of a TOML file (unknown fields named)."""
    p = Path(path)
    try:
        data = tomllib.loads(read_scenario_text(p))
    except tomllib.TOMLDecodeError as e:
        raise DistributionError(f"{p}: not valid TOML: {e}") from e
    table = data.get("distribution")
    if not isinstance(table, dict):
        raise DistributionError(f"{p}: no [distribution] table")
    names = [f.name for f in dataclasses.fields(ScenarioDistribution)]
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise DistributionError(
            f"{p}: distribution.{unknown[0]}: unknown field; [distribution] has {', '.join(names)}"
        )
    table.setdefault("name", p.stem)
    try:
        return ScenarioDistribution(**_as_tuples(table))
    except ConfigError as e:
        raise DistributionError(f"{p}: {e}") from e


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)  # inf, -inf and nan are TOML too
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")  # pragma: no cover - the schema has none


def scenario_toml(cfg: ScenarioConfig) -> str:
    """A scenario as a TOML file ``load_scenario`` reads back to an equal config (every field
    written; unset optional fields left out), e.g. to keep a drawn held-out scenario."""
    data = cfg.to_dict()
    lines = [f"name = {_toml_value(data.pop('name'))}",
             f"description = {_toml_value(data.pop('description'))}"]  # fmt: skip
    for section, table in data.items():
        lines.append(f"\n[{section}]")
        nested = []
        for key, value in table.items():
            if value is None or (section == "formation" and not value and key != "scale"):
                continue
            if isinstance(value, dict):
                nested.append((key, value))
            else:
                lines.append(f"{key} = {_toml_value(value)}")
        for key, sub in nested:
            lines.append(f"\n[{section}.{key}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in sub.items()]
    return "\n".join(lines) + "\n"


def write_heldout(
    dist: ScenarioDistribution,
    sizes: list[int],
    seed: int,
    folder: str | Path,
    progress: Callable[[Path], None] | None = None,
) -> list[Path]:
    """One scenario per size in ``sizes``, drawn with ``seed`` (apart from training's seeds),
    written as ``<folder>/heldout_<i>_<robots>.toml`` (atomically); returns the paths.
    ``progress`` is called with each path once it is written."""
    from visform_env.io import write_text

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for i, n in enumerate(sizes):
        name = f"heldout_{i}_{n}"
        cfg = dist.sample(rng, n, name=name)
        cfg = apply(cfg, {"description": f"drawn from distribution {dist.name!r}, seed {seed}"})
        write_text(folder / f"{name}.toml", scenario_toml(cfg))
        paths.append(folder / f"{name}.toml")
        if progress is not None:
            progress(paths[-1])
    return paths
