"""Policies by name, learned ones included: what ``--policy`` (``run``, ``render``,
``evaluate``) and ``--policies`` (``benchmark``) accept.

It extends the scripted grammar of ``visform.baselines.registry`` (``nominal``, ``cbf``, ``random``,
``zero``, the ``+shield`` suffix) with trained PPO models: the bundled ones by name
(``ppo_single``, ``ppo_triangle``, ``generalist``: ``train/models/<run>/model.zip``) and any
``PATH/model.zip`` or run folder; and *seed groups* (for ``benchmark``): a folder without a
``model.zip`` whose run subfolders (``DIR/*/`` or a sweep's ``DIR/trials/*/``) each hold one,
the same method trained with different seeds, ordered by training seed; the benchmark splits
a cell's episode seeds among them in equal consecutive parts and pools the episodes.

A name is parsed into a ``PolicyChoice`` before any work starts (models located and their
files checked, not yet loaded); ``resolve_policy`` turns a name into a policy factory.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from visform.baselines import registry as scripted
from visform.baselines.registry import SHIELD_SUFFIX, PolicyNameError

SHIPPED_MODELS = {
    "ppo_single": "paper_single",
    "ppo_triangle": "paper_triangle",
    # residual PPO on the scenario distribution visform_env/distributions/generalist.toml
    "generalist": "generalist",
}


@dataclass(frozen=True)
class PolicyChoice:
    """A resolved policy: ``kind`` "scripted" (``base`` a registry name), "model" (``base``
    the model path) or "group" (``base`` a seed group's folder, ``members`` its models);
    ``digest`` the model files' sha256; ``trained_on`` its training scenario (from the run's
    config.json), if known."""

    name: str
    kind: str
    base: str
    shield: bool
    digest: str = ""
    trained_on: str = ""
    #: a seed group's models (kind "group"): ``(model path, sha256)`` in training-seed order
    members: tuple[tuple[str, str], ...] = ()


class ModelUnavailable(ValueError):
    """A shipped model that has not been trained (yet)."""

    def __init__(self, message: str, path: Path):
        super().__init__(message)
        self.path = path


def models_dir() -> Path:
    """Where the shipped models live: ``train/models`` of the installed package."""
    from visform import train
    return Path(train.__file__).parent / "models"


def shipped_model(name: str) -> Path:
    return models_dir() / SHIPPED_MODELS[name] / "model.zip"


def policy_names() -> list[str]:
    """Every accepted base name (each but ``cbf`` also takes ``+shield``)."""
    return [*scripted.policy_names(), *SHIPPED_MODELS, "PATH/model.zip"]


def policy_help() -> str:
    return f"{', '.join(policy_names())} (each but cbf optionally {SHIELD_SUFFIX})"


def model_digest(path: Path) -> str:
    """``visform.train.policy.policy_digest`` of the model files beside ``path`` as they are now:
    what the benchmark plans with (its workers compare it with the bytes they verify)."""
    from visform.train.policy import policy_digest
    from visform.train.run_folder import POLICY_FILES
    from visform_env.io import read_file

    folder = path.resolve().parent
    return policy_digest({n: read_file(folder / n) for n in POLICY_FILES if (folder / n).is_file()})


_digest = model_digest


def _scenario_label(s: str) -> str:
    return Path(s).stem if s.endswith(".toml") else s


def _trained_on(config: dict) -> str:
    """The training scenario's name from a run's ``config.json`` (``visform.train.ppo`` writes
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
    loaded). Raises ``PolicyNameError`` for unknown names, ``ModelUnavailable`` for a shipped
    model that does not exist, ``visform.train.policy.ModelError`` for a bad model path."""
    from visform.train.run_folder import model_path

    if not isinstance(name, str) or not name.strip():
        raise PolicyNameError(f"policy: expected a name, got {name!r}; valid: {policy_help()}")
    name = name.strip()
    parsed = scripted.parse_scripted(name)
    if parsed is not None:
        return PolicyChoice(name, "scripted", *parsed)
    base, shield = scripted.split_shield(name)
    if base in SHIPPED_MODELS:
        path = shipped_model(base)
        if not path.is_file():
            raise ModelUnavailable(
                f"policy {name!r}: no model at {str(path)!r} (not trained yet?); leave {name!r} "
                "out or give a PATH/model.zip",
                path,
            )
    elif Path(base).is_dir() and not (Path(base) / "model.zip").exists():
        return _seed_group(name, Path(base), shield)
    elif base.endswith(".zip") or Path(base).is_dir():
        path = Path(base)
    else:
        raise PolicyNameError(f"unknown policy {name!r}; valid: {policy_help()}")
    path = model_path(path)  # ModelError: missing or not a zip archive
    trained_on = _run_config(path).get("scenario", SHIPPED_MODELS.get(base, ""))
    return PolicyChoice(name, "model", str(path), shield, model_digest(path), trained_on)


def _run_config(path: Path) -> dict:
    """``{"scenario": trained on, "seed": training seed}`` from the ``config.json`` beside a
    model (``{}`` without one; read by ``visform.train.policy.run_config``); ``ModelError`` for an
    unreadable one."""
    from visform.train.run_folder import ModelError, run_config, trained_with

    try:
        data = run_config(path)
        if data is None:
            return {}
        return {"scenario": _trained_on(data), "seed": trained_with(data, "seed", None)}
    except (ModelError, AttributeError) as e:  # not JSON (ModelError from it), or not a dict
        cause = e.__cause__ if isinstance(e, ModelError) else e
        cfg = path.parent / "config.json"
        raise ModelError(f"{str(cfg)!r} is not a training config: {cause}") from cause


def seed_group_runs(name: str, folder: Path) -> list[tuple[Path, dict]]:
    """A seed group's model files (``DIR/*/model.zip``, or a sweep's ``DIR/trials/*/``), each
    with its ``_run_config``, in training-seed order; ``ModelError`` naming policy ``name``
    when there is none. Nothing is hashed (``visform learned`` lists the runs with it)."""
    from visform.train.run_folder import ModelError, model_path

    paths = sorted(folder.glob("*/model.zip")) or sorted(folder.glob("trials/*/model.zip"))
    if not paths:
        raise ModelError(
            f"policy {name!r}: {str(folder)!r} holds no model.zip, neither itself nor in run "
            "subfolders (DIR/*/model.zip or DIR/trials/*/model.zip)"
        )
    runs = [(model_path(p), _run_config(p)) for p in paths]
    runs.sort(key=lambda r: (r[1].get("seed") is None, r[1].get("seed") or 0, str(r[0])))
    return runs


def _seed_group(name: str, folder: Path, shield: bool) -> PolicyChoice:
    """A folder of run folders (``seed_group_runs``) as one policy, its models in
    training-seed order."""
    runs = seed_group_runs(name, folder)
    members = tuple((str(p), model_digest(p)) for p, _ in runs)
    digest = hashlib.sha256("".join(d for _, d in members).encode()).hexdigest()
    trained = sorted({c.get("scenario", "") for _, c in runs})
    return PolicyChoice(name, "group", str(folder), shield, digest, ",".join(trained), members)


def resolve_policy(
    name: str, shield: bool = False, seed: int = 0, trust: bool = False
) -> tuple[Callable, bool, str]:
    """``(factory(env) -> Policy, shielded, label)`` for any policy name; ``shield`` adds the
    filter as the ``+shield`` suffix does. A model is loaded (and its files verified and
    validated) now, before any work starts; ``trust`` loads one that is not verified
    (``visform.train.policy.load_model``)."""
    from visform.train.policy import load_learned_policy

    choice = parse_policy(name)
    if choice.kind == "group":
        raise PolicyNameError(
            f"policy {name!r} is a seed group of {len(choice.members)} models, which only "
            "`visform benchmark` runs (each on a share of the episodes); give one member, e.g. "
            f"{choice.members[0][0]!r}"
        )
    shielded = choice.shield or shield
    if choice.kind == "scripted":
        factory = scripted.scripted_factory(choice.base, seed)
        return factory, shielded, scripted.label(choice.base, shielded)
    base, _ = scripted.split_shield(choice.name)
    label = base if base in SHIPPED_MODELS else Path(base).parent.name or Path(base).stem
    label += SHIELD_SUFFIX if shielded else ""
    return load_learned_policy(choice.base, trust), shielded, label
