"""The benchmark's plan: what runs, decided and validated before any work.

The spec (``BenchmarkSpec``: scenarios, policies, seeds, sweeps), the camera and leader sweeps
(``SWEEPS``), and ``plan_benchmark``, which resolves it into cells (one ``(scenario, policy,
sweep, value)`` each, keyed by a hash of what it computes) and the distinct rollouts (``Job``)
behind them. Policy names go through ``visform.train.registry``, the one grammar the CLI also uses.

(Near 500 lines: ``plan_benchmark`` is one validation pass of ~180 lines, every check before
any work, that reads best whole, beside the spec types and the model checks it uses.)
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from visform.baselines.registry import PolicyNameError
from visform.train.extras import missing
from visform.train.registry import ModelUnavailable, PolicyChoice, parse_policy
from visform_env.config import ConfigError
from visform_env.scenario import list_scenarios, load_scenario, tomllib

#: Per-episode metrics, in table order (``episode_metrics`` plus ``formation_reached``).
METRICS = (
    "violation_fraction",
    "min_barrier",
    "final_formation_error",
    # the windowed late-episode error: mean max |e| over the last 5 s (a steady-state figure)
    "late_formation_error",
    "rms_formation_error",
    "time_to_formation",
    "formation_reached",
    "return",
    # the safe-RL cost (leaders out of the image, summed over the episode, mean per follower)
    "episode_cost",
    "intervention_rate",
    "mean_correction",
    "infeasible_steps",
    # the shield's contract (issue 11): never a silent lost track or out-of-contract step
    "coasting_steps",
    "lost_steps",
    "assumption_violated_steps",
    "contract_violations",
    "in_contract_share",
    # bodies (issue 17): pair-steps overlapping / within the margin, the least gap, occlusions
    "collisions",
    "near_misses",
    "min_separation",
    "occluded_leader_steps",
    "wall_time_per_step",
)
#: Metrics that vary from run to run (machine load): excluded from determinism comparisons.
NONDETERMINISTIC = ("wall_time_per_step",)
#: Columns of ``results.csv`` before the ``<metric>_mean/_ci_low/_ci_high`` triples.
ID_COLUMNS = ("scenario", "policy", "shield", "sweep", "value", "episodes")
BASE = "base"

#: The default policy list (those whose model is missing are skipped).
DEFAULT_POLICIES = (
    "nominal",
    "cbf",
    "random+shield",
    "ppo_single",
    "ppo_single+shield",
    "ppo_triangle",
    "ppo_triangle+shield",
    "generalist",
    "generalist+shield",
)
#: Policies the sweeps run, if selected and available.
SWEEP_POLICIES = ("nominal", "cbf", "ppo_triangle+shield", "random+shield")


class BenchmarkError(ValueError):
    """A benchmark that cannot run as asked (bad names, an occupied output folder, ...)."""


@dataclass(frozen=True)
class Sweep:
    """One scenario field set to each of ``values`` in turn."""

    name: str
    field: str
    values: tuple[Any, ...]
    label: str = ""

    def __post_init__(self) -> None:
        if not self.values:
            raise BenchmarkError(f"sweep {self.name!r}: expected at least one value")


SWEEPS: dict[str, Sweep] = {
    s.name: s
    for s in (
        Sweep("pixel_noise", "noise.pixel_std", (0.0, 0.5, 1.0, 2.0), "pixel noise std (px)"),
        Sweep(
            "calibration",
            "noise.focal_scale",
            (0.8, 0.9, 1.0, 1.1, 1.2),
            "assumed / true focal length",
        ),
        Sweep("dropout", "noise.dropout", (0.0, 0.1, 0.2, 0.3), "frame dropout probability"),
        Sweep("delay", "noise.delay_frames", (0, 1, 2, 4), "frame delay (frames)"),
        Sweep("leader_speed", "leader.speed", (0.3, 0.6, 0.9, 1.2), "leader speed (m/s)"),
    )
}


@dataclass(frozen=True)
class BenchmarkSpec:
    """What to benchmark. ``None`` means the default: every bundled scenario; every default
    policy that is available; seeds ``0..episodes-1``; all five sweeps (``()``: none); the
    sweep policies among the selected ones. ``sweeps`` items are names, ``"name=v1,v2"`` (own
    values) or ``Sweep`` objects; ``sets`` are ``section.field=value`` overrides applied to
    every scenario (e.g. shorter episodes)."""

    scenarios: tuple[str, ...] | None = None
    policies: tuple[str, ...] | None = None
    episodes: int = 20
    seeds: tuple[int, ...] | None = None
    sweeps: tuple[str | Sweep, ...] | None = None
    sweep_scenario: str = "paper_triangle"
    sweep_policies: tuple[str, ...] | None = None
    sets: tuple[str, ...] = ()
    #: accept models that are not signed here (``visform.train.policy.load_model``; nothing in a
    #: model is run either way)
    trust_models: bool = False

    def __post_init__(self) -> None:
        for name in ("scenarios", "policies", "seeds", "sweeps", "sweep_policies", "sets"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, tuple):
                object.__setattr__(self, name, tuple(v))
        if isinstance(self.episodes, bool) or not isinstance(self.episodes, int):
            raise BenchmarkError(f"episodes: expected an integer >= 1, got {self.episodes!r}")
        if self.episodes < 1:
            raise BenchmarkError(f"episodes: expected an integer >= 1, got {self.episodes!r}")
        if self.seeds is not None:
            bad = [s for s in self.seeds if isinstance(s, bool) or not isinstance(s, int) or s < 0]
            if bad:
                raise BenchmarkError(f"seeds: expected integers >= 0, got {bad!r}")
            if len(self.seeds) != self.episodes:
                raise BenchmarkError(
                    f"seeds: {len(self.seeds)} seeds for episodes = {self.episodes}; give one "
                    "seed per episode"
                )
            if len(set(self.seeds)) != len(self.seeds):
                raise BenchmarkError(f"seeds: expected distinct seeds, got {list(self.seeds)}")
        if self.scenarios is not None and not self.scenarios:
            raise BenchmarkError("scenarios: expected at least one scenario")
        if self.policies is not None and not self.policies:
            raise BenchmarkError("policies: expected at least one policy")

    @property
    def seed_list(self) -> list[int]:
        return list(self.seeds) if self.seeds is not None else list(range(self.episodes))


#: Column headings of the tables and the wall-time axis (units included).
SHORT = {
    "violation_fraction": "violations",
    "min_barrier": "min h",
    "final_formation_error": "final err (m)",
    "late_formation_error": "late err (m)",
    "rms_formation_error": "rms err (m)",
    "time_to_formation": "t form (s)",
    "formation_reached": "reached",
    "return": "return",
    "episode_cost": "cost",
    "intervention_rate": "interv.",
    "mean_correction": "correction",
    "infeasible_steps": "infeasible",
    "coasting_steps": "coasting",
    "lost_steps": "lost",
    "assumption_violated_steps": "out of contract",
    "contract_violations": "contract viol.",
    "in_contract_share": "in contract",
    "collisions": "collisions",
    "near_misses": "near misses",
    "min_separation": "min gap (m)",
    "occluded_leader_steps": "occluded",
    "wall_time_per_step": "µs/step",
}


def _check_model(choice: PolicyChoice, configs: dict[str, Any], trust: bool = False) -> None:
    """Load the model (each of a seed group's) once, validating its files; check a group's
    models share their spaces and that they fit every scenario's observation and action
    (the env's observation is the same for every scenario: ``observation_bounds``)."""
    from visform.train.observe import extra_dim, observe_of
    from visform.train.policy import ModelError, load_model, model_shapes
    from visform_env.core import observation_bounds

    members = choice.members or ((choice.base, choice.digest),)
    paths = [m for m, _ in members]
    # read, not unpickled: compared first (load_model's own check reuses this read)
    shapes = [model_shapes(p) for p in paths]
    for path, shape in zip(paths[1:], shapes[1:], strict=True):
        if shape != shapes[0]:
            raise ModelError(
                f"seed group {choice.name!r}: {paths[0]!r} has observation space {shapes[0][0]} "
                f"/ action space {shapes[0][1]} but {path!r} has observation space {shape[0]} / "
                f"action space {shape[1]}; a group's models must share their spaces"
            )
    for path, digest in members:  # each verified and loaded once, from the bytes planned
        model, _, _, run = load_model(path, trust, digest)
    obs_shape = getattr(model.observation_space, "shape", None)
    act_shape = getattr(model.action_space, "shape", None)
    observe = observe_of(run)  # what the policy adds to the env's observation
    extra = extra_dim(observe)
    env_shape = observation_bounds()[0].shape
    want = (env_shape[0] + extra,)
    if configs and (obs_shape != want or act_shape != (2,)):
        label = next(iter(configs))  # the first scenario it does not fit is every one
        added = f" + {extra} of train.observe={observe!r}" if extra else ""
        raise ModelError(
            f"policy {choice.name!r}: the model's observation space {obs_shape} / action "
            f"space {act_shape} does not fit scenario {label!r} (observation "
            f"{env_shape}{added}, action (2,))"
        )


# ----------------------------------------------------------------------------- plan


@dataclass(frozen=True)
class Cell:
    scenario: str  # label (the scenario's name)
    policy: PolicyChoice
    sweep: str  # BASE or a sweep name
    field: str
    value: Any
    key: str  # cache key
    run: str  # cells with the same run key compute the same thing


@dataclass(frozen=True)
class Job:
    """What a worker process needs for one rollout (small, picklable)."""

    run: str
    source: str
    sets: tuple[str, ...]
    field: str
    value: Any
    kind: str
    base: str
    shield: bool
    digest: str
    seeds: tuple[int, ...]
    cost: float
    #: a seed group's models ``(path, sha256)``: each runs an equal consecutive share of seeds
    members: tuple[tuple[str, str], ...] = ()
    #: accept unsigned models (the spec's ``trust_models``): the worker verifies again
    trust: bool = False
    #: for a worker that shares no files with the driver (``with_content``): the scenario
    #: file's bytes, and each model's verified files ``(digest, folder name, ((name, bytes),
    #: ...))``, which the worker loads in place of ``source`` and the model paths
    source_bytes: bytes | None = None
    blobs: tuple[tuple[str, str, tuple[tuple[str, bytes], ...]], ...] = ()


@dataclass
class Plan:
    spec: BenchmarkSpec
    scenarios: list[str]
    policies: list[PolicyChoice]
    sweeps: list[Sweep]
    sweep_scenario: str
    sweep_policies: list[PolicyChoice]
    seeds: list[int]
    cells: list[Cell]
    jobs: dict[str, Job]
    config: dict[str, Any]
    notes: list[str] = field(default_factory=list)
    # each scenario's collision sensing (``CollisionConfig.mode``), the report's ``sensing``
    sensing: dict[str, str] = field(default_factory=dict)


def _hash(data: Any, n: int = 16) -> str:
    text = json.dumps(data, sort_keys=True, default=str, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:n]


def _parse_sweep(item: str | Sweep) -> Sweep:
    if isinstance(item, Sweep):
        return item
    name, sep, raw = str(item).partition("=")
    name = name.strip()
    if name not in SWEEPS:
        raise BenchmarkError(
            f"unknown sweep {name!r}; valid: {', '.join(SWEEPS)} or none "
            "(NAME=v1,v2,... for own values)"
        )
    if not sep:
        return SWEEPS[name]
    values = []
    for part in raw.split(","):
        try:
            values.append(tomllib.loads(f"v = {part.strip()}")["v"])
        except tomllib.TOMLDecodeError:
            raise BenchmarkError(f"sweep {item!r}: {part.strip()!r} is not a number") from None
    return Sweep(name, SWEEPS[name].field, tuple(values), SWEEPS[name].label)


def _resolve_sweeps(items: tuple[str | Sweep, ...] | None) -> list[Sweep]:
    if items is None:
        return list(SWEEPS.values())
    if any(isinstance(i, str) and i.strip() == "none" for i in items):
        if len(items) > 1:
            raise BenchmarkError("sweeps: 'none' cannot be combined with other sweeps")
        return []
    out: dict[str, Sweep] = {}
    for item in items:
        s = _parse_sweep(item)
        if s.name in out:
            raise BenchmarkError(f"sweeps: {s.name!r} given twice")
        out[s.name] = s
    return list(out.values())


def unique(items: Sequence[str]) -> list[str]:
    return list(dict.fromkeys(items))


def package_version() -> str:
    """The package version and the digest of its sources (``visform.train.distributed.
    code_version``): the version is the same for every commit, the digest is not."""
    from visform.train.distributed import code_version

    return code_version()


def plan_benchmark(spec: BenchmarkSpec) -> Plan:
    """Resolve and validate everything before any work: scenario names and overrides, policy
    names, model files (and that they fit each scenario), sweep values. Raises ``ValueError``
    subclasses (``BenchmarkError``, ``ConfigError``, ``ModelError``) naming the problem."""
    from visform_env.core import FormationCore

    notes: list[str] = []
    seeds = spec.seed_list

    # scenarios: label -> (source, config)
    def load(source: str, extra: dict[str, Any] | None = None):
        try:
            cfg = load_scenario(source, spec.sets)
            if extra:
                cfg = load_scenario(cfg, extra)
            FormationCore(cfg)  # e.g. an initial pose with a leader out of view
        except ConfigError as e:
            raise ConfigError(f"scenario {source!r}: {e}") from None
        except ValueError as e:
            raise BenchmarkError(f"scenario {source!r}: {e}") from None
        return cfg

    sources: dict[str, str] = {}
    configs: dict[str, Any] = {}

    def add_scenario(source: str) -> str:
        cfg = load(source)
        label = cfg.name
        src = str(Path(source).resolve()) if Path(source).suffix == ".toml" else source
        if label in sources and sources[label] != src:
            raise BenchmarkError(
                f"scenarios {sources[label]!r} and {source!r} are both named {label!r}; give "
                "one of them another name"
            )
        sources[label], configs[label] = src, cfg
        return label

    requested_scenarios = list(spec.scenarios) if spec.scenarios else list(list_scenarios())
    scenarios = unique([add_scenario(s) for s in unique(requested_scenarios)])

    sweeps = _resolve_sweeps(spec.sweeps)
    sweep_scenario = add_scenario(spec.sweep_scenario) if sweeps else ""

    # policies
    def resolve(names: Sequence[str], explicit: bool) -> list[PolicyChoice]:
        out = []
        for name in unique(names):
            try:
                choice = parse_policy(name)
                if not explicit and choice.kind in ("model", "group") and missing("train"):
                    notes.append(
                        f"{name}: unavailable, skipped (a trained model needs "
                        f"{' and '.join(missing('train'))}: pip install 'visform[train]')"
                    )
                    continue
                out.append(choice)
            except ModelUnavailable as e:
                if explicit:
                    raise
                notes.append(f"{name}: unavailable, skipped (no model at {e.path})")
            except PolicyNameError as e:
                raise BenchmarkError(str(e)) from None
        return out

    policies = resolve(spec.policies or DEFAULT_POLICIES, spec.policies is not None)
    names = [p.name for p in policies]
    if spec.sweep_policies is not None:
        sweep_policies = resolve(spec.sweep_policies, True)
    else:
        sweep_policies = [p for p in policies if p.name in SWEEP_POLICIES]
        sweep_policies.sort(key=lambda p: SWEEP_POLICIES.index(p.name))
        if sweeps and not sweep_policies:
            notes.append(
                "no sweep cells: none of the selected policies is a sweep policy "
                f"({', '.join(SWEEP_POLICIES)})"
            )
    if not policies:
        raise BenchmarkError("no policy to benchmark: " + "; ".join(notes))
    for p in [*policies, *sweep_policies]:
        if p.kind == "group" and len(seeds) % len(p.members):
            raise BenchmarkError(
                f"policy {p.name!r}: a seed group of {len(p.members)} models runs an equal "
                f"share of the episodes each; {len(seeds)} episodes is not a multiple of "
                f"{len(p.members)}"
            )

    # sweep configurations (bad values fail here, before any work)
    sweep_configs: dict[tuple[str, Any], Any] = {}
    for s in sweeps if sweep_policies else []:
        for v in s.values:
            sweep_configs[(s.name, v)] = load(sources[sweep_scenario], {s.field: v})

    # models: load each once and check it against every scenario it will run on
    for p in {q.name: q for q in [*policies, *sweep_policies]}.values():
        if p.kind in ("model", "group"):
            on = {s: configs[s] for s in scenarios} if p.name in names else {}
            if p in sweep_policies:
                on.update(
                    {f"{sweep_scenario} ({k[0]}={k[1]})": c for k, c in sweep_configs.items()}
                )
            _check_model(p, on, spec.trust_models)

    cells: list[Cell] = []
    jobs: dict[str, Job] = {}

    def add_cell(label: str, cfg: Any, p: PolicyChoice, sweep: str, fld: str, value: Any):
        run = _hash(
            {
                "config": cfg.to_dict(),
                "policy": [p.kind, p.base if p.kind == "scripted" else "", p.shield, p.digest],
                "seeds": seeds,
            }
        )
        key = _hash(
            {
                "scenario": label,
                "policy": p.name,
                "shield": p.shield,
                "model": p.digest,
                "sweep": sweep,
                "field": fld,
                "value": value,
                "episodes": len(seeds),
                "seeds": seeds,
                "config": cfg.to_dict(),
            }
        )
        cells.append(Cell(label, p, sweep, fld, value, key, run))
        if run not in jobs:
            f = len(cfg.formation_graph.followers)
            cost = cfg.episode.steps * f * len(seeds) * (3.0 if p.shield else 1.0)
            jobs[run] = Job(
                run,
                sources[label],
                tuple(spec.sets),
                fld,
                value,
                p.kind,
                p.base,
                p.shield,
                p.digest,
                tuple(seeds),
                cost,
                p.members,
                spec.trust_models,
            )

    for s in scenarios:
        for p in policies:
            add_cell(s, configs[s], p, BASE, "", None)
    for sw in sweeps if sweep_policies else []:
        for p in sweep_policies:
            for v in sw.values:
                add_cell(sweep_scenario, sweep_configs[(sw.name, v)], p, sw.name, sw.field, v)

    every = {p.name: p for p in [*policies, *sweep_policies]}
    config = {
        "version": package_version(),
        "scenarios": scenarios,
        "policies": names,
        "episodes": len(seeds),
        "seeds": seeds,
        "sets": list(spec.sets),
        "sweep_scenario": sweep_scenario,
        "sweep_policies": [p.name for p in sweep_policies] if sweeps else [],
        "sweeps": [{"name": s.name, "field": s.field, "values": list(s.values)} for s in sweeps],
        "metrics": list(METRICS),
        "scenario_digests": {k: _hash(c.to_dict()) for k, c in configs.items()},
        "models": {n: p.digest for n, p in every.items() if p.kind in ("model", "group")},
        "trained_on": {n: p.trained_on for n, p in every.items() if p.kind in ("model", "group")},
        "skipped": [n.split(":", 1)[0] for n in notes if ": unavailable" in n],
        "cells": len(cells),
    }
    return Plan(
        spec,
        scenarios,
        policies,
        sweeps,
        sweep_scenario,
        sweep_policies,
        seeds,
        cells,
        jobs,
        config,
        notes,
        {label: cfg.collision.mode for label, cfg in configs.items()},
    )
