"""``TrainConfig``: every hyper-parameter of a training run, with its default, its one-line
documentation where it is declared (``hp_docs``, shown by ``--hp`` listings) and its range,
validated in one place; and a ``TrainConfig`` from a saved run or ``--hp`` overrides.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from visform.train.algorithms import ALGORITHMS
from visform_env.config import ScenarioConfig
from visform_env.distribution import ScenarioDistribution, is_distribution, load_distribution
from visform_env.scenario import load_scenario

#: Largest seed: numpy's legacy global seeding (which stable-baselines3 calls) takes 32 bits.
MAX_SEED = 2**32 - 1
#: Largest rollout (copies x n_steps): SB3's buffer holds this many steps of each follower,
#: 18 float32 a step (10 observation, 2 action, 6 bookkeeping): 75 MB per follower (24 and
#: 100 MB with ``observe="velocity"``'s 16).
MAX_ROLLOUT = 2**20
_BIG = 10**12


def _real(x: object) -> bool:
    """A finite real number (``True``/``False`` are not numbers here)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


#: Each field of ``TrainConfig``: (type, low, high, what the error says is expected). For
#: floats a range written "(low, high]" in the expectation excludes ``low``; for strings
#: ``low`` lists the allowed values (empty: any non-empty text). The ranges are those where
#: PPO is meaningful and memory stays bounded, not tuning advice.
TRAIN_FIELDS: dict[str, tuple[type, Any, Any, str]] = {
    "scenario": (str, (), None, "a bundled scenario name or a .toml path"),
    "groups": (int, 1, 64, "an integer in [1, 64]"),
    "shield": (bool, None, None, "true or false"),
    "shield_penalty": (float, 0.0, 1e3, "a number in [0, 1000]"),
    "learn_from": (
        str,
        ("proposed",),
        None,
        "'proposed' (the 'applied' mode, the shield's action written into the rollout buffer, "
        "was removed: it collapsed on paper_single, docs/learned.md)",
    ),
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
    "observe": (str, ("env", "velocity"), None, "'env' or 'velocity' (train.observe)"),
    "method": (str, ("ppo", "penalty", "lagrangian"), None, "'ppo', 'penalty' or 'lagrangian'"),
    "cost_penalty": (float, 0.0, 1e3, "a number in [0, 1000]"),
    "cost_limit": (float, 0.0, 1e6, "a number in [0, 10^6] (episode cost per follower)"),
    "lagrangian_lr": (float, 0.0, 1e3, "a number in [0, 1000]"),
    "lagrangian_init": (float, 0.0, 1e3, "a number in [0, 1000]"),
    "algorithm": (str, tuple(ALGORITHMS), None, " or ".join(repr(a) for a in ALGORITHMS)),
    "buffer_size": (int, 1, 10**8, "an integer in [1, 10^8]"),
    "learning_starts": (int, 0, _BIG, "an integer >= 0"),
    "train_freq": (int, 1, MAX_ROLLOUT, f"an integer >= 1 (at most {MAX_ROLLOUT})"),
    "gradient_steps": (int, 1, 10_000, "an integer in [1, 10000]"),
    "tau": (float, 0.0, 1.0, "a number in (0, 1]"),
    "residual_scale": (float, 0.0, 1.0, "a number in [0, 1] (the correction's authority)"),
    "residual_scale_start": (float, 0.0, 1.0, "a number in [0, 1] (the authority at step 0)"),
    "residual_anneal": (float, 0.0, 1.0, "a number in [0, 1] (the share of training the "
                        "authority ramps over; 0: off)"),  # fmt: skip
    "residual_l2": (float, 0.0, 1e3, "a number in [0, 1000]"),
    "shield_penalty_on": (str, ("action", "learned"), None, "'action' or 'learned'"),
    "late_weight": (float, 0.0, 1e3, "a number in [0, 1000]"),
    "late_window": (float, 0.0, 1e4, "a number of seconds in (0, 10000]"),
}


def _hp(default: Any, doc: str, later: bool = False) -> Any:
    """A ``TrainConfig`` field with its one-line documentation (``hp_docs``); ``later`` marks
    a field added after runs and sweep trial keys were first recorded (``to_dict``)."""
    return dataclasses.field(default=default, metadata={"doc": doc, "later": later})


@dataclass(frozen=True)
class TrainConfig:
    """Every hyper-parameter, with its default, in one place (CLI flags map onto these); each
    field's meaning is its ``doc`` (``hp_docs()``)."""

    scenario: str = _hp(
        "paper_single",
        "scenario to train on: a bundled name or a .toml path (one with a [distribution] table: "
        "a scenario distribution, visform.train.mixture)",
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
    observe: str = _hp(
        "env",
        "'env' (the env's observation) or 'velocity' (plus the follower's own estimate of its "
        "leaders' velocities from successive frames, train.observe)",
        later=True,
    )
    method: str = _hp(
        "ppo", "'ppo', 'penalty' (r - cost_penalty c) or 'lagrangian' (r - lambda c, learned)"
    )
    cost_penalty: float = _hp(1.0, "method=penalty: the fixed weight on the cost")
    cost_limit: float = _hp(0.0, "method=lagrangian: the episode cost per follower allowed")
    lagrangian_lr: float = _hp(0.05, "method=lagrangian: the multiplier's dual-ascent step")
    lagrangian_init: float = _hp(0.0, "method=lagrangian: the multiplier's initial value")
    algorithm: str = _hp(
        "ppo", "the learner (visform.train.algorithms): 'ppo' or 'sac'", later=True
    )
    buffer_size: int = _hp(100_000, "algorithm=sac: replay buffer transitions", later=True)
    learning_starts: int = _hp(1_000, "algorithm=sac: steps before the first update", later=True)
    train_freq: int = _hp(1, "algorithm=sac: steps per slot between updates", later=True)
    gradient_steps: int = _hp(1, "algorithm=sac: gradient steps per update", later=True)
    tau: float = _hp(0.005, "algorithm=sac: target network averaging rate", later=True)
    residual_scale: float = _hp(
        1.0,
        "policy=residual: the correction's authority s in a = clip(a_nom + s a_policy), in [0, 1]",
        later=True,
    )
    residual_l2: float = _hp(
        0.0, "policy=residual: reward penalty weight on ||s a_policy||^2 (toward 0)", later=True
    )
    residual_anneal: float = _hp(
        0.0,
        "policy=residual: the share of timesteps over which s ramps linearly from "
        "residual_scale_start to residual_scale, then held (0: residual_scale throughout)",
        later=True,
    )
    residual_scale_start: float = _hp(
        0.0, "policy=residual, residual_anneal > 0: s at the start of training, in [0, 1]",
        later=True,
    )
    shield_penalty_on: str = _hp(
        "action",
        "'action' (shield_penalty on the whole proposal's correction) or 'learned' (only the "
        "distance the residual's correction added, train.residual)",
        later=True,
    )
    late_weight: float = _hp(
        0.0,
        "extra weight on the formation-error reward in an episode's last late_window seconds "
        "(the windowed late error the evaluation reports; 0: off)",
        later=True,
    )
    late_window: float = _hp(5.0, "s: the late window of late_weight and the metric", later=True)

    def __post_init__(self) -> None:
        def bad(name, expected):
            raise ValueError(f"train.{name}: expected {expected}, got {getattr(self, name)!r}")

        for name, (kind, lo, hi, what) in TRAIN_FIELDS.items():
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
        if self.shield_penalty_on == "learned" and self.policy != "residual":
            raise ValueError(
                "train.shield_penalty_on='learned' needs train.policy='residual' (only a residual "
                f"policy has a learned part apart from its nominal one), got {self.policy!r}"
            )
        if self.residual_anneal and self.policy != "residual":
            raise ValueError(
                "train.residual_anneal > 0 needs train.policy='residual' (it schedules the "
                f"residual's scale), got policy {self.policy!r}"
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
        """Every field, but the ``later`` ones (``_hp``) only when not at their default: what
        ``config.json``, ``sweep.json`` and a sweep's trial keys hold, so runs recorded before
        such a field existed keep their keys and still resume (a missing field reads back as
        its default)."""
        d = dataclasses.asdict(self)
        for f in dataclasses.fields(self):
            if f.metadata["later"] and d[f.name] == f.default:
                del d[f.name]
        return d


def hp_docs() -> dict[str, str]:
    """Each ``TrainConfig`` field's one-line documentation, in declaration order (for a
    ``--hp`` listing or ``--help``)."""
    return {f.name: f.metadata["doc"] for f in dataclasses.fields(TrainConfig)}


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
    from visform_env.scenario import parse_override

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
