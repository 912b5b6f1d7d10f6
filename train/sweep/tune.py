"""``visform sweep --backend ray``: the trials as a Ray Tune experiment.

One Tune trial per planned trial (``visform.train.sweep.run.plan_sweep``: the grid, or the
seeded random sample, every configuration validated on the driver before any work): Tune's
``param_space`` is a grid over the trial keys, so Tune's own search never invents a trial the
driver did not check, and a random search is the same sample on every run of the same spec.

A trial is one run of this project's trainer (``visform.train.ppo.train``) in a folder of the
Tune trial's own working directory (node-local: nothing needs a shared filesystem). The
trainer evaluates on its held-out seeds and checkpoints every ``eval_every`` steps
(``TuneOptions.reports`` evaluations per trial); each evaluation is reported to Tune
(``tune.report``) with that step's trainer checkpoint, which Tune copies to its storage (a
local folder or an object-store URI, through pyarrow). A failed trial (``FailureConfig``) or an
interrupted experiment (``Tuner.restore`` for ``--resume``) restores the trainer from the
newest complete checkpoint the trial's storage holds (Tune's own saved state may lag behind
it: ``_restore``) and continues at that step, exactly where the trainer would continue with
``visform train --resume``. ASHA stops a trial at a report (``num_timesteps``
is its time axis, ``eval_every`` its grace period); the final report carries the whole run
folder (model, statistics, evaluation), which the driver copies to ``out/trials/<key>/``.

After the experiment the driver writes ``out/trials/<key>.json`` for every trial in Tune's
results (those finished in an earlier, killed session included: Tune's state keeps them), and a
sweep whose every trial has a record resumes without starting Ray.

PBT is not offered: its exploit step continues one trial's checkpoint under another trial's
hyper-parameters, and the trainer's resume refuses a checkpoint of another configuration
(``visform.train.ppo``: only ``timesteps`` may change), which is the rule that keeps a resumed
run the run it was.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from visform.train.ppo import EVAL_METRICS
from visform.train.sweep.report import FINISHED, RUN_METRICS, STOPPED, trial_record

SCHEDULERS = ("fifo", "asha")
MODES = ("min", "max")
_POLL_S = 0.5
#: Files of the trainer's run folder a mid-run checkpoint needs (with ``checkpoint/``).
_RESUME_FILES = ("config.json",)
_REPORTED = "reported.json"


class TuneSweepError(ValueError):
    """Tune options that cannot run as asked (named), checked before any work."""


@dataclass(frozen=True)
class TuneOptions:
    """How Tune runs the trials. ``reports``: evaluations (and checkpoints) per trial, the
    points where ASHA may stop one; ``metric`` one of the evaluation metrics
    (``visform.train.ppo.EVAL_METRICS``) and ``mode`` whether lower or higher is better;
    ``max_concurrent`` trials at once (default: as many as the CPUs allow);
    ``max_failures`` retries of a failed trial, each from its last checkpoint; ``storage`` a
    folder or an object-store URI (``s3://bucket/prefix``, ``gs://...``, ``file:///...``) for
    Tune's state and checkpoints (default: ``out/tune``); ``grace`` and ``reduction`` ASHA's
    grace period (in reports) and reduction factor."""

    scheduler: str = "fifo"
    metric: str = "final_formation_error"
    mode: str = "min"
    reports: int = 4
    max_concurrent: int | None = None
    max_failures: int = 2
    storage: str | None = None
    grace: int = 1
    reduction: int = 2

    def __post_init__(self) -> None:
        if self.scheduler not in SCHEDULERS:
            raise TuneSweepError(
                f"scheduler: expected one of {', '.join(SCHEDULERS)}, got {self.scheduler!r}"
                + (" (PBT: see visform.train.sweep.tune's docstring)" if self.scheduler == "pbt"
                   else "")
            )  # fmt: skip
        if self.metric not in EVAL_METRICS:
            raise TuneSweepError(
                f"metric: expected one of {', '.join(EVAL_METRICS)}, got {self.metric!r}"
            )
        if self.mode not in MODES:
            raise TuneSweepError(f"mode: expected min or max, got {self.mode!r}")
        for name, low in (("reports", 1), ("max_failures", 0), ("grace", 1), ("reduction", 2)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise TuneSweepError(f"{name}: expected an integer >= {low}, got {v!r}")
        mc = self.max_concurrent
        if mc is not None and (isinstance(mc, bool) or not isinstance(mc, int) or mc < 1):
            raise TuneSweepError(f"max_concurrent: expected an integer >= 1, got {mc!r}")
        if self.scheduler == "asha" and self.reports < 2:
            raise TuneSweepError("scheduler asha: needs reports >= 2 (it stops trials at them)")


def eval_every(timesteps: int, reports: int) -> int:
    """The trainer's ``eval_every`` (and ``checkpoint_every``) for ``reports`` per trial."""
    return max(1, math.ceil(timesteps / reports))


# ----------------------------------------------------------------------------- the trial


def _eval_rows(path: Path) -> list[dict[str, float]]:
    if not path.is_file():
        return []
    try:
        rows = list(csv.DictReader(io.StringIO(path.read_text())))
    except (OSError, csv.Error):  # being rewritten: the next poll reads it whole
        return []
    out = []
    for r in rows:
        try:
            out.append({k: float(v) for k, v in r.items()})
        except (TypeError, ValueError):  # a line still being written
            continue
    return out


def _stage_checkpoint(run: Path, step: int, stage: Path) -> Path | None:
    """Copy the trainer's checkpoint of ``step`` (and what its resume needs) to ``stage``;
    None when the trainer has moved on to a later one (the copy is verified, not assumed)."""
    from visform.train.checkpoints import CHECKPOINT, latest_checkpoint

    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    try:
        shutil.copytree(run / CHECKPOINT, stage / CHECKPOINT)
        for name in _RESUME_FILES:
            shutil.copy2(run / name, stage / name)
        _, manifest = latest_checkpoint(stage, trust=True)
    except (OSError, ValueError):
        shutil.rmtree(stage, ignore_errors=True)
        return None
    if int(manifest["num_timesteps"]) != step:
        shutil.rmtree(stage, ignore_errors=True)
        return None
    return stage


def _lay_out(ckpt, run: Path) -> int | None:
    """Lay a Tune checkpoint out as the trainer's run folder; its step, or None (and no
    folder) when its trainer checkpoint is incomplete (a copy cut by a kill)."""
    from visform.train.checkpoints import latest_checkpoint
    from visform_env.io import parse_json, read_file

    shutil.rmtree(run, ignore_errors=True)
    try:
        with ckpt.as_directory() as d:
            shutil.copytree(d, run)
        step = int(parse_json(read_file(run / _REPORTED), run / _REPORTED)["num_timesteps"])
        with warnings.catch_warnings():  # a final run folder's checkpoint.prev: not used here
            warnings.simplefilter("ignore")
            _, manifest = latest_checkpoint(run, trust=True)  # complete; signed: the trainer's
    except (OSError, ValueError, KeyError, TypeError):
        shutil.rmtree(run, ignore_errors=True)
        return None
    return step if int(manifest["num_timesteps"]) == step else None


def stored_checkpoints(fs, trial_path: str) -> list[tuple[int, int, str]]:
    """``(step, index, path)`` of each checkpoint folder Tune persisted under ``trial_path`` on
    pyarrow filesystem ``fs`` whose ``reported.json`` reads, the newest step first (whole or
    not: ``_lay_out`` verifies)."""
    import pyarrow.fs as pafs

    try:
        infos = fs.get_file_info(pafs.FileSelector(trial_path, allow_not_found=True))
    except OSError:
        return []
    out = []
    for info in infos:
        name = info.base_name
        if info.type != pafs.FileType.Directory or not name.startswith("checkpoint_"):
            continue
        try:
            index = int(name.removeprefix("checkpoint_"))
            with fs.open_input_stream(f"{info.path}/{_REPORTED}") as f:
                step = int(json.loads(f.readall())["num_timesteps"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
        out.append((step, index, info.path))
    return sorted(out, reverse=True)


def _step_of(ckpt) -> int:
    """The step of a Tune checkpoint as its ``reported.json`` says (0: unreadable)."""
    try:
        with ckpt.filesystem.open_input_stream(f"{ckpt.path}/{_REPORTED}") as f:
            return int(json.loads(f.readall())["num_timesteps"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def _restore(ckpt, run: Path, resumed: bool) -> tuple[int, int]:
    """Lay out the checkpoint to continue from as the trainer's run folder; returns its step
    (0: none, start afresh) and the step of the one Tune handed back (0: none).

    Tune hands back the newest checkpoint its saved experiment state lists, but that state is
    a snapshot (every ``TUNE_GLOBAL_CHECKPOINT_S``, at least 10 s by default, and copied to the
    storage in the background): a driver killed between a trial's ``tune.report`` (which
    persists the checkpoint to the storage before the driver hears of it) and the next
    snapshot restores from an older checkpoint, or from none (seen: restarted at step 0 with
    a checkpoint at 1024 in the storage). So in a restored experiment (``resumed``) a trial
    continues from the newest complete checkpoint its own storage folder holds, when Tune's
    is its own or none; a checkpoint of another trial (a PBT exploit) is used as handed. Not
    in a fresh experiment: an earlier one's trial folders may sit under the same name."""
    from ray import tune

    handed = 0 if ckpt is None else _step_of(ckpt)
    storage = tune.get_context().get_storage()
    own = ckpt is None or Path(ckpt.path).parent.as_posix() == storage.trial_fs_path
    if resumed and own:
        fs = storage.storage_filesystem
        stored = stored_checkpoints(fs, storage.trial_fs_path)
        if stored:  # Tune's index may be stale too: never write over a persisted folder
            storage.current_checkpoint_index = max(storage.current_checkpoint_index,
                                                   max(i for _, i, _ in stored))  # fmt: skip
        for step, _, path in stored:
            if _lay_out(tune.Checkpoint(path, filesystem=fs), run) == step:
                return step, handed
    if ckpt is None:
        return 0, 0
    step = _lay_out(ckpt, run)
    if step is None:
        raise TuneSweepError(f"Tune's checkpoint {ckpt.path!r} is incomplete (a trainer "
                             "checkpoint that does not match its manifest)")  # fmt: skip
    return step, handed


def _metrics(values: dict[str, Any], step: int) -> dict[str, Any]:
    return {"num_timesteps": int(step), **{k: float(values[k]) for k in EVAL_METRICS}}


def trainable(config: dict[str, Any], trials: dict[str, Any], code: str,
              resumed: bool = False) -> None:
    """The Tune trial's body (on a worker): check this node runs the driver's code, lay out
    the trial's scenario from the bytes the driver read, restore the trainer from its newest
    checkpoint if there is one (``_restore``; ``resumed``: the experiment was restored),
    train in a thread and report each evaluation with its checkpoint, then the final one with
    the whole run folder."""
    from ray import tune

    from visform.train.distributed import check_code
    from visform.train.ppo import train
    from visform_env.io import write_json

    check_code(code)
    trial = trials[config["key"]]
    cfg = trial.worker_config(Path.cwd())
    run = Path.cwd() / "run"
    # restored_at: the step continued from; tune_checkpoint_at: the step of the checkpoint
    # Tune's state listed (lower when that state lagged behind the trial's storage)
    restored, handed = _restore(tune.get_checkpoint(), run, resumed)
    where = {"restored_at": restored, "tune_checkpoint_at": handed}
    outcome: dict[str, Any] = {}

    def body() -> None:
        try:
            outcome["summary"] = train(cfg, run, resume=restored > 0, progress_bar=False)[1]
        except BaseException as e:  # re-raised in the trial's thread, which Tune watches
            outcome["error"] = e

    worker = threading.Thread(target=body, name=f"train-{trial.key}", daemon=True)
    worker.start()
    last = restored
    stage = Path.cwd() / "stage"

    def report_new() -> None:
        nonlocal last
        for row in _eval_rows(run / "eval.csv"):
            step = int(row["num_timesteps"])
            if step <= last or step >= cfg.timesteps:  # the final evaluation: reported below
                continue
            staged = _stage_checkpoint(run, step, stage)
            if staged is not None:
                write_json(staged / _REPORTED, {"num_timesteps": step, "key": trial.key})
            result = {**_metrics(row, step), **where, "finished": False}
            tune.report(result, checkpoint=tune.Checkpoint.from_directory(staged)
                        if staged is not None else None)  # fmt: skip
            shutil.rmtree(stage, ignore_errors=True)
            last = step

    while worker.is_alive():
        worker.join(_POLL_S)
        report_new()
    if "error" in outcome:
        raise outcome["error"]
    summary = outcome["summary"]
    write_json(run / _REPORTED, {"num_timesteps": summary["num_timesteps"], "key": trial.key})
    final = {
        **_metrics(summary["final_eval"], summary["num_timesteps"]),
        **{k: summary[k] for k in RUN_METRICS if k != "num_timesteps"},
        **where,
        "finished": True,
    }
    tune.report(final, checkpoint=tune.Checkpoint.from_directory(run))


# ----------------------------------------------------------------------------- the driver


def storage_of(opts: TuneOptions, out: Path) -> tuple[str, Any]:
    """``(storage_path, pyarrow filesystem or None)``: a URI is resolved by pyarrow (an
    unknown scheme or a bucket out of reach fails here, naming it), a folder made absolute."""
    if opts.storage is None:
        return str((out / "tune").resolve()), None
    if "://" not in opts.storage:
        return str(Path(opts.storage).resolve()), None
    import pyarrow.fs

    try:
        fs, path = pyarrow.fs.FileSystem.from_uri(opts.storage)
    except (pyarrow.ArrowInvalid, pyarrow.ArrowNotImplementedError, OSError) as e:
        raise TuneSweepError(f"--storage {opts.storage!r}: {e}") from None
    return path, fs


def run_tune(
    plan,
    pending: list,
    out: Path,
    opts: TuneOptions,
    resume: bool,
    done: Callable[[Any, dict[str, Any], Path | None], None],
    log: Callable[[str], None],
    address: str | None = None,
    num_cpus: int | None = None,
    ship: tuple[bool, bool] = (False, False),
    progress: bool = True,
    name: str = "visform-sweep",
) -> None:
    """Run ``pending`` (trials without a record) as a Tune experiment; ``done(trial, record,
    run folder or None)`` on the driver for each trial that completed (after the experiment:
    a trial finished in an earlier, killed session is in the restored results). ``resume``
    restores the experiment from ``opts.storage`` when it holds one of this sweep
    (``Tuner.restore``: finished trials kept, interrupted and errored ones continued from their
    last checkpoint). ``ship``: ``connect``'s ``(ship_code, share_key)``; ``name``
    the experiment's (one per sweep configuration)."""
    from visform.train.distributed import code_version, connect

    ray = connect(address, num_cpus=num_cpus if address is None else None, ship_code=ship[0],
                  share_key=ship[1])  # fmt: skip
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler, FIFOScheduler

    by_key = {t.key: t for t in pending}
    # the trials (with their scenario files' bytes) go to the workers by value
    every = {t.key: t for t in plan.trials}  # a restored experiment's trials are the plan's
    storage, fs = storage_of(opts, out)
    exp = f"{storage.rstrip('/')}/{name}"
    restoring = resume and tune.Tuner.can_restore(exp, storage_filesystem=fs)
    fn = tune.with_parameters(trainable, trials=every, code=code_version(), resumed=restoring)
    cpus = max(t.config.torch_threads for t in plan.trials)
    # CPUs only: the trainer runs on the CPU (visform.train.algorithms builds every learner with
    # device="cpu": small MLPs, a numba simulator), so a GPU request would idle the GPU
    fn = tune.with_resources(fn, {"cpu": cpus})

    if opts.scheduler == "asha":
        step = eval_every(plan.spec.base.timesteps, opts.reports)
        scheduler = ASHAScheduler(
            time_attr="num_timesteps", max_t=plan.spec.base.timesteps, grace_period=step *
            opts.grace, reduction_factor=opts.reduction,
        )  # fmt: skip
    else:
        scheduler = FIFOScheduler()
    if restoring:
        log(f"resuming Tune experiment {exp}")
        tuner = tune.Tuner.restore(exp, fn, resume_unfinished=True, resume_errored=True,
                                   storage_filesystem=fs)  # fmt: skip
    else:
        tuner = tune.Tuner(
            fn,
            param_space={"key": tune.grid_search([t.key for t in pending])},
            tune_config=tune.TuneConfig(
                metric=opts.metric,
                mode=opts.mode,
                scheduler=scheduler,
                max_concurrent_trials=opts.max_concurrent,
                trial_dirname_creator=lambda t: f"trial-{t.config['key']}",
            ),
            run_config=tune.RunConfig(
                name=name,
                storage_path=storage,
                storage_filesystem=fs,
                failure_config=tune.FailureConfig(max_failures=opts.max_failures),
                checkpoint_config=tune.CheckpointConfig(num_to_keep=2),
                verbose=1 if progress else 0,
            ),
        )
    results = tuner.fit()
    for result in results:  # every trial of the experiment, those of an earlier session too
        key = (result.config or {}).get("key")
        metrics = result.metrics or {}
        if key not in by_key or result.error is not None or "num_timesteps" not in metrics:
            continue
        status = FINISHED if metrics.get("finished") else STOPPED
        folder = None
        if status == FINISHED and result.checkpoint is not None:
            folder = Path(out) / "trials" / f".{key}.incoming"
            shutil.rmtree(folder, ignore_errors=True)
            result.checkpoint.to_directory(str(folder))
        done(by_key[key], trial_record(by_key[key], metrics, status), folder)
    errors = [r for r in results if r.error is not None]
    del ray
    if errors:
        first = errors[0]
        raise RuntimeError(
            f"{len(errors)} of {len(results)} trials failed after {opts.max_failures} retries; "
            f"finished trials are kept (rerun with --resume). First: {first.error}"
        ) from first.error


__all__ = [
    "SCHEDULERS",
    "TuneOptions",
    "TuneSweepError",
    "eval_every",
    "run_tune",
    "trainable",
]
