"""PPO (stable-baselines3) for the followers, optionally with the safety shield in the loop.

Read top to bottom: the hyper-parameters (``TrainConfig``), the environment (every follower of
every copy a slot of one ``VecEnv``, one shared policy), the model, the callbacks
(checkpoints, evaluation, applied actions) and the loop.

The shield in the loop. With ``shield=True`` every proposed action passes the CBF-QP before
the env applies it, so exploration itself never leaves the safe set. The learner sees the
action actually applied: it is in its next observation (the follower's odometry, the last two
entries) and it is what the reward and the next state follow from; the shield is part of the
dynamics the policy learns (``learn_from="proposed"``, the default). The alternative,
``learn_from="applied"``, writes the shield's output into the rollout buffer in place of the
proposed action (with its log-probability recomputed); measured on paper_single (300k steps,
seed 0) it collapsed: final formation error 0.69 m with the shield correcting 78% of the
steps, against 0.007 m and 9% for "proposed", so it is an option, not the default.
``shield_penalty`` subtracts ``w * ||a_safe - a_proposed||`` from the reward, which teaches the
policy to propose actions the shield need not correct (default 0.1; 0 turns it off).

Checkpoints (every ``checkpoint_every`` steps, at rollout boundaries, written atomically) hold
the model with its optimiser, the normalisation statistics, the env state and every random
generator, so ``--resume`` continues exactly where the checkpoint left off.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pickle
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from visform_env.config import ScenarioConfig, load_scenario
from visform_env.io import as_stored, atomic_write, write_json, write_text

CHECKPOINT = "checkpoint"


def _hp(default: Any, doc: str) -> Any:
    """A ``TrainConfig`` field with its one-line documentation (``hp_docs``)."""
    return dataclasses.field(default=default, metadata={"doc": doc})


@dataclass(frozen=True)
class TrainConfig:
    """Every hyper-parameter, with its default, in one place (CLI flags map onto these); each
    field's meaning is its ``doc`` (``hp_docs()``)."""

    scenario: str = _hp("paper_single", "scenario to train on: a bundled name or a .toml path")
    sets: tuple[str, ...] = _hp(
        ("initial.random=true",), "scenario overrides section.field=value applied on top"
    )
    shield: bool = _hp(True, "pass every proposed action through the CBF-QP shield")
    shield_penalty: float = _hp(
        0.1, "reward penalty weight on ||a_safe - a_proposed|| (0: off; only with the shield)"
    )
    learn_from: str = _hp(
        "proposed", "'proposed' (shield part of the dynamics) or 'applied' (buffer holds a_safe)"
    )
    timesteps: int = _hp(500_000, "total environment steps, summed over followers and copies")
    seed: int = _hp(0, "seed of the env copies, the policy and every random generator")
    copies: int = _hp(16, "scenario copies simulated side by side (each follower one slot)")
    n_steps: int = _hp(128, "PPO rollout length per slot before each update")
    batch_size: int = _hp(512, "PPO minibatch size")
    n_epochs: int = _hp(10, "PPO passes over each rollout")
    learning_rate: float = _hp(3e-4, "Adam learning rate (initial value with lr_schedule)")
    lr_schedule: str = _hp("linear", "'constant' or 'linear' (to zero at the end of training)")
    gamma: float = _hp(0.99, "PPO discount factor (SB3's gamma; also the reward normaliser's)")
    gae_lambda: float = _hp(0.95, "GAE lambda of the advantage estimate")
    clip_range: float = _hp(0.2, "PPO clipping of the probability ratio")
    ent_coef: float = _hp(0.0, "entropy bonus weight")
    vf_coef: float = _hp(0.5, "value loss weight")
    max_grad_norm: float = _hp(0.5, "gradient norm clip")
    net_arch: tuple[int, ...] = _hp((64, 64), "hidden layer widths of the policy and value nets")
    log_std_init: float = _hp(-0.5, "initial log standard deviation of the Gaussian policy")
    normalize_obs: bool = _hp(True, "normalise observations with running statistics")
    normalize_reward: bool = _hp(True, "normalise rewards by a running return scale")
    eval_every: int = _hp(50_000, "steps between evaluations (0: never)")
    eval_episodes: int = _hp(10, "episodes per evaluation")
    eval_seed: int = _hp(10_000, "seed of the first evaluation episode (apart from training)")
    checkpoint_every: int = _hp(50_000, "steps between checkpoints (0: never)")
    torch_threads: int = _hp(1, "torch CPU threads")

    def __post_init__(self) -> None:
        def bad(name, expected):
            raise ValueError(f"train.{name}: expected {expected}, got {getattr(self, name)!r}")

        if self.learn_from not in ("applied", "proposed"):
            bad("learn_from", "'applied' or 'proposed'")
        if self.lr_schedule not in ("constant", "linear"):
            bad("lr_schedule", "'constant' or 'linear' (to zero at the end of training)")
        for name in (
            "timesteps",
            "copies",
            "n_steps",
            "batch_size",
            "n_epochs",
            "eval_episodes",
            "torch_threads",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                bad(name, "an integer >= 1")
        for name in ("eval_every", "checkpoint_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                bad(name, "an integer >= 0 (0: never)")
        if not self.shield_penalty >= 0:
            bad("shield_penalty", ">= 0")
        for name in ("gamma", "gae_lambda"):
            if not 0 < getattr(self, name) <= 1:
                bad(name, "a number in (0, 1]")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            bad("learning_rate", "a finite number > 0")
        if not (math.isfinite(self.clip_range) and self.clip_range > 0):
            bad("clip_range", "a finite number > 0")
        if self.batch_size < 2:
            bad("batch_size", "an integer >= 2")
        if not self.net_arch or any(not isinstance(w, int) or w < 1 for w in self.net_arch):
            bad("net_arch", "a non-empty list of layer widths >= 1")

    def scenario_config(self) -> ScenarioConfig:
        return load_scenario(self.scenario, self.sets)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def hp_docs() -> dict[str, str]:
    """Each ``TrainConfig`` field's one-line documentation, in declaration order (for a
    ``--hp`` listing or ``--help``)."""
    return {f.name: f.metadata["doc"] for f in dataclasses.fields(TrainConfig)}


# ----------------------------------------------------------------------------- environment


def make_vec_env(cfg: TrainConfig, scenario: ScenarioConfig):
    from stable_baselines3.common.vec_env import VecNormalize

    from train.vecenv import FormationVecEnv

    venv = FormationVecEnv(
        scenario,
        cfg.copies,
        shield=cfg.shield,
        shield_penalty=cfg.shield_penalty if cfg.shield else 0.0,
        seed=cfg.seed,
    )
    return VecNormalize(
        venv, norm_obs=cfg.normalize_obs, norm_reward=cfg.normalize_reward, gamma=cfg.gamma
    )


# ----------------------------------------------------------------------------- callbacks


def _callbacks(cfg: TrainConfig, out: Path, scenario: ScenarioConfig, start_step: int):
    from stable_baselines3.common.callbacks import BaseCallback

    class AppliedAction(BaseCallback):
        """Put the applied (shielded) action into the rollout buffer, with its log-prob."""

        def _on_step(self) -> bool:
            if cfg.learn_from != "applied" or not cfg.shield:
                return True
            import torch

            loc = self.locals
            applied = np.stack([info["applied_action"] for info in loc["infos"]])
            actions = loc["actions"]
            if actions.shape != applied.shape:  # pragma: no cover - SB3 internals changed
                raise RuntimeError("unexpected SB3 rollout layout; use learn_from='proposed'")
            actions[...] = applied  # the buffer stores this very array after the callback
            with torch.no_grad():
                obs = torch.as_tensor(self.model._last_obs, device=self.model.device)
                _, log_prob, _ = self.model.policy.evaluate_actions(
                    obs, torch.as_tensor(applied, device=self.model.device)
                )
            loc["log_probs"].copy_(log_prob)
            return True

    class Periodic(BaseCallback):
        """Checkpoints and evaluation at rollout boundaries (a consistent state to resume)."""

        def __init__(self):
            super().__init__()
            self.next_ckpt = start_step
            self.next_eval = start_step + cfg.eval_every if cfg.eval_every else None

        def _on_rollout_start(self) -> None:
            n = self.model.num_timesteps
            if cfg.checkpoint_every and n >= self.next_ckpt:
                save_checkpoint(self.model, out / CHECKPOINT)
                while self.next_ckpt <= n:
                    self.next_ckpt += cfg.checkpoint_every
            if self.next_eval is not None and n >= self.next_eval:
                evaluate_during_training(self.model, cfg, scenario, out, self.logger)
                while self.next_eval <= n:
                    self.next_eval += cfg.eval_every

        def _on_step(self) -> bool:
            return True

    class Safety(BaseCallback):
        """Log true-visibility violations seen during training."""

        def _on_rollout_end(self) -> None:
            venv = self.model.get_env().venv
            self.logger.record("safety/train_violations", venv.violations)
            self.logger.record("safety/train_violation_rate", venv.violations / max(1, venv.steps))

        def _on_step(self) -> bool:
            return True

    return [AppliedAction(), Periodic(), Safety()]


# ----------------------------------------------------------------------------- checkpoints


def save_policy(model, folder: Path):
    """What a trained policy is: ``model.zip`` and its ``vecnormalize.pkl``, each atomic;
    returns the VecNormalize."""
    vn = model.get_env()
    atomic_write(folder / "model.zip", lambda fh: model.save(fh), mode="wb")
    atomic_write(folder / "vecnormalize.pkl", lambda fh: pickle.dump(vn, fh), "wb")
    return vn


def save_checkpoint(model, folder: Path) -> None:
    """Model (with optimiser), VecNormalize, env state and RNG states; each file atomic, the
    manifest last, so a checkpoint is complete exactly when its manifest says so."""
    import torch

    folder.mkdir(parents=True, exist_ok=True)
    vn = save_policy(model, folder)
    atomic_write(folder / "env.pkl", lambda fh: pickle.dump(vn.venv, fh), "wb")
    atomic_write(folder / "returns.npy", lambda fh: np.save(fh, vn.returns), "wb")
    rng = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    atomic_write(folder / "rng.pkl", lambda fh: pickle.dump(rng, fh), "wb")
    write_json(
        folder / "manifest.json", {"num_timesteps": int(model.num_timesteps), "time": time.time()}
    )


def load_checkpoint(folder: Path):
    import torch
    from stable_baselines3 import PPO

    manifest = folder / "manifest.json"
    if not manifest.is_file():
        raise ValueError(f"no complete checkpoint in {str(folder)!r} (missing manifest.json)")
    with (folder / "env.pkl").open("rb") as fh:
        venv = pickle.load(fh)
    with (folder / "vecnormalize.pkl").open("rb") as fh:
        vn = pickle.load(fh)
    vn.set_venv(venv)
    # VecNormalize does not pickle its running returns, and set_venv zeroes them
    vn.returns = np.load(folder / "returns.npy")
    # keep the episodes in flight: the checkpoint holds the env state and the last observation
    model = PPO.load(folder / "model.zip", env=vn, device="cpu", force_reset=False)
    with (folder / "rng.pkl").open("rb") as fh:
        rng = pickle.load(fh)
    torch.set_rng_state(rng["torch"])
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    return model


# ----------------------------------------------------------------------------- evaluation


def evaluate_during_training(
    model, cfg: TrainConfig, scenario: ScenarioConfig, out: Path, logger=None
) -> dict[str, float]:
    """Held-out seeds, the metrics of ``visform run``, averaged; appended to ``eval.csv``."""
    from baselines.rollout import episode_metrics, rollout
    from train.policy import LearnedPolicy

    vn = model.get_env()
    obs_rms = (vn.obs_rms.mean.copy(), vn.obs_rms.var.copy()) if cfg.normalize_obs else None
    seeds = [cfg.eval_seed + i for i in range(cfg.eval_episodes)]
    rec = rollout(
        scenario,
        lambda env: LearnedPolicy.for_env(env, model=model, obs_rms=obs_rms, clip_obs=vn.clip_obs),
        seeds,
        shield=cfg.shield,
    )
    ms = [episode_metrics(rec, b) for b in range(len(seeds))]
    keys = (
        "final_formation_error",
        "rms_formation_error",
        "min_barrier",
        "violation_fraction",
        "return",
        "intervention_rate",
    )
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


def train_config_from(
    saved: str | Path | None,
    base: TrainConfig | None = None,
    hp: tuple[str, ...] | list[str] = (),
    sets: list[str] | None = None,
    **fields: Any,
) -> TrainConfig:
    """A ``TrainConfig`` from a run's ``config.json`` (to resume) or from ``base``, then
    ``fields`` (None values ignored), ``sets`` (scenario overrides, appended) and ``hp``
    (``"name=value"`` strings, the value read as TOML)."""
    from visform_env.config import parse_override

    if saved is not None:
        saved = Path(saved)
        if not saved.is_file():
            raise ValueError(f"--resume: {str(saved.parent)!r} has no config.json; not a run")
        data = json.loads(saved.read_text())["train"]
        data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        cfg = TrainConfig(**data)
    else:
        cfg = base or TrainConfig()
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    changes = {k: v for k, v in fields.items() if v is not None}
    if sets:
        changes["sets"] = tuple(cfg.sets) + tuple(sets)
    for item in hp:
        _, name, value = parse_override(f"train.{item}")
        if name not in names:
            raise ValueError(
                f"--hp {item!r}: unknown field; TrainConfig has {', '.join(sorted(names))}"
            )
        changes[name] = tuple(value) if isinstance(value, list) else value
    return dataclasses.replace(cfg, **changes)


def train(cfg: TrainConfig, out: str | Path, resume: bool = False, progress_bar: bool = True):
    """Train (or continue) into ``out``; returns the final model. Ctrl-C keeps the last
    checkpoint and says how to continue."""
    import torch
    from stable_baselines3 import PPO

    out = Path(out)
    scenario = cfg.scenario_config()
    resolved = {"train": cfg.to_dict(), "scenario": scenario.to_dict()}
    torch.set_num_threads(cfg.torch_threads)
    if resume:
        saved = out / "config.json"
        if not saved.is_file():
            raise ValueError(f"--resume {str(out)!r}: no config.json, not a visform training run")
        old = json.loads(saved.read_text())
        mine = as_stored(resolved)  # as config.json holds it
        diff = _config_diff(old, mine, ignore={"train.timesteps"})
        if diff:
            raise ValueError(
                f"--resume {str(out)!r}: that run used a different configuration: "
                + "; ".join(diff)
            )
        model = load_checkpoint(out / CHECKPOINT)
    else:
        if (out / "config.json").exists():
            raise ValueError(
                f"{str(out)!r} already holds a training run; use --resume or another --out"
            )
        out.mkdir(parents=True, exist_ok=True)
        env = make_vec_env(cfg, scenario)
        model = PPO(
            "MlpPolicy",
            env,
            n_steps=cfg.n_steps,
            batch_size=cfg.batch_size,
            n_epochs=cfg.n_epochs,
            learning_rate=_schedule(cfg),
            gamma=cfg.gamma,
            gae_lambda=cfg.gae_lambda,
            clip_range=cfg.clip_range,
            ent_coef=cfg.ent_coef,
            vf_coef=cfg.vf_coef,
            max_grad_norm=cfg.max_grad_norm,
            seed=cfg.seed,
            policy_kwargs={"net_arch": list(cfg.net_arch), "log_std_init": cfg.log_std_init},
            tensorboard_log=str(out / "tb"),
            device="cpu",
            verbose=0,
        )
    write_json(out / "config.json", resolved)
    start = int(model.num_timesteps)
    remaining = cfg.timesteps - start
    callbacks = _callbacks(cfg, out, scenario, start)
    if progress_bar:
        from train.progress import TqdmCallback

        callbacks.append(TqdmCallback(cfg.timesteps, start, desc=f"train {cfg.scenario}"))
    t0 = time.perf_counter()
    interrupted = False
    try:
        if remaining > 0:
            model.learn(
                total_timesteps=remaining,
                callback=callbacks,
                reset_num_timesteps=not resume,
                tb_log_name="ppo",
            )
    except KeyboardInterrupt:
        interrupted = True
    wall = time.perf_counter() - t0
    if interrupted:
        manifest = out / CHECKPOINT / "manifest.json"
        if not manifest.is_file():
            raise KeyboardInterrupt(
                f"interrupted at step {model.num_timesteps}; no checkpoint was written "
                "(checkpoint_every=0), so there is nothing to resume from"
            )
        done = json.loads(manifest.read_text())["num_timesteps"]
        raise KeyboardInterrupt(
            f"interrupted at step {model.num_timesteps}; the last checkpoint (step {done}) is in "
            f"{out / CHECKPOINT}; continue with: visform train --resume {out}"
        )
    save_checkpoint(model, out / CHECKPOINT)
    vn = save_policy(model, out)
    final = evaluate_during_training(model, cfg, scenario, out)
    venv = vn.venv
    summary = {
        "num_timesteps": int(model.num_timesteps),
        "wall_time_s": wall,
        "steps_per_second": (model.num_timesteps - start) / max(wall, 1e-9),
        "train_violations": int(venv.violations),
        "train_violation_rate": venv.violations / max(1, venv.steps),
        "final_eval": final,
    }
    write_json(out / "summary.json", summary)
    from train.curves import plot_training_curve

    plot_training_curve(out, out / "training_curve.png", title=f"PPO on {cfg.scenario}")
    return model, summary


def train_run(
    cfg: TrainConfig, out: str | Path, resume: bool = False, progress_bar: bool = True
) -> dict:
    """``train`` for the command line: returns the summary only."""
    return train(cfg, out, resume=resume, progress_bar=progress_bar)[1]


def _schedule(cfg: TrainConfig):
    """SB3 learning rate: constant, or linear in the remaining progress (1 -> 0)."""
    if cfg.lr_schedule == "constant":
        return cfg.learning_rate
    return _Linear(cfg.learning_rate)


@dataclass(frozen=True)
class _Linear:
    """A picklable linear schedule (SB3 saves the schedule with the model)."""

    initial: float

    def __call__(self, progress_remaining: float) -> float:
        return self.initial * progress_remaining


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
