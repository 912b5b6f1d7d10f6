"""Training the followers (stable-baselines3, PPO or SAC), optionally with the shield in the loop.

Read top to bottom: the environment (every follower of every copy a slot of one ``VecEnv``, one
shared policy), the callbacks (checkpoints, evaluation), the evaluation and the loop; the
hyper-parameters (``TrainConfig``) are ``visform.train.hparams``'s, the learner
(``TrainConfig.algorithm``) is ``visform.train.algorithms``'s registry entry, built and
restored through it, so nothing here writes into an SB3 learner's rollout.

The shield in the loop. With ``shield=True`` every proposed action passes the CBF-QP before
the env applies it, so exploration itself never leaves the safe set. The learner sees the
action actually applied: it is in its next observation (the follower's odometry, the last two
entries) and it is what the reward and the next state follow from; the shield is part of the
dynamics the policy learns, and the learner's buffer holds the action it proposed
(``learn_from="proposed"``, the one mode left: writing the shield's output into PPO's rollout
buffer instead collapsed on paper_single, 300k steps, seed 0: final formation error 0.69 m with
the shield correcting 78% of the steps, against 0.007 m and 9%, and it needed writes into SB3's
rollout locals). ``shield_penalty`` subtracts ``w * ||a_safe - a_proposed||`` from the reward,
which teaches the policy to propose actions the shield need not correct (default 0.1; 0 turns
it off; with ``policy="residual"`` and ``shield_penalty_on="learned"`` only what the learned
correction added, ``visform.train.residual``).

Checkpoints are ``visform.train.checkpoints``'s: each holds everything ``--resume`` needs to
continue exactly where it left off, behind a signed manifest written last.
"""

from __future__ import annotations

import hashlib
import json
import time
import uuid
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from visform.train.algorithms import algorithm
from visform.train.checkpoints import (
    CHECKPOINT,
    PREVIOUS,
    WALL,
    CheckpointWarning,
    latest_checkpoint,
    restore_checkpoint,
    save_checkpoint,
    save_policy,
)
from visform.train.extras import require
from visform.train.hparams import TrainConfig, read_run_config, train_config_from
from visform.train.run_folder import POLICY_FILES
from visform_env.config import ScenarioConfig
from visform_env.io import (
    as_stored,
    folder_lock,
    read_manifest,
    write_json,
    write_manifest,
    write_text,
)

#: The held-out evaluation's metrics (means over the episodes), in ``eval.csv`` order.
EVAL_METRICS = (
    "final_formation_error",
    "rms_formation_error",
    "min_barrier",
    "violation_fraction",
    "return",
    "episode_cost",
    "intervention_rate",
)

# ----------------------------------------------------------------------------- environment


def make_vec_env(cfg: TrainConfig, scenario: ScenarioConfig):
    from stable_baselines3.common.vec_env import VecNormalize

    from visform.train.mixture import slot_env

    venv = slot_env(cfg, scenario)
    return VecNormalize(
        venv, norm_obs=cfg.normalize_obs, norm_reward=cfg.normalize_reward, gamma=cfg.gamma
    )


# ----------------------------------------------------------------------------- callbacks


def _first_due(start: int, every: int, rollout: int, minimum: int) -> int:
    """The smallest multiple of ``every``, at least ``minimum``, that a rollout boundary at or
    after ``start`` (boundaries ``rollout`` apart) reaches first: the schedule of a run that
    was never interrupted, so a resumed run evaluates at the same steps."""
    m = max(minimum, (start - rollout) // every + 1)
    return m * every


def _callbacks(
    cfg: TrainConfig, out: Path, scenario: ScenarioConfig, start_step: int, clock=None,
    resumed: bool = False, identity: dict | None = None,
    on_checkpoint: Callable[[int], None] | None = None,
):  # fmt: skip
    from stable_baselines3.common.callbacks import BaseCallback

    class Periodic(BaseCallback):
        """Checkpoints and evaluation at rollout boundaries (a consistent state to resume)."""

        def _on_training_start(self) -> None:
            rollout = algorithm(cfg.algorithm).rollout(self.model)
            # a fresh run checkpoints at once; a resumed one has its checkpoint at start_step
            self.next_ckpt = (
                start_step // cfg.checkpoint_every * cfg.checkpoint_every + cfg.checkpoint_every
                if resumed and cfg.checkpoint_every
                else start_step
            )
            self.next_eval = (
                _first_due(start_step, cfg.eval_every, rollout, 1) if cfg.eval_every else None
            )

        def _on_rollout_start(self) -> None:
            n = self.model.num_timesteps
            saved = False
            if cfg.checkpoint_every and n >= self.next_ckpt:
                if clock is not None:
                    setattr(self.model, WALL, clock())
                save_checkpoint(self.model, out / CHECKPOINT, algorithm(cfg.algorithm), identity)
                saved = True
                while self.next_ckpt <= n:
                    self.next_ckpt += cfg.checkpoint_every
            if self.next_eval is not None and n >= self.next_eval:
                evaluate_during_training(self.model, cfg, scenario, out, self.logger)
                while self.next_eval <= n:
                    self.next_eval += cfg.eval_every
            if saved and on_checkpoint is not None:
                # in the trainer's thread, before the next rollout: the checkpoint (and the
                # evaluation of this step, if one was due) stay as they are until it returns
                on_checkpoint(int(n))

        def _on_step(self) -> bool:
            return True

    class Safety(BaseCallback):
        """Log true-visibility violations seen during training."""

        def _on_rollout_end(self) -> None:
            venv = self.model.get_env().venv
            self.logger.record("safety/train_violations", venv.violations)
            self.logger.record("safety/train_violation_rate", venv.violations / max(1, venv.steps))
            self.logger.record("safety/train_cost_rate", venv.cost / max(1, venv.steps))

        def _on_step(self) -> bool:
            return True

    from visform.train.lagrangian import LagrangianCallback

    cost = LagrangianCallback(cfg.cost_limit, cfg.lagrangian_lr, cfg.method == "lagrangian")
    return [Periodic(), Safety(), cost]


# ----------------------------------------------------------------------------- evaluation


def evaluate_during_training(
    model, cfg: TrainConfig, scenario: ScenarioConfig, out: Path, logger=None
) -> dict[str, float]:
    """Held-out seeds, the metrics of ``visform run``, averaged; appended to ``eval.csv``. A
    distribution is evaluated on one scenario per group size (``eval_scenarios``)."""
    from visform.baselines.rollout import episode_metrics, rollout
    from visform.train.mixture import eval_scenarios
    from visform.train.observe import observe_factory
    from visform.train.policy import LearnedPolicy
    from visform.train.residual import residual_factory, scale_at

    vn = model.get_env()
    obs_rms = (vn.obs_rms.mean.copy(), vn.obs_rms.var.copy()) if cfg.normalize_obs else None
    seeds = [cfg.eval_seed + i for i in range(cfg.eval_episodes)]

    def factory(env):
        return LearnedPolicy.for_env(env, model=model, obs_rms=obs_rms, clip_obs=vn.clip_obs)

    factory = observe_factory(factory, cfg.observe)
    if cfg.policy == "residual":
        # the scale training is at (residual_anneal), cfg.residual_scale at the end
        factory = residual_factory(factory, scale_at(cfg, model.num_timesteps))
    ms = []
    for scen in eval_scenarios(cfg, scenario):
        rec = rollout(scen, factory, seeds, shield=cfg.shield)
        ms += [episode_metrics(rec, b) for b in range(len(seeds))]
    keys = EVAL_METRICS
    mean = {k: float(np.mean([m[k] for m in ms])) for k in keys}
    mean["num_timesteps"] = int(model.num_timesteps)
    if logger is not None:
        for k in keys:
            logger.record(f"eval/{k}", mean[k])
    path = out / "eval.csv"
    header = "num_timesteps," + ",".join(keys) + "\n"
    line = f"{mean['num_timesteps']}," + ",".join(f"{mean[k]:.6g}" for k in keys) + "\n"
    old = path.read_text() if path.is_file() else header
    write_text(path, old + line)
    return mean


# ----------------------------------------------------------------------------- the loop


def new_model(cfg: TrainConfig, env, out: Path):
    """The learner of ``cfg`` (``cfg.algorithm``'s registry entry,
    ``visform.train.algorithms``) on ``env``: a fresh run's, and the one a checkpoint's state
    is copied into (``load_checkpoint``), so both are built alike."""
    return algorithm(cfg.algorithm).learner(cfg, env, out)


def load_checkpoint(folder: Path, cfg: TrainConfig, trust: bool = False,
                    identity: dict | None = None):  # fmt: skip
    """The learner of the checkpoint in ``folder`` of a run of ``cfg``, everything restored
    (``visform.train.checkpoints.restore_checkpoint``; ``trust`` and ``identity`` as there)."""
    return restore_checkpoint(folder, _builder(cfg, folder.parent), algorithm(cfg.algorithm),
                              trust, identity)[0]  # fmt: skip


def _builder(cfg: TrainConfig, out: Path):
    """What a checkpoint's state is copied into: the env and learner a fresh run builds."""

    def build():
        vn = make_vec_env(cfg, cfg.scenario_config())
        return vn, new_model(cfg, vn, out)

    return build


#: ``config.json``'s key naming the run (kept across resumes, signed into every checkpoint).
RUN_ID = "run_id"


def config_digest(resolved: dict) -> str:
    """SHA-256 of a run's resolved configuration as stored, without what a resume may change
    (``train.timesteps``) and without the run's id: signed into its checkpoints."""
    data = as_stored(resolved)
    data.pop(RUN_ID, None)
    data.get("train", {}).pop("timesteps", None)
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


#: What a resume may change besides ``timesteps`` when asked (``train(..., mutable=True)``: a
#: PBT exploit continuing another trial's checkpoint, ``visform.train.sweep.tune``), per
#: algorithm: hyper-parameters the learner built from the new configuration applies to the
#: restored state at its next update (SB3 sets each optimiser's rate from the schedule before
#: every update, PPO's clip_range is a schedule, the rest are read as attributes), none of
#: which shapes what a checkpoint holds.
MUTABLE = {
    "ppo": ("learning_rate", "clip_range", "ent_coef", "vf_coef", "max_grad_norm", "n_epochs"),
    "sac": ("learning_rate", "tau", "gradient_steps"),
}


def _holds_a_run(out: Path) -> bool:
    """More than a ``config.json`` (a run killed before its first checkpoint holds nothing
    else worth keeping, and may be started again)."""
    return any((out / n).exists() for n in (CHECKPOINT, PREVIOUS, "model.zip", "summary.json"))


def _train(cfg: TrainConfig, out: Path, resume: bool, progress_bar: bool, trust: bool,
           mutable: bool = False, on_checkpoint: Callable[[int], None] | None = None):  # fmt: skip
    """``train`` with the folder's lock held."""
    import torch

    out = Path(out)
    scenario = cfg.scenario_config()
    resolved = {"train": cfg.to_dict(), "scenario": scenario.to_dict()}
    torch.set_num_threads(cfg.torch_threads)
    resumed_at = None
    if resume:
        saved = out / "config.json"
        if not saved.is_file():
            raise ValueError(f"--resume {str(out)!r}: no config.json, not a visform training run")
        old = read_run_config(saved)
        mine = as_stored(resolved)  # as config.json holds it
        free = MUTABLE.get(cfg.algorithm, ()) if mutable else ()
        diff = _config_diff(old, mine, ignore={"train.timesteps", RUN_ID,
                                               *(f"train.{m}" for m in free)})  # fmt: skip
        if diff:
            raise ValueError(
                f"--resume {str(out)!r}: that run used a different configuration: "
                + "; ".join(diff)
                + (f" (a PBT restore may change only {', '.join(free)})" if mutable else "")
            )
        resolved[RUN_ID] = old.get(RUN_ID)
        identity = {RUN_ID: resolved[RUN_ID], "config_digest": config_digest(resolved)}
        # the checkpoint was signed under the values it was trained with
        was = {**resolved, "train": {**resolved["train"],
                                     **{m: old["train"][m] for m in free if m in old["train"]}}}
        signed = {RUN_ID: resolved[RUN_ID], "config_digest": config_digest(was)}
        folder, manifest = latest_checkpoint(out, trust, signed)
        model, verified = restore_checkpoint(folder, _builder(cfg, out), algorithm(cfg.algorithm),
                                             trust, signed)  # fmt: skip
        resumed_at = int(model.num_timesteps)
        done = _finished_summary(out, resumed_at, cfg.timesteps)
        if done is not None:  # a finished run: nothing to add, nothing to rewrite
            return model, done
        # the evaluations before the checkpoint, as they stood when it was written (the bytes
        # verified with it)
        evals = verified.get("eval.csv")
        if evals is not None:
            write_text(out / "eval.csv", evals.decode("utf-8"))
        else:
            (out / "eval.csv").unlink(missing_ok=True)
    else:
        if (out / "config.json").exists() and _holds_a_run(out):
            raise ValueError(
                f"{str(out)!r} already holds a training run; use --resume or another --out"
            )
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval.csv").unlink(missing_ok=True)  # a run killed before its first checkpoint
        resolved[RUN_ID] = uuid.uuid4().hex
        identity = {RUN_ID: resolved[RUN_ID], "config_digest": config_digest(resolved)}
        model = new_model(cfg, make_vec_env(cfg, scenario), out)
    write_json(out / "config.json", resolved)
    start = int(model.num_timesteps)
    remaining = cfg.timesteps - start
    # training wall time across sessions: what the checkpoint had, plus this session's
    before = float(getattr(model, WALL, 0.0))
    t0 = time.perf_counter()

    def clock() -> float:
        return before + time.perf_counter() - t0

    callbacks = _callbacks(cfg, out, scenario, start, clock, resumed=resume, identity=identity,
                           on_checkpoint=on_checkpoint)  # fmt: skip
    if progress_bar:
        from visform.train.progress import TqdmCallback

        callbacks.append(TqdmCallback(cfg.timesteps, start, desc=f"train {cfg.scenario}"))
    if cfg.residual_anneal:  # the residual's scale schedule (visform.train.residual)
        from visform.train.residual import scale_schedule_callback

        callbacks.append(scale_schedule_callback(cfg))
    interrupted = False
    try:
        if remaining > 0:
            model.learn(
                total_timesteps=remaining,
                callback=callbacks,
                reset_num_timesteps=not resume,
                tb_log_name=cfg.algorithm,
            )
    except KeyboardInterrupt:
        interrupted = True
    wall = clock()
    if interrupted:
        try:
            with warnings.catch_warnings():  # which one is said below
                warnings.simplefilter("ignore", CheckpointWarning)
                _, manifest = latest_checkpoint(out, trust=True)
        except ValueError:
            raise KeyboardInterrupt(
                f"interrupted at step {model.num_timesteps}; no checkpoint was written "
                "(checkpoint_every=0, or before the first), so there is nothing to resume from"
            ) from None
        raise KeyboardInterrupt(
            f"interrupted at step {model.num_timesteps}; the last checkpoint (step "
            f"{manifest['num_timesteps']}) is in {out / CHECKPOINT}; continue with: visform "
            f"train --resume {out}"
        )
    setattr(model, WALL, wall)
    if int(model.num_timesteps) != resumed_at:  # else it is the checkpoint just loaded
        save_checkpoint(model, out / CHECKPOINT, algorithm(cfg.algorithm), identity)
    vn = save_policy(model, out)
    write_manifest(out, [*POLICY_FILES, "config.json"], **identity,
                   num_timesteps=int(model.num_timesteps))  # fmt: skip
    final = evaluate_during_training(model, cfg, scenario, out)
    venv = vn.venv
    summary = {
        "num_timesteps": int(model.num_timesteps),
        "wall_time_s": wall,
        "steps_per_second": model.num_timesteps / max(wall, 1e-9),
        "train_violations": int(venv.violations),
        "train_violation_rate": venv.violations / max(1, venv.steps),
        # of them, within the shield's contract (its promise broke) and outside it (a
        # condition of the contract failed: relaxed, lost, an assumption), and the first few
        "train_contract_violations": int(venv.contract_violations),
        # of them, on a camera without pixel noise (the promise a certainty, not a probability)
        "train_exact_contract_violations": int(venv.exact_contract_violations),
        "train_out_of_contract_violations": int(venv.violations - venv.contract_violations),
        "train_violation_steps": venv.violation_log,
        # the safe-RL cost per follower-step (leaders out of view, info["cost"])
        "train_cost_rate": venv.cost / max(1, venv.steps),
        "cost_multiplier": float(venv.lam),  # venv: visform.train.lagrangian.CostShapedVecEnv
        "final_eval": final,
    }
    write_json(out / "summary.json", summary)
    from visform.train.curves import plot_training_curve

    label = algorithm(cfg.algorithm).label
    plot_training_curve(out, out / "training_curve.png", title=f"{label} on {cfg.scenario}")
    return model, summary


def _finished_summary(out: Path, step: int, timesteps: int) -> dict | None:
    """The summary of a run that finished at ``step`` (its last checkpoint) and whose files
    are all there, else None (it still has to train, or to finish writing)."""
    path = out / "summary.json"
    if step < timesteps or not path.is_file() or not (out / "training_curve.png").is_file():
        return None
    try:
        summary = json.loads(path.read_text())
        read_manifest(out, POLICY_FILES, trust=True)
    except (ValueError, UnicodeDecodeError):  # damaged: write them again
        return None
    if not isinstance(summary, dict) or summary.get("num_timesteps") != step:
        return None
    return summary


def train_run(
    cfg: TrainConfig, out: str | Path, resume: bool = False, progress_bar: bool = True,
    trust: bool = False,
) -> dict:  # fmt: skip
    """``train`` for the command line: returns the summary only."""
    return train(cfg, out, resume=resume, progress_bar=progress_bar, trust=trust)[1]


def train(
    cfg: TrainConfig, out: str | Path, resume: bool = False, progress_bar: bool = True,
    trust: bool = False, mutable: bool = False,
    on_checkpoint: Callable[[int], None] | None = None,
):  # fmt: skip
    """Train (or continue) into ``out``; returns ``(model, summary)``. Ctrl-C keeps the last
    checkpoint and says how to continue. Resuming a finished run changes nothing. ``trust``
    resumes a run whose checkpoint was signed elsewhere (a copied folder). ``mutable``: the
    resume may change the hyper-parameters ``MUTABLE`` names for ``cfg.algorithm`` (a PBT
    exploit), any other difference is refused, naming the field. ``on_checkpoint(step)`` is
    called in the trainer's thread after each periodic checkpoint (and that step's evaluation,
    when one is due), before training goes on: ``out/checkpoint`` is that step's until it
    returns (a Ray Tune trial copies it there). One run at a time
    per folder: ``out/.lock`` is held throughout (a second ``visform train`` into it is
    refused at once, naming the holder's pid)."""
    require("train", "training")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r} is a file, expected a folder")
    if resume and not (out / "config.json").is_file():
        raise ValueError(f"--resume {str(out)!r}: no config.json, not a visform training run")
    with folder_lock(out, "training run"):
        return _train(cfg, out, resume, progress_bar, trust, mutable, on_checkpoint)


def _config_diff(old: dict, new: dict, ignore: set[str], prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(old) | set(new)):
        path = f"{prefix}{key}"
        if path in ignore:
            continue
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _config_diff(a, b, ignore, f"{path}.")
        elif a != b:
            out.append(f"{path}: was {a!r}, now {b!r}")
    return out


__all__ = ["TrainConfig", "train", "train_config_from", "train_run"]
