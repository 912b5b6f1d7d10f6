"""Hyper-parameter and scenario sweeps over this project's trainer (``visform.train.ppo``), one
trial per grid point and seed, run in-process or as Ray tasks (``visform.train.distributed``).

A grid axis is ``name=v1,v2,...``: ``name`` a ``TrainConfig`` field (``learning_rate``,
``net_arch``, ...) or a scenario field ``section.field`` (``noise.pixel_std``), values read
as TOML (``net_arch=[64,64],[32]``). Every trial's configuration is built and validated before
any work, so a bad name or value fails at once, naming it.

Each trial trains into ``out/trials/<key>/`` (the run folder of ``visform train``) and reports
the trainer's final held-out evaluation (``TrainConfig.eval_seed``: seeds no training episode
uses). The driver records a finished trial in ``out/trials/<key>.json`` (atomically); resume
skips trials with a record and reruns the others from scratch (a trial is the unit of work,
as a cell is in the benchmark). Outputs: ``sweep.csv``, ``sweep.md``, ``sweep.png`` and
``sweep.json`` (the configuration, which a resumed sweep must match); the outputs are
``visform.train.sweep.report``'s.

Why plain Ray tasks and not Ray Tune: the sweep is a fixed grid (no search algorithm), no
trial is stopped early (no scheduler: the trainer reports one final evaluation), and the
resume rule above is the benchmark's, which also works without Ray. Tune would add its own
experiment state, result folders and restore rules on top, and pandas/pyarrow to the extra,
for nothing this command uses. An early-stopping scheduler (ASHA) over the trainer's periodic
evaluations is where Tune would earn its place.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from visform.train.ppo import EVAL_METRICS, TrainConfig
from visform.train.sweep.report import RUN_METRICS, trial_row, write_outputs
from visform_env.config import ConfigError
from visform_env.io import (
    as_stored,
    check_stored_config,
    write_json,
)
from visform_env.logs import get_logger
from visform_env.scenario import parse_override

BACKENDS = ("local", "ray")
_TRAIN_FIELDS = tuple(f.name for f in dataclasses.fields(TrainConfig))
#: Fields a grid may not vary: seeds come from ``--seeds``; ``sets`` through section.field axes.
_NOT_AXES = ("seed", "sets", "scenario")


class SweepError(ValueError):
    """A sweep that cannot run as asked (a bad grid, an occupied output folder, ...)."""


@dataclass(frozen=True)
class Axis:
    """One grid axis: a ``TrainConfig`` field (``scenario=False``) or a scenario field."""

    name: str
    values: tuple[Any, ...]
    raw: tuple[str, ...]  # the values as typed, for scenario overrides and labels
    scenario: bool


@dataclass(frozen=True)
class Trial:
    key: str
    params: tuple[tuple[str, Any], ...]  # (axis name, value) in grid order
    seed: int
    config: TrainConfig
    folder: str  # absolute: where the worker trains


@dataclass(frozen=True)
class SweepSpec:
    """What to sweep: ``grid`` items ``"name=v1,v2"``, each combination once per seed, on top
    of ``base`` (the trainer's configuration: scenario, timesteps, other fields)."""

    grid: tuple[str, ...]
    seeds: tuple[int, ...] = (0,)
    base: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        for name in ("grid", "seeds"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if not self.grid:
            raise SweepError("grid: expected at least one NAME=v1,v2,... axis")
        bad = [s for s in self.seeds if isinstance(s, bool) or not isinstance(s, int) or s < 0]
        if bad or not self.seeds:
            raise SweepError(f"seeds: expected one or more integers >= 0, got {list(self.seeds)}")
        if len(set(self.seeds)) != len(self.seeds):
            raise SweepError(f"seeds: expected distinct seeds, got {list(self.seeds)}")


def _split_values(raw: str) -> list[str]:
    """``"[64,64],[32]"`` -> ``["[64,64]", "[32]"]``: commas inside brackets stay."""
    parts, depth, cur = [], 0, ""
    for ch in raw:
        depth += ch in "[{"
        depth -= ch in "]}"
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    parts.append(cur.strip())
    return parts


def parse_axis(item: str) -> Axis:
    name, sep, raw = item.partition("=")
    name = name.strip()
    if not sep or not name:
        raise SweepError(f"--grid {item!r}: expected NAME=v1,v2,... (e.g. learning_rate=1e-4,3e-4)")
    if name in _NOT_AXES:
        raise SweepError(
            f"--grid {item!r}: {name!r} is not a grid axis (seeds: --seeds; scenario fields: "
            "section.field=...; the scenario: --scenario)"
        )
    scenario = "." in name
    if not scenario and name not in _TRAIN_FIELDS:
        valid = ", ".join(f for f in _TRAIN_FIELDS if f not in _NOT_AXES)
        raise SweepError(
            f"--grid {item!r}: unknown field {name!r}; a TrainConfig field ({valid}) or a "
            "scenario field section.field (e.g. noise.pixel_std)"
        )
    raws = _split_values(raw)
    if not all(raws):
        raise SweepError(f"--grid {item!r}: an empty value; expected NAME=v1,v2,...")
    if len(set(raws)) != len(raws):
        raise SweepError(f"--grid {item!r}: a value given twice")
    prefix = "" if scenario else "visform.train."
    values = []
    for r in raws:
        try:
            v = parse_override(f"{prefix}{name}={r}")[2]
        except ConfigError as e:
            raise SweepError(f"--grid {item!r}: {e}") from None
        values.append(tuple(v) if isinstance(v, list) else v)
    return Axis(name, tuple(values), tuple(raws), scenario)


def _hash(data: Any) -> str:
    text = json.dumps(as_stored(data), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class SweepPlan:
    spec: SweepSpec
    axes: list[Axis]
    trials: list[Trial]
    config: dict[str, Any]


def plan_sweep(spec: SweepSpec, out: Path) -> SweepPlan:
    """Every trial's ``TrainConfig`` and scenario, built and validated before any work:
    ``SweepError`` / ``ConfigError`` name the axis and value that fails."""
    axes = [parse_axis(item) for item in spec.grid]
    names = [a.name for a in axes]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise SweepError(f"--grid: {', '.join(dup)} given twice")
    out = Path(out).resolve()
    trials = []
    for combo in itertools.product(*(range(len(a.values)) for a in axes)):
        changes: dict[str, Any] = {}
        sets = list(spec.base.sets)
        for a, j in zip(axes, combo, strict=True):
            if a.scenario:
                sets.append(f"{a.name}={a.raw[j]}")
            else:
                changes[a.name] = a.values[j]
        label = ", ".join(f"{a.name}={a.raw[j]}" for a, j in zip(axes, combo, strict=True))
        for seed in spec.seeds:
            try:
                cfg = dataclasses.replace(spec.base, **changes, sets=tuple(sets), seed=seed)
                cfg.scenario_config()  # a scenario, or a distribution (``[distribution]``)
            except ValueError as e:  # ConfigError included: it names section.field
                raise SweepError(f"--grid ({label}): {e}") from None
            key = _hash(cfg.to_dict())
            params = tuple((a.name, a.values[j]) for a, j in zip(axes, combo, strict=True))
            trials.append(Trial(key, params, seed, cfg, str(out / "trials" / key)))
    config = {
        "grid": [{"name": a.name, "values": list(a.values)} for a in axes],
        "seeds": list(spec.seeds),
        "base": spec.base.to_dict(),
        "trials": len(trials),
    }
    return SweepPlan(spec, axes, trials, config)


def run_trial(trial: Trial) -> dict[str, Any]:
    """Train one trial into its folder (a partial one, from an interrupted or retried attempt,
    is started again) and return the trainer's summary (the worker's entry point)."""
    from visform.train.ppo import train

    folder = Path(trial.folder)
    if folder.exists():
        shutil.rmtree(folder)
    _, summary = train(trial.config, folder, progress_bar=False)
    return summary


def _record(trial: Trial, summary: dict[str, Any]) -> dict[str, Any]:
    return {
        "key": trial.key,
        "params": [list(p) for p in trial.params],
        "seed": trial.seed,
        "train": trial.config.to_dict(),
        "eval": {k: summary["final_eval"][k] for k in EVAL_METRICS},
        **{k: summary[k] for k in RUN_METRICS},
    }


def _load_record(path: Path, trial: Trial) -> dict[str, Any] | None:
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if rec.get("key") != trial.key or not all(k in rec.get("eval", {}) for k in EVAL_METRICS):
        return None
    return rec


def _check_out(out: Path, config: dict[str, Any], resume: bool) -> None:
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {str(out)!r} is a file, expected a folder")
    meta = out / "sweep.json"
    check_stored_config(meta, config, "a sweep", SweepError)
    done = list((out / "trials").glob("*.json")) if (out / "trials").is_dir() else []
    if not resume and (done or meta.is_file()):
        raise SweepError(
            f"--out {str(out)!r} already holds a sweep ({len(done)} finished trials); pass "
            "--resume to continue it, or choose another --out"
        )


def run_sweep(
    spec: SweepSpec,
    out: Path,
    resume: bool = False,
    backend: str = "ray",
    address: str | None = None,
    num_cpus: int | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Run (or resume) the sweep into ``out``; returns the rows of ``sweep.csv``.

    ``backend="ray"``: each trial a Ray task reserving ``torch_threads`` CPUs (one trial per
    worker slot), on a local Ray of ``num_cpus`` CPUs or the cluster at ``address``;
    ``"local"``: one trial after another in this process."""
    log = log or get_logger(__name__).info
    if backend not in BACKENDS:
        raise SweepError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "ray":
        from visform.train.distributed import check_address, require_ray

        require_ray("visform sweep --backend ray")
        check_address(address)
    elif address is not None:
        raise SweepError("--address needs --backend ray")
    out = Path(out)
    plan = plan_sweep(spec, out)
    _check_out(out, plan.config, resume)
    write_json(out / "sweep.json", plan.config)

    records: dict[str, dict[str, Any]] = {}
    for t in plan.trials:
        rec = _load_record(out / "trials" / f"{t.key}.json", t) if resume else None
        if rec is not None:
            records[t.key] = rec
    pending = [t for t in plan.trials if t.key not in records]
    if records:
        log(f"resuming: {len(records)} of {len(plan.trials)} trials already finished")

    from tqdm import tqdm

    bar = tqdm(
        total=len(plan.trials), initial=len(records), desc="sweep", unit="trial",
        disable=not progress,
    )  # fmt: skip

    def done(trial: Trial, summary: dict[str, Any]) -> None:
        path = write_json(out / "trials" / f"{trial.key}.json", _record(trial, summary))
        records[trial.key] = json.loads(path.read_text())
        bar.update(1)

    try:
        if backend == "ray" and pending:
            from visform.train.distributed import connect, run_tasks

            connect(address, num_cpus=num_cpus if address is None else None)
            run_tasks(run_trial, pending, done, cpus=lambda t: t.config.torch_threads)
        else:
            for t in pending:
                done(t, run_trial(t))
    finally:
        bar.close()
    rows = [trial_row(plan, records[t.key]) for t in plan.trials]
    write_outputs(plan, rows, out)
    return rows
