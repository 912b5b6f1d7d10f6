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
local folder or an object-store URI, through pyarrow). The trial copies each checkpoint in the
trainer's own thread, through ``train``'s ``on_checkpoint`` hook, before the trainer writes the
next one: every report carries its checkpoint, on a quiet machine or a loaded one. A failed
trial (``FailureConfig``) or an interrupted experiment (``Tuner.restore`` for ``--resume``)
restores the trainer from the newest complete checkpoint the trial's storage holds (Tune's
own saved state may lag behind it: ``_restore``) and continues at that step, exactly where
the trainer would continue with ``visform train --resume``. ASHA stops a trial at a report
(``num_timesteps`` is its time axis, ``eval_every`` its grace period); the final report
carries the whole run folder (model, statistics, evaluation), which the driver copies to
``out/trials/<key>/``.

After the experiment the driver writes ``out/trials/<key>.json`` for every trial in Tune's
results (those finished in an earlier, killed session included: Tune's state keeps them), and a
sweep whose every trial has a record resumes without starting Ray.

PBT (``--scheduler pbt``, ``PopulationBasedTraining`` on ``num_timesteps``, one report its
perturbation interval) perturbs the grid's axes, each of which must be a hyper-parameter the
trainer's resume may change on a restored learner (``visform.train.ppo.MUTABLE``:
learning_rate, clip_range, ent_coef, vf_coef, max_grad_norm, n_epochs for PPO; ``pbt_axes``
refuses any other, naming it). Its exploit step hands a trial another trial's checkpoint with
that trial's config perturbed: the trial then trains that lineage's planned configuration under
the perturbed values (``trainable``), the only difference the trainer's resume lets through
(``train(..., mutable=True)``); everything else (the scenario, the network, gamma, ...) must be
the checkpoint's, or the resume refuses, naming the field.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import queue
import shutil
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from visform.train.ppo import EVAL_METRICS
from visform.train.sweep.report import FINISHED, RUN_METRICS, STOPPED, trial_record

SCHEDULERS = ("fifo", "asha", "pbt")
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
            )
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
        if self.scheduler == "pbt" and self.reports < 2:
            raise TuneSweepError("scheduler pbt: needs reports >= 2 (it exploits at them)")


def pbt_axes(plan) -> tuple[str, ...]:
    """The hyper-parameters ``--scheduler pbt`` perturbs: every grid axis, each one the
    trainer's resume may change (``visform.train.ppo.MUTABLE`` for the sweep's algorithm),
    since an exploit continues another trial's checkpoint; any other axis (a scenario field,
    ``net_arch``, ``gamma``, ...) is refused here, naming it, before any work."""
    from visform.train.ppo import MUTABLE

    algo = plan.spec.base.algorithm
    free = MUTABLE.get(algo, ())
    for a in plan.axes:
        if a.scenario or a.name not in free:
            raise TuneSweepError(
                f"--scheduler pbt: --grid {a.name} is not a hyper-parameter PBT may perturb: an "
                f"exploit continues another trial's checkpoint, which {algo} can do under other "
                f"values of {', '.join(free)} only"
            )
    return tuple(a.name for a in plan.axes)


def _mutations(plan) -> dict[str, Any]:
    """PBT's ``hyperparam_mutations``: an axis's values (PBT moves to a neighbour or draws
    again) or its distribution (PBT scales by 0.8 or 1.2, or draws again)."""
    from ray import tune

    out: dict[str, Any] = {}
    for a in plan.axes:
        if a.dist is None:
            out[a.name] = list(a.values)
            continue
        kind, low, high = a.dist
        out[a.name] = (tune.randint(int(low), int(high)) if kind == "randint" else
                       getattr(tune, kind)(low, high))  # fmt: skip
    return out


def _pbt(**kwargs):
    """Tune's ``PopulationBasedTraining``, except at a trial's final report: an exploit there
    (seen) hands the finished trial another's final run folder, which it "continues" for 0
    steps, so its record would be the other's model under hyper-parameters it never trained
    with."""
    from ray.tune.schedulers import PopulationBasedTraining

    class FinalReportKept(PopulationBasedTraining):
        def on_trial_result(self, tune_controller, trial, result):
            if result.get("finished"):
                return self.CONTINUE
            return super().on_trial_result(tune_controller, trial, result)

    return FinalReportKept(**kwargs)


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
    None when the copy is not whole or not that step's (verified, not assumed)."""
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


def _lay_out(ckpt, run: Path) -> tuple[int, str | None] | None:
    """Lay a Tune checkpoint out as the trainer's run folder; its step and lineage (the
    planned trial whose configuration it trains, ``trainable``), or None (and no folder) when
    its trainer checkpoint is incomplete (a copy cut by a kill)."""
    from visform.train.checkpoints import latest_checkpoint
    from visform_env.io import parse_json, read_file

    shutil.rmtree(run, ignore_errors=True)
    try:
        with ckpt.as_directory() as d:
            shutil.copytree(d, run)
        reported = parse_json(read_file(run / _REPORTED), run / _REPORTED)
        step, lineage = int(reported["num_timesteps"]), reported.get("key")
        with warnings.catch_warnings():  # a final run folder's checkpoint.prev: not used here
            warnings.simplefilter("ignore")
            _, manifest = latest_checkpoint(run, trust=True)  # complete; signed: the trainer's
    except (OSError, ValueError, KeyError, TypeError):
        shutil.rmtree(run, ignore_errors=True)
        return None
    return (step, lineage) if int(manifest["num_timesteps"]) == step else None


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


def _restore(ckpt, run: Path, resumed: bool) -> tuple[int, int, str | None]:
    """Lay out the checkpoint to continue from as the trainer's run folder; returns its step
    (0: none, start afresh), the step of the one Tune handed back (0: none) and its lineage
    (None: none).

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
            got = _lay_out(tune.Checkpoint(path, filesystem=fs), run)
            if got is not None and got[0] == step:
                return step, handed, got[1]
    if ckpt is None:
        return 0, 0, None
    got = _lay_out(ckpt, run)
    if got is None:
        raise TuneSweepError(f"Tune's checkpoint {ckpt.path!r} is incomplete (a trainer "
                             "checkpoint that does not match its manifest)")  # fmt: skip
    return got[0], handed, got[1]


def _metrics(values: dict[str, Any], step: int) -> dict[str, Any]:
    return {"num_timesteps": int(step), **{k: float(values[k]) for k in EVAL_METRICS}}


def trainable(config: dict[str, Any], trials: dict[str, Any], code: str,
              resumed: bool = False, pbt: tuple[str, ...] = ()) -> None:
    """The Tune trial's body (on a worker): check this node runs the driver's code, lay out
    the trial's scenario from the bytes the driver read, restore the trainer from its newest
    checkpoint if there is one (``_restore``; ``resumed``: the experiment was restored),
    train in a thread and report each evaluation with its checkpoint (copied by the trainer's
    ``on_checkpoint`` hook while it is that step's), then the final one with the whole run
    folder.

    The trial trains its lineage's planned configuration: its own, or after a PBT exploit the
    trial whose checkpoint it continues (``config["key"]``, which PBT copies with the rest of
    the clone's config; a checkpoint's ``reported.json`` names it too), with ``pbt``'s
    hyper-parameters taken from ``config`` (PBT's perturbed values); the trainer's resume
    accepts a checkpoint trained under other values of exactly those
    (``visform.train.ppo.MUTABLE``)."""
    from ray import tune

    from visform.train.distributed import check_code
    from visform.train.ppo import train
    from visform_env.io import write_json

    check_code(code)
    run = Path.cwd() / "run"
    # restored_at: the step continued from; tune_checkpoint_at: the step of the checkpoint
    # Tune's state listed (lower when that state lagged behind the trial's storage)
    restored, handed, lineage = _restore(tune.get_checkpoint(), run, resumed)
    if restored == 0 and run.exists():
        # No checkpoint to continue from: the trial starts again from step 0, and a run folder
        # left in this scratch working directory by an earlier start of it (a retry after a
        # failure, or PBT restarting a trial whose last report carried no checkpoint: seen on
        # a quiet CI machine) is stale; the trainer would rightly refuse to write over it.
        shutil.rmtree(run)
    trial = trials[lineage or config["key"]]
    hp = {name: config[name] for name in pbt}
    cfg = dataclasses.replace(trial.worker_config(Path.cwd()), **hp)
    where = {"restored_at": restored, "tune_checkpoint_at": handed, "lineage": trial.key,
             **({"hp": hp} if pbt else {})}  # fmt: skip
    outcome: dict[str, Any] = {}
    stage = Path.cwd() / "stage"
    staged: queue.SimpleQueue = queue.SimpleQueue()

    def keep(step: int) -> None:
        """The trainer's hook (its thread, the trainer waiting): copy the checkpoint of
        ``step`` while it is still that step's, with the evaluation it was reported with.
        Polling the run folder from this thread instead lost the race on a quiet machine:
        the trainer had written the next checkpoint before the copy, so reports carried
        none and PBT's exploits started over from step 0."""
        if step >= cfg.timesteps:  # the final checkpoint: reported with the whole run below
            return
        row = next((r for r in _eval_rows(run / "eval.csv")
                    if int(r["num_timesteps"]) == step), None)  # fmt: skip
        if row is None:  # a checkpoint without an evaluation of its step: nothing to report
            return
        folder = _stage_checkpoint(run, step, stage / str(step))
        if folder is None:
            raise TuneSweepError(f"trial {trial.key}: the trainer's checkpoint of step {step} "
                                 "did not copy whole")  # fmt: skip
        write_json(folder / _REPORTED, {"num_timesteps": step, "key": trial.key})
        staged.put((step, row, folder))

    def body() -> None:
        try:
            outcome["summary"] = train(cfg, run, resume=restored > 0, progress_bar=False,
                                       mutable=bool(pbt), on_checkpoint=keep)[1]  # fmt: skip
        except BaseException as e:  # re-raised in the trial's thread, which Tune watches
            outcome["error"] = e

    worker = threading.Thread(target=body, name=f"train-{trial.key}", daemon=True)
    worker.start()

    def report_staged() -> None:
        # tune.report from the trial's own thread (where Tune's session runs); it persists the
        # checkpoint to the storage before it returns, so the staged copy goes after it
        while not staged.empty():
            step, row, folder = staged.get()
            if step > restored:  # defensive: the trainer does not checkpoint its start again
                result = {**_metrics(row, step), **where, "finished": False}
                tune.report(result, checkpoint=tune.Checkpoint.from_directory(folder))
            shutil.rmtree(folder, ignore_errors=True)

    while worker.is_alive():
        worker.join(_POLL_S)
        report_staged()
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
    pbt = pbt_axes(plan) if opts.scheduler == "pbt" else ()
    fn = tune.with_parameters(trainable, trials=every, code=code_version(), resumed=restoring,
                              pbt=pbt)  # fmt: skip
    cpus = max(t.config.torch_threads for t in plan.trials)
    # CPUs only: the trainer runs on the CPU (visform.train.algorithms builds every learner with
    # device="cpu": small MLPs, a numba simulator), so a GPU request would idle the GPU
    fn = tune.with_resources(fn, {"cpu": cpus})

    step = eval_every(plan.spec.base.timesteps, opts.reports)
    space: dict[str, Any] = {"key": tune.grid_search([t.key for t in pending])}
    if opts.scheduler == "asha":
        scheduler = ASHAScheduler(
            time_attr="num_timesteps", max_t=plan.spec.base.timesteps, grace_period=step *
            opts.grace, reduction_factor=opts.reduction,
        )  # fmt: skip
    elif pbt:
        # each trial starts at its planned values (PBT's config holds them, to perturb)
        start = {t.key: dict(t.params) for t in plan.trials}
        space.update({n: tune.sample_from(lambda spec, n=n: start[spec.config.key][n])
                      for n in pbt})  # fmt: skip
        scheduler = _pbt(
            time_attr="num_timesteps", perturbation_interval=step,
            hyperparam_mutations=_mutations(plan),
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
            param_space=space,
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
                # PBT: every checkpoint kept, one a trial is about to exploit included
                checkpoint_config=tune.CheckpointConfig(num_to_keep=None if pbt else 2),
                verbose=1 if progress else 0,
            ),
        )
    results = tuner.fit()
    for result in results:  # every trial of the experiment, those of an earlier session too
        # the trial's own key is its folder's (a PBT exploit copies another's config["key"])
        key = Path(result.path).name.removeprefix("trial-") if result.path else None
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
