"""Policies by name: what ``--policy`` accepts on the command line."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from baselines.nominal import NominalController
from baselines.policy import Policy, RandomPolicy, ZeroPolicy

#: name -> (class, whether the name itself implies the shield)
SCRIPTED: dict[str, tuple[type[Policy], bool]] = {
    "nominal": (NominalController, False),
    "cbf": (NominalController, True),  # the paper's method: eq. (14) behind eq. (13)
    "random": (RandomPolicy, False),
    "zero": (ZeroPolicy, False),
}


def policy_names() -> list[str]:
    return [*SCRIPTED, "PATH/model.zip"]


def resolve_policy(
    name: str, shield: bool = False, seed: int = 0, trust: bool = False
) -> tuple[Callable, bool, str]:
    """``(factory(env) -> Policy, shielded, label)`` for a policy name or a model path
    (``trust``: load a model that is not verified, ``train.policy.load_model``)."""
    if name in SCRIPTED:
        cls, implied = SCRIPTED[name]
        kwargs = {"seed": seed} if cls is RandomPolicy else {}
        shielded = shield or implied
        label = name if name == "cbf" or not shielded else f"{name}+shield"
        return (lambda env: cls.for_env(env, **kwargs)), shielded, label
    path = Path(name)
    if path.suffix == ".zip" or path.is_dir():
        from train.policy import load_learned_policy

        loader = load_learned_policy(path, trust)  # validates the file before any work starts
        label = f"{path.parent.name or path.stem}" + ("+shield" if shield else "")
        return loader, shield, label
    raise ValueError(f"unknown policy {name!r}; expected one of {', '.join(policy_names())}")
