"""A training run's folder as the model side reads it: the fields of its ``config.json``.

Below every module that asks how a model was trained (``train.policy``, ``train.observe``,
``train.registry``), so none of them imports another for it; ``train.policy.run_config`` reads
the file itself.
"""

from __future__ import annotations

from typing import Any


def trained_with(train_config: dict | None, name: str, default: Any) -> Any:
    """A ``TrainConfig`` field of a run's ``config.json`` (``default`` when not recorded)."""
    train = train_config.get("train") if isinstance(train_config, dict) else None
    return train.get(name, default) if isinstance(train, dict) else default
