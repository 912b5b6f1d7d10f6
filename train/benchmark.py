"""The benchmark: every controller on every scenario, and under imperfect cameras.

Which controller keeps its leaders in view and holds the formation best, at what cost, when
the camera is imperfect? A *cell* is one ``(scenario, policy, sweep, value)``: ``E`` seeded
episodes stepped together by ``baselines.rollout.rollout`` and summarised per metric by a mean
and a Student-t 95% interval (``train.stats.aggregate``). Base cells cross the scenarios with
the policies; sweep cells vary one camera or leader field of ``sweep_scenario``.

Cells run in parallel processes and are cached one JSON file each under ``out/cells`` (keyed by
a hash of what the cell computes), so an interrupted benchmark resumes where it stopped and
produces the same table. ``out`` then receives ``results.csv``, ``results.md``, the plots and
``benchmark.json`` (the resolved configuration), all written atomically.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import math
import os
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from visform_env.config import ConfigError, list_scenarios, load_scenario, tomllib
from visform_env.io import as_stored, atomic_write, save_figure, write_json, write_text

#: Per-episode metrics, in table order (``episode_metrics`` plus ``formation_reached``).
METRICS = (
    "violation_fraction",
    "min_barrier",
    "final_formation_error",
    "rms_formation_error",
    "time_to_formation",
    "formation_reached",
    "return",
    "intervention_rate",
    "mean_correction",
    "infeasible_steps",
    "wall_time_per_step",
)
#: Metrics that vary from run to run (machine load): excluded from determinism comparisons.
NONDETERMINISTIC = ("wall_time_per_step",)
#: Columns of ``results.csv`` before the ``<metric>_mean/_ci_low/_ci_high`` triples.
ID_COLUMNS = ("scenario", "policy", "shield", "sweep", "value", "episodes")
BASE = "base"

SHIPPED_MODELS = {"ppo_single": "paper_single", "ppo_triangle": "paper_triangle"}
SCRIPTED_POLICIES = ("nominal", "cbf", "random", "zero")
#: The default policy list (those whose model is missing are skipped).
DEFAULT_POLICIES = (
    "nominal",
    "cbf",
    "random+shield",
    "ppo_single",
    "ppo_single+shield",
    "ppo_triangle",
    "ppo_triangle+shield",
)
#: Policies the sweeps run, if selected and available.
SWEEP_POLICIES = ("nominal", "cbf", "ppo_triangle+shield", "random+shield")
SHIELD_SUFFIX = "+shield"
#: A policy "keeps the view" under a sweep value if its violation fraction rises by at most this.
VIEW_TOLERANCE = 0.01


class BenchmarkError(ValueError):
    """A benchmark that cannot run as asked (bad names, an occupied output folder, ...)."""


class WorkerError(RuntimeError):
    """A worker process died (finished cells stay cached)."""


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
    #: load models that are not verified (``train.policy.load_model``: their pickles run code)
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


# ----------------------------------------------------------------------------- policies


@dataclass(frozen=True)
class PolicyChoice:
    """A resolved policy: ``kind`` "scripted" (``base`` a registry name) or "model" (``base``
    the model path); ``digest`` the model files' sha256; ``trained_on`` its training
    scenario (from the run's config.json), if known."""

    name: str
    kind: str
    base: str
    shield: bool
    digest: str = ""
    trained_on: str = ""


def models_dir() -> Path:
    """Where the shipped models live: ``train/models`` of the installed package."""
    import train

    return Path(train.__file__).parent / "models"


def shipped_model(name: str) -> Path:
    return models_dir() / SHIPPED_MODELS[name] / "model.zip"


def policy_help() -> str:
    return (
        "nominal, cbf, random+shield, ppo_single, ppo_single+shield, ppo_triangle, "
        "ppo_triangle+shield, PATH/model.zip or PATH/model.zip+shield "
        "(also random, zero, zero+shield, nominal+shield)"
    )


class ModelUnavailable(BenchmarkError):
    """A shipped model that has not been trained (yet)."""

    def __init__(self, message: str, path: Path):
        super().__init__(message)
        self.path = path


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    for p in (path, path.parent / "vecnormalize.pkl"):
        if p.is_file():
            h.update(p.name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def _scenario_label(s: str) -> str:
    return Path(s).stem if s.endswith(".toml") else s


def _trained_on(config: dict) -> str:
    """The training scenario's name from a run's ``config.json`` (``train.ppo`` writes
    ``{"train": {"scenario": name, ...}, "scenario": {resolved fields}}``)."""
    train = config.get("train")
    if isinstance(train, dict) and isinstance(train.get("scenario"), str):
        return _scenario_label(train["scenario"])
    scen = config.get("scenario")
    if isinstance(scen, dict):
        return str(scen.get("name", ""))
    return _scenario_label(str(scen or ""))


def parse_policy(name: str) -> PolicyChoice:
    """A policy name as the table shows it -> ``PolicyChoice`` (models are located, not yet
    loaded). Raises ``BenchmarkError`` for unknown names, ``ModelUnavailable`` for a shipped
    model that does not exist, ``train.policy.ModelError`` for a bad model path."""
    from train.policy import ModelError, _model_path

    if not isinstance(name, str) or not name.strip():
        raise BenchmarkError(f"policy: expected a name, got {name!r}; valid: {policy_help()}")
    name = name.strip()
    base, shield = name, False
    if name.endswith(SHIELD_SUFFIX):
        base, shield = name[: -len(SHIELD_SUFFIX)], True
    if base == "cbf":
        if shield:
            raise BenchmarkError("policy 'cbf+shield': cbf already runs behind the shield; use cbf")
        return PolicyChoice(name, "scripted", "cbf", True)
    if base in SCRIPTED_POLICIES:
        return PolicyChoice(name, "scripted", base, shield)
    if base in SHIPPED_MODELS:
        path = shipped_model(base)
        if not path.is_file():
            raise ModelUnavailable(
                f"policy {name!r}: no model at {str(path)!r} (not trained yet?); leave {name!r} "
                "out or give a PATH/model.zip",
                path,
            )
    elif base.endswith(".zip") or Path(base).is_dir():
        path = Path(base)
    else:
        raise BenchmarkError(f"unknown policy {name!r}; valid: {policy_help()}")
    path = _model_path(path)  # ModelError: missing or not a zip archive
    trained_on = SHIPPED_MODELS.get(base, "")
    cfg = path.parent / "config.json"
    if cfg.is_file():
        try:
            trained_on = _trained_on(json.loads(cfg.read_text()))
        except (json.JSONDecodeError, AttributeError) as e:
            raise ModelError(f"{str(cfg)!r} is not a training config: {e}") from e
    return PolicyChoice(name, "model", str(path), shield, _digest(path), trained_on)


def _check_model(choice: PolicyChoice, configs: dict[str, Any], trust: bool = False) -> None:
    """Load the model once (verifying and validating its files) and check it fits every
    scenario's observation and action spaces."""
    from train.policy import ModelError, load_model
    from visform_env.core import FormationCore

    model, *_ = load_model(choice.base, trust)
    obs_shape = getattr(model.observation_space, "shape", None)
    act_shape = getattr(model.action_space, "shape", None)
    for label, cfg in configs.items():
        core = FormationCore(cfg)
        if obs_shape != core.obs_low.shape or act_shape != (2,):
            raise ModelError(
                f"policy {choice.name!r}: the model's observation space {obs_shape} / action "
                f"space {act_shape} does not fit scenario {label!r} (observation "
                f"{core.obs_low.shape}, action (2,))"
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


def _unique(items: Sequence[str]) -> list[str]:
    return list(dict.fromkeys(items))


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("visform")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "unknown"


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
    scenarios = _unique([add_scenario(s) for s in _unique(requested_scenarios)])

    sweeps = _resolve_sweeps(spec.sweeps)
    sweep_scenario = add_scenario(spec.sweep_scenario) if sweeps else ""

    # policies
    def resolve(names: Sequence[str], explicit: bool) -> list[PolicyChoice]:
        out = []
        for name in _unique(names):
            try:
                out.append(parse_policy(name))
            except ModelUnavailable as e:
                if explicit:
                    raise
                notes.append(f"{name}: unavailable, skipped (no model at {e.path})")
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

    # sweep configurations (bad values fail here, before any work)
    sweep_configs: dict[tuple[str, Any], Any] = {}
    for s in sweeps if sweep_policies else []:
        for v in s.values:
            sweep_configs[(s.name, v)] = load(sources[sweep_scenario], {s.field: v})

    # models: load each once and check it against every scenario it will run on
    for p in {q.name: q for q in [*policies, *sweep_policies]}.values():
        if p.kind == "model":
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
        "models": {n: p.digest for n, p in every.items() if p.kind == "model"},
        "trained_on": {n: p.trained_on for n, p in every.items() if p.kind == "model"},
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
    )


# ----------------------------------------------------------------------------- running

_IN_WORKER = False
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


@contextlib.contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Spawned workers inherit the environment: one BLAS/OpenMP thread each (set before they
    import numpy/torch), so J workers use J cores rather than J x cores."""
    old = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _init_worker() -> None:
    global _IN_WORKER
    _IN_WORKER = True
    os.environ.update({k: "1" for k in _THREAD_VARS})
    if "torch" in sys.modules:  # pragma: no cover - torch is imported lazily, with the model
        sys.modules["torch"].set_num_threads(1)


@lru_cache(maxsize=4)
def _learned_factory(path: str, digest: str) -> Callable:
    if _IN_WORKER:
        import torch

        torch.set_num_threads(1)
    from train.policy import ModelError, load_learned_policy

    # the planning process verified these very bytes (``_check_model``), or was told to trust
    # them; a file changed since is refused
    if _digest(Path(path)) != digest:
        raise ModelError(f"{path!r} changed since the benchmark was planned")
    with warnings.catch_warnings():  # the planning process said so once already
        warnings.simplefilter("ignore", UserWarning)
        return load_learned_policy(path, trust=True)


def run_job(job: Job) -> dict[str, Any]:
    """One rollout of ``job.seeds``: per-episode metrics (the worker's entry point)."""
    from baselines.registry import resolve_policy
    from baselines.rollout import episode_metrics, rollout

    cfg = load_scenario(job.source, job.sets)
    if job.field:
        cfg = load_scenario(cfg, {job.field: job.value})
    if job.kind == "scripted":
        factory, shielded, _ = resolve_policy(job.base, job.shield, 0)
    else:
        factory, shielded = _learned_factory(job.base, job.digest), job.shield
    rec = rollout(cfg, factory, list(job.seeds), shield=shielded)
    episodes = []
    for b, seed in enumerate(job.seeds):
        m = episode_metrics(rec, b)
        m["formation_reached"] = float(math.isfinite(m["time_to_formation"]))
        episodes.append({"seed": seed, "steps": m["steps"], **{k: m[k] for k in METRICS}})
    return {"episodes": episodes, "wall_time": rec.wall_time}


def _execute(jobs: list[Job], n_jobs: int, done: Callable[[Job, dict[str, Any]], None]) -> None:
    """Run ``jobs`` (largest first) in-process (``n_jobs == 1``) or in spawned processes;
    ``done`` is called in this process as each finishes."""
    jobs = sorted(jobs, key=lambda j: -j.cost)
    if n_jobs == 1 or len(jobs) <= 1:
        for job in jobs:
            done(job, run_job(job))
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    ctx = multiprocessing.get_context("spawn")
    with _single_threaded_children():
        pool = ProcessPoolExecutor(
            max_workers=min(n_jobs, len(jobs)), mp_context=ctx, initializer=_init_worker
        )
        try:
            futures = {pool.submit(run_job, job): job for job in jobs}
            for fut in as_completed(futures):
                done(futures[fut], fut.result())
        except BrokenProcessPool as e:
            pool.shutdown(wait=False, cancel_futures=True)
            raise WorkerError(
                "a benchmark worker process died; cells finished so far are cached (--resume "
                "continues). Calling run_benchmark from a script needs the "
                "`if __name__ == '__main__':` guard (workers are spawned), or use jobs=1"
            ) from e
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


def _from_json(x: Any) -> Any:
    """Undo ``visform_env.io.write_json``'s encoding of non-finite floats."""
    if x is None:
        return math.nan
    if x == "inf":
        return math.inf
    if x == "-inf":
        return -math.inf
    return x


def _cell_record(cell: Cell, result: dict[str, Any], seeds: list[int]) -> dict[str, Any]:
    from train.stats import aggregate

    per = [{k: float(_from_json(e[k])) for k in METRICS} for e in result["episodes"]]
    return {
        "key": cell.key,
        "scenario": cell.scenario,
        "policy": cell.policy.name,
        "shield": cell.policy.shield,
        "model": cell.policy.digest,
        "sweep": cell.sweep,
        "field": cell.field,
        "value": cell.value,
        "seeds": seeds,
        "wall_time": result["wall_time"],
        "aggregate": aggregate(per),
        "episodes": result["episodes"],
    }


def _load_cached(path: Path, cell: Cell, seeds: list[int]) -> dict[str, Any] | None:
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if rec.get("key") != cell.key or rec.get("seeds") != seeds:
        return None
    if not all(m in rec.get("aggregate", {}) for m in METRICS):
        return None
    return rec


def _row(rec: dict[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {
        "scenario": rec["scenario"],
        "policy": rec["policy"],
        "shield": bool(rec["shield"]),
        "sweep": rec["sweep"],
        "value": rec["value"],
        "episodes": len(rec["seeds"]),
    }
    for m in METRICS:
        a = rec["aggregate"][m]
        for part in ("mean", "ci_low", "ci_high"):
            row[f"{m}_{part}"] = float(_from_json(a[part]))
    return row


def check_out_dir(out: Path, config: dict[str, Any], resume: bool) -> None:
    """Refuse an output folder holding another benchmark, or results without ``resume``."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise BenchmarkError(f"--out {str(out)!r} is a file, expected a folder")
    meta = out / "benchmark.json"
    if meta.is_file():
        try:
            old = json.loads(meta.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise BenchmarkError(f"{str(meta)!r} is not readable ({e}); use another --out") from e
        new = as_stored(config)
        if old != new:
            keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            raise BenchmarkError(
                f"--out {str(out)!r} holds a benchmark of a different configuration (differs "
                f"in: {', '.join(keys)}); use another --out"
            )
    cached = list((out / "cells").glob("*.json")) if (out / "cells").is_dir() else []
    if not resume and (cached or (out / "results.csv").exists()):
        raise BenchmarkError(
            f"--out {str(out)!r} already holds benchmark results ({len(cached)} cached cells); "
            "pass --resume to continue it, or choose another --out"
        )


def run_benchmark(
    spec: BenchmarkSpec,
    out: Path,
    jobs: int,
    resume: bool,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    plots: bool = True,
) -> list[dict[str, Any]]:
    """Run (or resume) the benchmark into ``out``; returns the rows of ``results.csv``.

    Everything is validated before any work: ``spec`` (``plan_benchmark``) and ``out``
    (``check_out_dir``). ``log`` receives notes such as skipped policies (default: stderr);
    ``plots=False`` skips the figures (tables only)."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise BenchmarkError(f"jobs: expected an integer >= 1, got {jobs!r}")
    log = log or (lambda msg: print(msg, file=sys.stderr))
    out = Path(out)
    plan = plan_benchmark(spec)
    check_out_dir(out, plan.config, resume)
    for note in plan.notes:
        log(note)
    write_json(out / "benchmark.json", plan.config)

    cells_dir = out / "cells"
    records: dict[str, dict[str, Any]] = {}
    for cell in plan.cells:
        rec = _load_cached(cells_dir / f"{cell.key}.json", cell, plan.seeds) if resume else None
        if rec is not None:
            records[cell.key] = rec
    pending = [c for c in plan.cells if c.key not in records]
    by_run: dict[str, list[Cell]] = {}
    for c in pending:
        by_run.setdefault(c.run, []).append(c)

    from tqdm import tqdm

    bar = tqdm(
        total=len(plan.cells),
        initial=len(records),
        desc="benchmark",
        unit="cell",
        disable=not progress,
    )

    def done(job: Job, result: dict[str, Any]) -> None:
        for cell in by_run[job.run]:
            rec = _cell_record(cell, result, plan.seeds)
            write_json(cells_dir / f"{cell.key}.json", rec)
            # what resume would read back: the same numbers either way
            records[cell.key] = json.loads((cells_dir / f"{cell.key}.json").read_text())
            bar.update(1)
            bar.set_postfix_str(f"{cell.scenario} {cell.policy.name} {cell.sweep}", refresh=False)

    try:
        _execute([plan.jobs[r] for r in by_run], jobs, done)
    finally:
        bar.close()
    rows = [_row(records[c.key]) for c in plan.cells]
    write_outputs(plan, rows, out, plots)
    return rows


# ----------------------------------------------------------------------------- outputs


def csv_columns() -> list[str]:
    return [*ID_COLUMNS, *(f"{m}_{p}" for m in METRICS for p in ("mean", "ci_low", "ci_high"))]


def _csv_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_outputs(plan: Plan, rows: list[dict[str, Any]], out: Path, plots: bool = True) -> None:
    cols = csv_columns()

    def write(fh) -> None:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in rows:
            w.writerow([_csv_value(r[c]) for c in cols])

    atomic_write(out / "results.csv", write)
    write_text(out / "results.md", results_markdown(plan, rows))
    if not plots:
        return
    base = [r for r in rows if r["sweep"] == BASE]
    for m in METRICS:
        plot_bars(base, m, out / f"bars_{m}.png")
    for s in plan.sweeps:
        sw = [r for r in rows if r["sweep"] == s.name]
        if sw:
            plot_sweep(sw, s, out / f"sweep_{s.name}.png")


def _fmt(x: float, digits: int = 3) -> str:
    if not math.isfinite(x):
        return "n/a" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if 1e3 <= abs(x) < 1e6:
        return f"{x:.0f}"
    return f"{x:.{digits}g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.2e}"


def _ci(r: dict[str, Any], m: str, scale: float = 1.0) -> str:
    mean, lo, hi = (r[f"{m}_{p}"] * scale for p in ("mean", "ci_low", "ci_high"))
    if not math.isfinite(mean):
        return "n/a"
    half = (hi - lo) / 2 if math.isfinite(hi) and math.isfinite(lo) else math.nan
    if not half > 1e-12 * max(1.0, abs(mean)):  # identical values up to rounding
        return _fmt(mean)
    return f"{_fmt(mean)} ± {_fmt(half, 2)}"


_SHORT = {
    "violation_fraction": "violations",
    "min_barrier": "min h",
    "final_formation_error": "final err (m)",
    "rms_formation_error": "rms err (m)",
    "time_to_formation": "t form (s)",
    "formation_reached": "reached",
    "return": "return",
    "intervention_rate": "interv.",
    "mean_correction": "correction",
    "infeasible_steps": "infeasible",
    "wall_time_per_step": "µs/step",
}


def _md_table(header: list[str], body: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    return "\n".join(lines)


def _metric_cells(r: dict[str, Any], metrics: Sequence[str]) -> list[str]:
    return [_ci(r, m, 1e6 if m == "wall_time_per_step" else 1.0) for m in metrics]


def _seeds_text(seeds: list[int]) -> str:
    if seeds == list(range(seeds[0], seeds[0] + len(seeds))) and len(seeds) > 2:
        return f"{seeds[0]}..{seeds[-1]}"
    return ", ".join(map(str, seeds))


def results_markdown(plan: Plan, rows: list[dict[str, Any]]) -> str:
    c = plan.config
    base = [r for r in rows if r["sweep"] == BASE]
    parts = [
        "# visform benchmark",
        "",
        f"visform {c['version']}; {len(plan.seeds)} episodes per cell (seeds "
        f"{_seeds_text(plan.seeds)}, the same for every cell); scenarios: "
        f"{', '.join(plan.scenarios)}; policies: {', '.join(c['policies'])}"
        + (f"; overrides: {', '.join(c['sets'])}" if c["sets"] else "")
        + ".",
        "",
        "Each entry is the mean over episodes ± the half-width of its Student-t 95% confidence "
        "interval. `violations`: fraction of steps with a leader out of the image (h < 0); "
        "`min h`: the smallest barrier value (eq. 12); `final err`/`rms err`: the largest "
        "|formation error| at the end / its RMS over the episode; `t form`: time after which "
        "the error stays below 0.2 m, over the episodes that reached formation (`reached`: "
        "their fraction); `interv.`: fraction of follower steps the shield changed the input; "
        "`correction`: mean ||u_safe - u_nominal||; `infeasible`: QP steps relaxed by slack; "
        "`µs/step`: wall time per environment step and copy. All columns are deterministic "
        "given the seeds except `µs/step` (wall time, which varies with the machine and its "
        "load; it is excluded when runs are compared for determinism).",
    ]
    if plan.notes:
        parts += ["", "Notes: " + "; ".join(plan.notes) + "."]
    parts += ["", "## Base scenarios", ""]
    parts.append(
        _md_table(
            ["scenario", "policy", *(_SHORT[m] for m in METRICS)],
            [[r["scenario"], r["policy"], *_metric_cells(r, METRICS)] for r in base],
        )
    )
    parts += ["", "## Summary", "", *summary_lines(plan, base)]
    parts += ["", "## Transfer", "", transfer_paragraph(plan, base)]
    sweep_metrics = (
        "violation_fraction",
        "min_barrier",
        "final_formation_error",
        "rms_formation_error",
        "formation_reached",
        "intervention_rate",
    )
    for s in plan.sweeps:
        sw = [r for r in rows if r["sweep"] == s.name]
        if not sw:
            continue
        parts += [
            "",
            f"## Sweep: {s.name} (`{s.field}`, {s.label or s.field}) on {plan.sweep_scenario}",
            "",
            _md_table(
                ["policy", s.field, *(_SHORT[m] for m in sweep_metrics)],
                [
                    [r["policy"], _csv_value(r["value"]), *_metric_cells(r, sweep_metrics)]
                    for r in sw
                ],
            ),
        ]
        if s.name == "calibration":
            parts += ["", calibration_paragraph(sw)]
    return "\n".join(parts) + "\n"


def _mean(r: dict[str, Any], m: str) -> float:
    return float(r[f"{m}_mean"])


def summary_lines(plan: Plan, base: list[dict[str, Any]]) -> list[str]:
    """Per scenario: the policy with the fewest violations (ties by final formation error),
    its cost, and the worst view keeper; computed from the table."""
    lines = []
    for s in plan.scenarios:
        rs = [r for r in base if r["scenario"] == s]
        if not rs:
            continue

        def rank(r):
            v, e = _mean(r, "violation_fraction"), _mean(r, "final_formation_error")
            return (v if math.isfinite(v) else math.inf, e if math.isfinite(e) else math.inf)

        ranked = sorted(rs, key=rank)
        best, worst = ranked[0], ranked[-1]
        walls = [_mean(r, "wall_time_per_step") for r in rs]
        cheapest = rs[int(np.argmin(walls))]
        ratio = _mean(best, "wall_time_per_step") / max(min(walls), 1e-12)
        line = (
            f"- **{s}**: best is **{best['policy']}**: violations "
            f"{_ci(best, 'violation_fraction')}, final formation error "
            f"{_ci(best, 'final_formation_error')} m, formation reached in "
            f"{_mean(best, 'formation_reached'):.0%} of episodes; cost: shield intervention "
            f"rate {_fmt(_mean(best, 'intervention_rate'))}, mean correction "
            f"{_fmt(_mean(best, 'mean_correction'))}, "
            f"{_fmt(_mean(best, 'wall_time_per_step') * 1e6)} µs per step "
            f"({ratio:.1f}x {cheapest['policy']}, the cheapest)."
        )
        if worst is not best:
            line += (
                f" Worst: {worst['policy']} (violations {_ci(worst, 'violation_fraction')}, "
                f"final error {_ci(worst, 'final_formation_error')} m)."
            )
        lines.append(line)
    return lines


def transfer_paragraph(plan: Plan, base: list[dict[str, Any]]) -> str:
    """Each learned policy on its training scenario vs the other scenarios."""
    learned = [p for p in plan.policies if p.kind == "model"]
    if not learned:
        return (
            "No learned policy is in this benchmark (not selected or not available), so there "
            "is no transfer comparison."
        )
    text = [
        "A PPO policy trained on one formation runs unchanged on every other (all followers "
        "share one observation space). Violations / final formation error, on the training "
        "scenario vs the others:",
        "",
    ]
    for p in learned:
        rs = {r["scenario"]: r for r in base if r["policy"] == p.name}
        cell = {
            s: (_mean(r, "violation_fraction"), _mean(r, "final_formation_error"))
            for s, r in rs.items()
        }
        trained = p.trained_on or "an unknown scenario"
        if p.trained_on in cell:
            v0, e0 = cell[p.trained_on]
            others = {s: ve for s, ve in cell.items() if s != p.trained_on}
            line = f"- **{p.name}** (trained on {trained}): {_fmt(v0)} / {_fmt(e0)} m there"
            if others:
                vs = [ve[0] for ve in others.values()]
                es = [ve[1] for ve in others.values()]
                mv, me = float(np.nanmean(vs)), float(np.nanmean(es))
                line += "; elsewhere " + ", ".join(
                    f"{s} {_fmt(v)} / {_fmt(e)} m" for s, (v, e) in others.items()
                )
                rel = (
                    "more"
                    if mv > v0 + VIEW_TOLERANCE
                    else ("fewer" if mv < v0 - VIEW_TOLERANCE else "about as many")
                )
                ratio = f"{me / e0:.1f}x" if e0 > 0 and math.isfinite(me) else "n/a"
                line += (
                    f" (mean {_fmt(mv)} / {_fmt(me)} m: {rel} violations off its training "
                    f"scenario, formation error {ratio} that on it)."
                )
            else:
                line += "; no other scenario was benchmarked."
        else:
            line = (
                f"- **{p.name}** (trained on {trained}, not in this benchmark): "
                + ", ".join(f"{s} {_fmt(v)} / {_fmt(e)} m" for s, (v, e) in cell.items())
                + "."
            )
        text.append(line)
    return "\n".join(text)


def calibration_paragraph(rows: list[dict[str, Any]]) -> str:
    """What the focal-length sweep measured, per policy, from the numbers: whether the leaders
    stayed in view and whether the formation was still reached (final error below
    ``FORMATION_THRESHOLD``) at each focal_scale."""
    from baselines.rollout import FORMATION_THRESHOLD as thr

    by_policy: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_policy.setdefault(r["policy"], []).append(r)
    lines = [
        "The paper claims image-based control is robust to calibration errors. Here the "
        "follower assumes a focal length `focal_scale` times the true one: the image is "
        "unchanged, only what the follower reconstructs from it (e.g. distance from the "
        "feature's apparent height) is off. Measured (mean violation fraction; mean final "
        "formation error):",
        "",
    ]
    view_ok, form_ok = [], []
    for p, rs in by_policy.items():
        rs = sorted(rs, key=lambda r: float(r["value"]))
        vals = [float(r["value"]) for r in rs]
        i_ref = int(np.argmin([abs(v - 1.0) for v in vals]))
        ref = vals[i_ref]
        v = [_mean(r, "violation_fraction") for r in rs]
        e = [_mean(r, "final_formation_error") for r in rs]
        i_v = int(np.nanargmax(v)) if not all(math.isnan(x) for x in v) else i_ref
        i_e = int(np.nanargmax(e)) if not all(math.isnan(x) for x in e) else i_ref
        v_ref, v_max = v[i_ref], v[i_v]
        if v_max <= VIEW_TOLERANCE:
            view = f"kept its leaders in view at every focal_scale (violations <= {_fmt(v_max)})"
            view_ok.append(p)
        elif v_max - v_ref <= VIEW_TOLERANCE:
            view = (
                f"violated about as often as when calibrated ({_fmt(v_ref)} at {_fmt(ref)}, "
                f"at most {_fmt(v_max)})"
            )
        else:
            view = (
                f"violated more when miscalibrated ({_fmt(v_ref)} at {_fmt(ref)}, "
                f"{_fmt(v_max)} at {_fmt(vals[i_v])})"
            )
        held = [s for s, x in zip(vals, e, strict=True) if x < thr]
        if len(held) == len(vals):
            form = f"its final formation error stayed below {thr} m at every focal_scale"
            form_ok.append(p)
        elif held:
            form = (
                f"its final formation error was below {thr} m only at focal_scale "
                f"{', '.join(_fmt(s) for s in held)}"
            )
        else:
            form = f"its final formation error was never below {thr} m"
        errors = ", ".join(f"{_fmt(x)} m at {_fmt(s)}" for s, x in zip(vals, e, strict=True))
        lines.append(
            f"- **{p}** {view}; {form} ({errors}; worst {_fmt(e[i_e])} m at "
            f"{_fmt(vals[i_e])} vs {_fmt(e[i_ref])} m at {_fmt(ref)})."
        )
    lines += [
        "",
        "So, in this benchmark, view keeping was robust to the calibration error for "
        + (", ".join(view_ok) if view_ok else "no policy")
        + f"; formation accuracy (final error < {thr} m at every focal_scale) for "
        + (", ".join(form_ok) if form_ok else "no policy")
        + ".",
    ]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- plots


def _colors(names: Sequence[str]) -> dict[str, Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {n: cmap(i % 10) for i, n in enumerate(names)}


def plot_bars(base: list[dict[str, Any]], metric: str, path: Path) -> Path:
    """Grouped bars: one group per scenario, one bar per policy, 95% CI whiskers."""
    from matplotlib.figure import Figure

    scenarios = _unique([r["scenario"] for r in base])
    policies = _unique([r["policy"] for r in base])
    colors = _colors(policies)
    scale = 1e6 if metric == "wall_time_per_step" else 1.0
    fig = Figure(figsize=(max(6.0, 1.0 + 0.35 * len(scenarios) * len(policies)), 4.2))
    ax = fig.add_subplot()
    width = 0.8 / max(1, len(policies))
    for j, p in enumerate(policies):
        xs, ys, lo, hi = [], [], [], []
        for i, s in enumerate(scenarios):
            r = next((r for r in base if r["scenario"] == s and r["policy"] == p), None)
            if r is None or not math.isfinite(r[f"{metric}_mean"]):
                continue
            m = r[f"{metric}_mean"] * scale
            low, high = r[f"{metric}_ci_low"] * scale, r[f"{metric}_ci_high"] * scale
            xs.append(i - 0.4 + width * (j + 0.5))
            ys.append(m)
            lo.append(max(0.0, m - low) if math.isfinite(low) else 0.0)
            hi.append(max(0.0, high - m) if math.isfinite(high) else 0.0)
        if xs:
            ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, color=colors[p], label=p)
    ax.set_xticks(range(len(scenarios)))
    ax.set_xticklabels(scenarios, rotation=20, ha="right")
    ax.set_ylabel(_SHORT[metric] if metric == "wall_time_per_step" else metric)
    ax.set_title(f"{metric} (mean, 95% CI)")
    ax.axhline(0.0, color="black", lw=0.6)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_sweep(rows: list[dict[str, Any]], sweep: Sweep, path: Path) -> Path:
    """violation_fraction and final_formation_error vs the swept value, one line per policy
    with its 95% CI band."""
    from matplotlib.figure import Figure

    policies = _unique([r["policy"] for r in rows])
    colors = _colors(policies)
    fig = Figure(figsize=(10.0, 4.0))
    axes = fig.subplots(1, 2)
    for ax, metric in zip(axes, ("violation_fraction", "final_formation_error"), strict=True):
        for p in policies:
            rs = sorted((r for r in rows if r["policy"] == p), key=lambda r: float(r["value"]))
            x = np.array([float(r["value"]) for r in rs])
            y = np.array([r[f"{metric}_mean"] for r in rs])
            lo = np.array([r[f"{metric}_ci_low"] for r in rs])
            hi = np.array([r[f"{metric}_ci_high"] for r in rs])
            ax.plot(x, y, marker="o", color=colors[p], label=p)
            ok = np.isfinite(lo) & np.isfinite(hi)
            if ok.any():
                ax.fill_between(x[ok], lo[ok], hi[ok], color=colors[p], alpha=0.2, lw=0)
        ax.set_xlabel(f"{sweep.field}: {sweep.label}" if sweep.label else sweep.field)
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"sweep {sweep.name} (mean, 95% CI)")
    fig.tight_layout()
    return save_figure(fig, path)


def read_results(path: str | Path) -> list[dict[str, str]]:
    """``results.csv`` as a list of string dicts (for comparisons and tests)."""
    with Path(path).open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))
