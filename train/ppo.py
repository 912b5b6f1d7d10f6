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

Checkpoints (every ``checkpoint_every`` steps, at rollout boundaries) hold the model with its
optimiser, the normalisation statistics, the env state, every random generator and
``eval.csv`` as it stood, so ``--resume`` continues exactly where the checkpoint left off. Each
is a folder whose signed manifest (``visform_env.io.write_manifest``: SHA-256 of every file,
the step, the training wall time so far) is written last; the one before it is kept as
``checkpoint.prev`` until the new one is complete. Resume verifies the manifest before it
unpickles anything and falls back to the previous checkpoint if the last one does not match
(a kill between two files, a truncated or replaced file), so a kill at any moment loses at
most the steps since the last complete checkpoint, and ``eval.csv`` (evaluations on a
schedule of absolute steps) and ``summary.json`` come out as in an uninterrupted run. A run
killed before its first checkpoint has nothing to resume; the same command without
``--resume`` starts it again.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pickle
import random
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from visform_env.config import ScenarioConfig, load_scenario
from visform_env.distribution import ScenarioDistribution, is_distribution, load_distribution
from visform_env.io import (
    ManifestError,
    as_stored,
    atomic_write,
    read_manifest,
    write_json,
    write_manifest,
    write_text,
)

CHECKPOINT = "checkpoint"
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
#: Largest seed: numpy's legacy global seeding (which stable-baselines3 calls) takes 32 bits.
MAX_SEED = 2**32 - 1
#: Largest rollout (copies x n_steps): SB3's buffer holds this many steps of each follower,
#: 18 float32 a step (10 observation, 2 action, 6 bookkeeping): 75 MB per follower.
MAX_ROLLOUT = 2**20
_BIG = 10**12


def _real(x: object) -> bool:
    """A finite real number (``True``/``False`` are not numbers here)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


#: Each field of ``TrainConfig``: (type, low, high, what the error says is expected). For
#: floats a range written "(low, high]" in the expectation excludes ``low``; for strings
#: ``low`` lists the allowed values (empty: any non-empty text). The ranges are those where
#: PPO is meaningful and memory stays bounded, not tuning advice.
_TRAIN_FIELDS: dict[str, tuple[type, Any, Any, str]] = {
    "scenario": (str, (), None, "a bundled scenario name or a .toml path"),
    "groups": (int, 1, 64, "an integer in [1, 64]"),
    "shield": (bool, None, None, "true or false"),
    "shield_penalty": (float, 0.0, 1e3, "a number in [0, 1000]"),
    "learn_from": (str, ("applied", "proposed"), None, "'applied' or 'proposed'"),
    "timesteps": (int, 1, _BIG, "an integer >= 1 (at most 10^12)"),
    "seed": (int, 0, MAX_SEED, f"an integer in [0, {MAX_SEED}]"),
    "copies": (int, 1, 4096, "an integer >= 1 (at most 4096)"),
    "n_steps": (int, 1, MAX_ROLLOUT, f"an integer >= 1 (at most {MAX_ROLLOUT})"),
    "batch_size": (int, 2, MAX_ROLLOUT, f"an integer >= 2 (at most {MAX_ROLLOUT})"),
    "n_epochs": (int, 1, 1000, "an integer >= 1 (at most 1000)"),
    "learning_rate": (float, 0.0, 1.0, "a finite number in (0, 1]"),
    "lr_schedule": (
        str,
        ("constant", "linear"),
        None,
        "'constant' or 'linear' (to zero at the end of training)",
    ),
    "gamma": (float, 0.0, 1.0, "a number in (0, 1]"),
    "gae_lambda": (float, 0.0, 1.0, "a number in (0, 1]"),
    "clip_range": (float, 0.0, 10.0, "a finite number in (0, 10]"),
    "ent_coef": (float, 0.0, 10.0, "a finite number in [0, 10]"),
    "vf_coef": (float, 0.0, 10.0, "a finite number in [0, 10]"),
    "max_grad_norm": (float, 0.0, 1e6, "a finite number in (0, 1e6]"),
    "log_std_init": (float, -20.0, 2.0, "a finite number in [-20, 2] (log of a std)"),
    "normalize_obs": (bool, None, None, "true or false"),
    "normalize_reward": (bool, None, None, "true or false"),
    "eval_every": (int, 0, _BIG, "an integer >= 0 (0: never)"),
    "eval_episodes": (int, 1, 10_000, "an integer >= 1 (at most 10000)"),
    "eval_seed": (int, 0, MAX_SEED, f"an integer in [0, {MAX_SEED}]"),
    "checkpoint_every": (int, 0, _BIG, "an integer >= 0 (0: never)"),
    "torch_threads": (int, 1, 1024, "an integer >= 1 (at most 1024)"),
    "policy": (str, ("mlp", "residual"), None, "'mlp' or 'residual' (nominal + policy output)"),
    "method": (str, ("ppo", "penalty", "lagrangian"), None, "'ppo', 'penalty' or 'lagrangian'"),
    "cost_penalty": (float, 0.0, 1e3, "a number in [0, 1000]"),
    "cost_limit": (float, 0.0, 1e6, "a number in [0, 10^6] (episode cost per follower)"),
    "lagrangian_lr": (float, 0.0, 1e3, "a number in [0, 1000]"),
    "lagrangian_init": (float, 0.0, 1e3, "a number in [0, 1000]"),
}
#: The checkpoint before the last, kept until a new one is complete.
PREVIOUS = "checkpoint.prev"
#: What a checkpoint folder holds besides its manifest (and ``eval.csv`` once there is one).
CHECKPOINT_FILES = ("model.zip", "vecnormalize.pkl", "env.pkl", "returns.npy", "rng.pkl")
#: What a trained policy is; the run folder's manifest covers these and ``config.json``.
POLICY_FILES = ("model.zip", "vecnormalize.pkl")
#: Attribute on the model carrying the training wall time so far (s) into a checkpoint.
_WALL = "_visform_wall_s"


class CheckpointWarning(UserWarning):
    """The last checkpoint was refused and an earlier one is used."""


def _hp(default: Any, doc: str) -> Any:
    """A ``TrainConfig`` field with its one-line documentation (``hp_docs``)."""
    return dataclasses.field(default=default, metadata={"doc": doc})


@dataclass(frozen=True)
class TrainConfig:
    """Every hyper-parameter, with its default, in one place (CLI flags map onto these); each
    field's meaning is its ``doc`` (``hp_docs()``)."""

    scenario: str = _hp(
        "paper_single",
        "scenario to train on: a bundled name or a .toml path (one with a [distribution] table: "
        "a scenario distribution, train.mixture)",
    )
    groups: int = _hp(8, "with a distribution: formation sizes side by side, copies each")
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
    policy: str = _hp("mlp", "'mlp' (the policy acts) or 'residual' (nominal eq. 14 + policy)")
    method: str = _hp(
        "ppo", "'ppo', 'penalty' (r - cost_penalty c) or 'lagrangian' (r - lambda c, learned)"
    )
    cost_penalty: float = _hp(1.0, "method=penalty: the fixed weight on the cost")
    cost_limit: float = _hp(0.0, "method=lagrangian: the episode cost per follower allowed")
    lagrangian_lr: float = _hp(0.05, "method=lagrangian: the multiplier's dual-ascent step")
    lagrangian_init: float = _hp(0.0, "method=lagrangian: the multiplier's initial value")

    def __post_init__(self) -> None:
        def bad(name, expected):
            raise ValueError(f"train.{name}: expected {expected}, got {getattr(self, name)!r}")

        for name, (kind, lo, hi, what) in _TRAIN_FIELDS.items():
            v = getattr(self, name)
            if kind is bool:
                ok = isinstance(v, bool)
            elif kind is int:
                ok = isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi
            elif kind is float:
                ok = _real(v) and lo <= v <= hi and not (f"({lo:g}," in what and v == lo)
            else:  # str choices (lo: the allowed values) or free text
                ok = isinstance(v, str) and (v in lo if lo else bool(v.strip()))
            if not ok:
                bad(name, what)
        if not isinstance(self.sets, tuple) or not all(isinstance(x, str) for x in self.sets):
            bad("sets", "a list of 'section.field=value' strings")
        if (
            not isinstance(self.net_arch, tuple)
            or not 1 <= len(self.net_arch) <= 16
            or any(
                isinstance(w, bool) or not isinstance(w, int) or not 1 <= w <= 4096
                for w in self.net_arch
            )
        ):
            bad("net_arch", "a list of 1 to 16 layer widths, each an integer in [1, 4096]")
        if self.copies * self.n_steps > MAX_ROLLOUT:
            raise ValueError(
                f"train.copies x train.n_steps: expected at most {MAX_ROLLOUT:,} (the rollout "
                f"buffer holds that many steps of every follower), got {self.copies} x "
                f"{self.n_steps} = {self.copies * self.n_steps:,}"
            )
        if self.policy == "residual" and self.learn_from == "applied" and self.shield:
            raise ValueError(
                "train.learn_from='applied' with train.policy='residual': the buffer would hold "
                "the applied action, not the policy's correction; use learn_from='proposed'"
            )
        if self.eval_seed + self.eval_episodes - 1 > MAX_SEED:
            bad("eval_seed", f"an integer with eval_seed + eval_episodes - 1 <= {MAX_SEED}")

    def scenario_config(self) -> ScenarioConfig | ScenarioDistribution:
        """The scenario trained on, or the distribution (``sets`` applied to its base)."""
        if is_distribution(self.scenario):
            dist = load_distribution(self.scenario)
            return dataclasses.replace(dist, sets=dist.sets + tuple(self.sets))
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

    from train.lagrangian import CostShapedVecEnv
    from train.residual import ResidualVecEnv
    from train.vecenv import FormationVecEnv

    opts = {"shield": cfg.shield, "shield_penalty": cfg.shield_penalty if cfg.shield else 0.0}
    if isinstance(scenario, ScenarioDistribution):
        from train.mixture import MixtureVecEnv

        venv = MixtureVecEnv(scenario, cfg.groups, cfg.copies, residual=cfg.policy == "residual",
                             seed=cfg.seed, **opts)  # fmt: skip
    else:
        venv = FormationVecEnv(scenario, cfg.copies, seed=cfg.seed, **opts)
        if cfg.policy == "residual":
            venv = ResidualVecEnv(venv)
    lam = {"penalty": cfg.cost_penalty, "lagrangian": cfg.lagrangian_init}.get(cfg.method, 0.0)
    venv = CostShapedVecEnv(venv, lam)  # lam 0 (method=ppo): the reward unchanged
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
    resumed: bool = False,
):  # fmt: skip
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

        def _on_training_start(self) -> None:
            rollout = self.model.n_steps * self.model.n_envs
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
            if cfg.checkpoint_every and n >= self.next_ckpt:
                if clock is not None:
                    setattr(self.model, _WALL, clock())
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
            self.logger.record("safety/train_cost_rate", venv.cost / max(1, venv.steps))

        def _on_step(self) -> bool:
            return True

    from train.lagrangian import LagrangianCallback

    cost = LagrangianCallback(cfg.cost_limit, cfg.lagrangian_lr, cfg.method == "lagrangian")
    return [AppliedAction(), Periodic(), Safety(), cost]


# ----------------------------------------------------------------------------- checkpoints


def save_policy(model, folder: Path):
    """What a trained policy is: ``model.zip`` and its ``vecnormalize.pkl``, each atomic;
    returns the VecNormalize."""
    vn = model.get_env()
    atomic_write(folder / "model.zip", lambda fh: model.save(fh, exclude=[_WALL]), mode="wb")
    atomic_write(folder / "vecnormalize.pkl", lambda fh: pickle.dump(vn, fh), "wb")
    return vn


def save_checkpoint(model, folder: Path) -> None:
    """Model (with optimiser), VecNormalize, env state, RNG states and the run's ``eval.csv``
    (``folder.parent``) into a fresh ``folder``, the signed manifest last, so a checkpoint is
    complete exactly when its manifest matches. A complete checkpoint already in ``folder`` is
    kept as ``checkpoint.prev`` until then."""
    import torch

    prev = folder.with_name(PREVIOUS)
    if folder.is_dir():
        try:  # complete is enough here (a resumed copy is signed elsewhere)
            read_manifest(folder, CHECKPOINT_FILES, trust=True)
        except ManifestError:  # an incomplete write: the previous checkpoint is the good one
            shutil.rmtree(folder)
        else:
            shutil.rmtree(prev, ignore_errors=True)
            folder.rename(prev)
    folder.mkdir(parents=True)
    vn = save_policy(model, folder)
    atomic_write(folder / "env.pkl", lambda fh: pickle.dump(vn.venv, fh), "wb")
    atomic_write(folder / "returns.npy", lambda fh: np.save(fh, vn.returns), "wb")
    rng = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    atomic_write(folder / "rng.pkl", lambda fh: pickle.dump(rng, fh), "wb")
    names = list(CHECKPOINT_FILES)
    evals = folder.parent / "eval.csv"
    if evals.is_file():  # the evaluations before this step (those at it come after)
        text = evals.read_bytes()
        atomic_write(folder / "eval.csv", lambda fh: fh.write(text), "wb")
        names.append("eval.csv")
    write_manifest(
        folder, names, num_timesteps=int(model.num_timesteps),
        wall_time_s=float(getattr(model, _WALL, 0.0)), time=time.time(),
    )  # fmt: skip


def latest_checkpoint(out: Path, trust: bool = False) -> tuple[Path, dict]:
    """``(folder, manifest)`` of the newest checkpoint of run ``out`` that matches its
    manifest (``checkpoint``, else ``checkpoint.prev`` with a ``CheckpointWarning`` saying why
    the last one was refused); ``ValueError`` naming each refused file if there is none.
    ``trust`` accepts a manifest signed elsewhere (the files must still match it)."""
    reasons = []
    for name in (CHECKPOINT, PREVIOUS):
        folder = out / name
        if name == PREVIOUS and not folder.is_dir():
            continue
        try:
            manifest = read_manifest(folder, CHECKPOINT_FILES, trust=trust)
        except ManifestError as e:
            reasons.append(str(e))
            continue
        if reasons:
            warnings.warn(
                f"the last checkpoint is refused ({reasons[0]}); resuming from the previous "
                f"one, {str(folder)!r} (step {manifest['num_timesteps']})",
                CheckpointWarning,
                stacklevel=2,
            )
        return folder, manifest
    hint = ""
    if any("not written by visform on this account" in r for r in reasons):
        hint = "; if you trust where this run came from, resume with --trust-model"
    if not (out / CHECKPOINT).exists() and not (out / PREVIOUS).exists():
        hint = (
            "; the run stopped before its first checkpoint, so there is nothing to resume: "
            "run the same command without --resume to start it again"
        )
    raise ValueError(f"--resume {str(out)!r}: no complete checkpoint: " + "; ".join(reasons) + hint)


def load_checkpoint(folder: Path, trust: bool = False):
    """The model of the checkpoint in ``folder``, with its env, statistics and the global
    RNG states restored; the manifest is verified (and, unless ``trust``, its signature)
    before anything is unpickled."""
    import torch
    from stable_baselines3 import PPO

    manifest = read_manifest(folder, CHECKPOINT_FILES, trust=trust)

    def unpickle(name):
        with (folder / name).open("rb") as fh:
            return pickle.load(fh)

    def damaged(name, e):
        return ValueError(f"checkpoint file {str(folder / name)!r} cannot be read: "
                          f"{type(e).__name__}: {e}")  # fmt: skip

    name = "env.pkl"
    try:
        venv = unpickle(name)
        name = "vecnormalize.pkl"
        vn = unpickle(name)
        vn.set_venv(venv)
        # VecNormalize does not pickle its running returns, and set_venv zeroes them
        name = "returns.npy"
        vn.returns = np.load(folder / name)
        # keep the episodes in flight: the checkpoint holds the env state and the last
        # observation
        name = "model.zip"
        model = PPO.load(folder / name, env=vn, device="cpu", force_reset=False)
        name = "rng.pkl"
        rng = unpickle(name)
        torch.set_rng_state(rng["torch"])
        np.random.set_state(rng["numpy"])
        random.setstate(rng["python"])
    except Exception as e:  # matches its manifest, yet unreadable: another library version
        raise damaged(name, e) from e
    setattr(model, _WALL, float(manifest.get("wall_time_s", 0.0)))
    return model


# ----------------------------------------------------------------------------- evaluation


def evaluate_during_training(
    model, cfg: TrainConfig, scenario: ScenarioConfig, out: Path, logger=None
) -> dict[str, float]:
    """Held-out seeds, the metrics of ``visform run``, averaged; appended to ``eval.csv``. A
    distribution is evaluated on one scenario per group size, drawn with ``eval_seed``."""
    from baselines.rollout import episode_metrics, rollout
    from train.policy import LearnedPolicy

    vn = model.get_env()
    obs_rms = (vn.obs_rms.mean.copy(), vn.obs_rms.var.copy()) if cfg.normalize_obs else None
    seeds = [cfg.eval_seed + i for i in range(cfg.eval_episodes)]
    def factory(env):
        return LearnedPolicy.for_env(env, model=model, obs_rms=obs_rms, clip_obs=vn.clip_obs)

    if cfg.policy == "residual":
        from train.residual import residual_factory

        factory = residual_factory(factory)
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


def eval_scenarios(cfg: TrainConfig, scenario) -> list[ScenarioConfig]:
    """What the evaluations during training run on: the scenario, or for a distribution one
    scenario per group size (``train.mixture.group_sizes``) drawn with ``eval_seed``."""
    if not isinstance(scenario, ScenarioDistribution):
        return [scenario]
    from train.mixture import group_sizes

    rng = np.random.default_rng(cfg.eval_seed)
    return [scenario.sample(rng, n) for n in group_sizes(scenario, cfg.groups)]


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
        data = read_run_config(saved)["train"]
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


def read_run_config(path: Path) -> dict:
    """A run's ``config.json``; a damaged one is a ``ValueError`` naming it."""
    try:
        data = json.loads(Path(path).read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{str(path)!r} is damaged (not valid JSON: {e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("train"), dict):
        raise ValueError(f"{str(path)!r} is not a visform training config (no 'train' table)")
    return data


def _holds_a_run(out: Path) -> bool:
    """More than a ``config.json`` (a run killed before its first checkpoint holds nothing
    else worth keeping, and may be started again)."""
    return any((out / n).exists() for n in (CHECKPOINT, PREVIOUS, "model.zip", "summary.json"))


def train(
    cfg: TrainConfig, out: str | Path, resume: bool = False, progress_bar: bool = True,
    trust: bool = False,
):  # fmt: skip
    """Train (or continue) into ``out``; returns ``(model, summary)``. Ctrl-C keeps the last
    checkpoint and says how to continue. Resuming a finished run changes nothing. ``trust``
    resumes a run whose checkpoint was signed elsewhere (a copied folder)."""
    import torch
    from stable_baselines3 import PPO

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
        diff = _config_diff(old, mine, ignore={"train.timesteps"})
        if diff:
            raise ValueError(
                f"--resume {str(out)!r}: that run used a different configuration: "
                + "; ".join(diff)
            )
        folder, manifest = latest_checkpoint(out, trust)
        model = load_checkpoint(folder) if not trust else load_checkpoint(folder, trust=True)
        resumed_at = int(model.num_timesteps)
        done = _finished_summary(out, resumed_at, cfg.timesteps)
        if done is not None:  # a finished run: nothing to add, nothing to rewrite
            return model, done
        # the evaluations before the checkpoint, as they stood when it was written
        evals = folder / "eval.csv"
        if evals.is_file():
            write_text(out / "eval.csv", evals.read_text())
        else:
            (out / "eval.csv").unlink(missing_ok=True)
    else:
        if (out / "config.json").exists() and _holds_a_run(out):
            raise ValueError(
                f"{str(out)!r} already holds a training run; use --resume or another --out"
            )
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval.csv").unlink(missing_ok=True)  # a run killed before its first checkpoint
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
    # training wall time across sessions: what the checkpoint had, plus this session's
    before = float(getattr(model, _WALL, 0.0))
    t0 = time.perf_counter()

    def clock() -> float:
        return before + time.perf_counter() - t0

    callbacks = _callbacks(cfg, out, scenario, start, clock, resumed=resume)
    if progress_bar:
        from train.progress import TqdmCallback

        callbacks.append(TqdmCallback(cfg.timesteps, start, desc=f"train {cfg.scenario}"))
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
    setattr(model, _WALL, wall)
    if int(model.num_timesteps) != resumed_at:  # else it is the checkpoint just loaded
        save_checkpoint(model, out / CHECKPOINT)
    from train.lagrangian import find_cost_env

    vn = save_policy(model, out)
    write_manifest(out, [*POLICY_FILES, "config.json"], num_timesteps=int(model.num_timesteps))
    final = evaluate_during_training(model, cfg, scenario, out)
    venv = vn.venv
    summary = {
        "num_timesteps": int(model.num_timesteps),
        "wall_time_s": wall,
        "steps_per_second": model.num_timesteps / max(wall, 1e-9),
        "train_violations": int(venv.violations),
        "train_violation_rate": venv.violations / max(1, venv.steps),
        # the safe-RL cost per follower-step (leaders out of view, info["cost"])
        "train_cost_rate": venv.cost / max(1, venv.steps),
        "cost_multiplier": float(find_cost_env(vn).lam),
        "final_eval": final,
    }
    write_json(out / "summary.json", summary)
    from train.curves import plot_training_curve

    plot_training_curve(out, out / "training_curve.png", title=f"PPO on {cfg.scenario}")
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
