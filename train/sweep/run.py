"""Hyper-parameter and scenario sweeps over this project's trainer (``visform.train.ppo``), one
trial per grid point (or random sample) and seed, run in-process or on Ray Tune
(``visform.train.sweep.tune``).

A grid axis is ``name=v1,v2,...``: ``name`` a ``TrainConfig`` field (``learning_rate``,
``net_arch``, ...) or a scenario field ``section.field`` (``noise.pixel_std``), values read
as TOML (``net_arch=[64,64],[32]``). With ``samples`` (random search) each trial draws every
axis independently, from its values or from ``uniform(a,b)``, ``loguniform(a,b)`` or
``randint(a,b)`` (``b`` excluded), with a generator seeded by ``search_seed``: the same spec is
the same sample. Every trial's configuration is built and validated before any work, so a bad
name or value fails at once, naming it.

A trial's key hashes what it computes: its ``TrainConfig`` with the scenario file replaced by
the SHA-256 of its bytes, and the resolved scenario; editing the .toml makes new trials, and
the same file under another path or working directory is the same trial. The driver reads a
scenario file once; Tune's workers get its bytes, never its path.

Each trial's run folder ends in ``out/trials/<key>/`` (the run folder of ``visform train``) and
its record, with the trainer's final held-out evaluation (``TrainConfig.eval_seed``: seeds no
training episode uses), in ``out/trials/<key>.json`` (atomically). ``--resume`` keeps trials
with a record; the local backend reruns the others from scratch, Tune continues them from their
last checkpoint (``visform.train.sweep.tune``). Outputs: ``sweep.csv``, ``sweep.md``,
``sweep.png`` and ``sweep.json`` (the configuration, which a resumed sweep must match); the
outputs are ``visform.train.sweep.report``'s.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import random
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from visform.train.ppo import EVAL_METRICS, TrainConfig
from visform.train.sweep.report import FINISHED, trial_record, trial_row, write_outputs
from visform.train.sweep.tune import TuneOptions, eval_every, pbt_axes, storage_of
from visform_env.config import ConfigError
from visform_env.io import (
    as_stored,
    check_stored_config,
    read_file,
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
    #: random search only: ``(kind, low, high)`` with kind uniform, loguniform or randint
    dist: tuple[str, float, float] | None = None

    def draw(self, rng: random.Random) -> tuple[Any, str]:
        """One random value and its text (for a scenario override and the label)."""
        if self.dist is None:
            j = rng.randrange(len(self.values))
            return self.values[j], self.raw[j]
        kind, low, high = self.dist
        if kind == "randint":
            v: Any = rng.randrange(int(low), int(high))
        elif kind == "loguniform":
            v = float(f"{math.exp(rng.uniform(math.log(low), math.log(high))):.6g}")
        else:
            v = float(f"{rng.uniform(low, high):.6g}")
        return v, repr(v)


@dataclass(frozen=True)
class Trial:
    key: str
    params: tuple[tuple[str, Any], ...]  # (axis name, value) in grid order
    seed: int
    config: TrainConfig
    folder: str  # absolute: where the local backend trains
    #: a scenario .toml's bytes as the driver read them (None: a bundled scenario)
    scenario_bytes: bytes | None = None

    def worker_config(self, where: Path) -> TrainConfig:
        """The trial's configuration on a worker: the scenario file written from the driver's
        bytes into ``where`` (the trial's own folder), under its own name, so its ``name``
        and contents are the driver's whatever this node's paths."""
        if self.scenario_bytes is None:
            return self.config
        path = Path(where) / "scenario" / Path(self.config.scenario).name
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.is_file() or path.read_bytes() != self.scenario_bytes:
            path.write_bytes(self.scenario_bytes)
        return dataclasses.replace(self.config, scenario=str(path))


@dataclass(frozen=True)
class SweepSpec:
    """What to sweep: ``grid`` items ``"name=v1,v2"``, each combination once per seed, on top
    of ``base`` (the trainer's configuration: scenario, timesteps, other fields)."""

    grid: tuple[str, ...]
    seeds: tuple[int, ...] = (0,)
    base: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    #: random search: this many draws (each run once per seed); None: the full grid
    samples: int | None = None
    search_seed: int = 0

    def __post_init__(self) -> None:
        n = self.samples
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise SweepError(f"samples: expected an integer >= 1, got {n!r}")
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
    dist = _parse_dist(item, name, raw.strip(), scenario)
    if dist is not None:
        return Axis(name, (), (), scenario, dist)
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


_DISTS = ("uniform", "loguniform", "randint")


def _parse_dist(item: str, name: str, raw: str, scenario: bool) -> tuple[str, float, float] | None:
    kind, sep, rest = raw.partition("(")
    if not sep or kind.strip() not in _DISTS:
        return None
    kind = kind.strip()
    parts = rest.rstrip().removesuffix(")").split(",")
    try:
        low, high = (float(x) for x in parts)
    except ValueError:
        raise SweepError(f"--grid {item!r}: expected {kind}(LOW,HIGH) with two numbers") from None
    if not low < high or (kind == "loguniform" and low <= 0):
        raise SweepError(f"--grid {item!r}: expected 0 < LOW < HIGH" if kind == "loguniform"
                         else f"--grid {item!r}: expected LOW < HIGH")  # fmt: skip
    if kind == "randint" and (low != int(low) or high != int(high)):
        raise SweepError(f"--grid {item!r}: randint takes integers")
    return kind, low, high


def scenario_identity(cfg: TrainConfig) -> tuple[dict[str, Any], bytes | None]:
    """``(what the trial's key hashes, the scenario file's bytes or None)``: the
    ``TrainConfig`` with a scenario file named by the SHA-256 of its bytes (read once, here),
    and the resolved scenario or distribution."""
    train = cfg.to_dict()
    data = None
    if Path(cfg.scenario).suffix == ".toml":
        data = read_file(cfg.scenario)
        train["scenario"] = "sha256:" + hashlib.sha256(data).hexdigest()
    resolved = cfg.scenario_config()
    resolved = resolved.to_dict() if hasattr(resolved, "to_dict") else resolved
    return {"train": train, "scenario": as_stored(resolved)}, data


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
    if spec.samples is None and any(a.dist for a in axes):
        bad = next(a.name for a in axes if a.dist)
        raise SweepError(f"--grid {bad}: a distribution needs random search (--samples N)")
    out = Path(out).resolve()
    if spec.samples is None:
        combos = [
            [(a.values[j], a.raw[j]) for a, j in zip(axes, combo, strict=True)]
            for combo in itertools.product(*(range(len(a.values)) for a in axes))
        ]
    else:
        rng = random.Random(spec.search_seed)
        combos = [[a.draw(rng) for a in axes] for _ in range(spec.samples)]
    trials = []
    seen: set[str] = set()
    for combo in combos:
        changes: dict[str, Any] = {}
        sets = list(spec.base.sets)
        for a, (value, raw) in zip(axes, combo, strict=True):
            if a.scenario:
                sets.append(f"{a.name}={raw}")
            else:
                changes[a.name] = value
        label = ", ".join(f"{a.name}={raw}" for a, (_, raw) in zip(axes, combo, strict=True))
        for seed in spec.seeds:
            try:
                cfg = dataclasses.replace(spec.base, **changes, sets=tuple(sets), seed=seed)
                identity, data = scenario_identity(cfg)  # a scenario, or a distribution
            except ValueError as e:  # ConfigError included: it names section.field
                raise SweepError(f"--grid ({label}): {e}") from None
            key = _hash(identity)
            if key in seen:  # a random search drew the same point twice
                continue
            seen.add(key)
            params = tuple((a.name, v) for a, (v, _) in zip(axes, combo, strict=True))
            trials.append(Trial(key, params, seed, cfg, str(out / "trials" / key), data))
    config = {
        "grid": [{"name": a.name, "values": list(a.values), **({"dist": list(a.dist)}
                  if a.dist else {})} for a in axes],  # fmt: skip
        "seeds": list(spec.seeds),
        "base": scenario_identity(spec.base)[0],
        "trials": len(trials),
        **({"samples": spec.samples, "search_seed": spec.search_seed} if spec.samples else {}),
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
    tune: TuneOptions | None = None,
    ship_code: bool = False,
    share_key: bool = False,
) -> list[dict[str, Any]]:
    """Run (or resume) the sweep into ``out``; returns the rows of ``sweep.csv``.

    ``backend="ray"``: the trials as a Ray Tune experiment (``tune``: the scheduler, reports,
    storage, ...; ``visform.train.sweep.tune``), each trial reserving ``torch_threads`` CPUs,
    on a local Ray of ``num_cpus`` CPUs or the cluster at ``address`` (``ship_code``: this
    process's visform sent to the workers through ``runtime_env``; ``share_key``: the signing
    key too, for checkpoints a trial continues on another node); ``"local"``: one trial
    after another in this process, from scratch. A sweep whose every trial has a record
    resumes without starting Ray."""
    log = log or get_logger(__name__).info
    if backend not in BACKENDS:
        raise SweepError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "ray":
        from visform.train.distributed import check_address, require_ray

        require_ray("visform sweep --backend ray")
        check_address(address)
    elif address is not None:
        raise SweepError("--address needs --backend ray")
    elif tune is not None and tune != TuneOptions():
        raise SweepError("the Tune options (--scheduler, --reports, --storage, ...) need "
                         "--backend ray")  # fmt: skip
    opts = tune or TuneOptions()
    if backend == "ray":  # the trainer evaluates and checkpoints at each report
        every = eval_every(spec.base.timesteps, opts.reports)
        spec = dataclasses.replace(
            spec, base=dataclasses.replace(spec.base, eval_every=every, checkpoint_every=every)
        )
    out = Path(out)
    plan = plan_sweep(spec, out)
    if backend == "ray":
        storage_of(opts, out)  # a bad URI fails here
        if opts.scheduler == "pbt":
            pbt_axes(plan)  # an axis PBT cannot perturb, likewise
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

    def done(trial: Trial, rec: dict[str, Any], folder: Path | None = None) -> None:
        if folder is not None:  # a Tune trial's final run folder, copied from the storage
            target = out / "trials" / trial.key
            shutil.rmtree(target, ignore_errors=True)
            folder.rename(target)
        path = write_json(out / "trials" / f"{trial.key}.json", rec)
        records[trial.key] = json.loads(path.read_text())

    if backend == "ray" and pending:
        from visform.train.sweep.tune import run_tune

        name = f"visform-sweep-{_hash(plan.config)[:10]}"  # one experiment per configuration
        run_tune(plan, pending, out, opts, resume, done, log, address, num_cpus,
                 (ship_code, share_key), progress, name)  # fmt: skip
    elif pending:
        from tqdm import tqdm

        for t in tqdm(pending, desc="sweep", unit="trial", disable=not progress):
            summary = run_trial(t)
            done(t, trial_record(t, {**summary["final_eval"], **summary}, FINISHED))
    rows = [trial_row(plan, records[t.key]) for t in plan.trials]
    write_outputs(plan, rows, out)
    return rows
