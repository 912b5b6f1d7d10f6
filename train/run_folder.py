"""A training run's folder as the model side reads it: where its model is, its ``config.json``
and the fields of it, the files a policy is, and the error every model check raises.

Below every module that asks how a model was trained (``train.policy``, ``train.observe``,
``visform.train.registry``), so none of them imports another for it. Plain JSON and paths only:
nothing here opens the model itself (``train.policy`` does, from verified bytes).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

from visform_env.io import read_file

#: The files a trained policy is, beside ``config.json``: the SB3 archive (read without
#: unpickling: its JSON ``data`` entry and its weights) and the normalisation statistics.
MODEL = "model.zip"
STATS = "vecnormalize.json"
POLICY_FILES = (MODEL, STATS)
#: What an older visform wrote instead of ``STATS`` (a pickle: converted, never loaded).
OLD_STATS = "vecnormalize.pkl"


class ModelError(ValueError):
    """A model file that is missing, corrupt or does not fit the scenario."""


def model_path(path: str | Path) -> Path:
    """The ``model.zip`` of a model path or run folder; ``ModelError`` if there is none or it is
    not a zip archive."""
    path = Path(path)
    if path.is_dir():
        path = path / MODEL
    if not path.is_file():
        raise ModelError(f"model file not found: {str(path)!r}")
    if not zipfile.is_zipfile(path):
        raise ModelError(f"{str(path)!r} is not an SB3 model (not a zip archive)")
    return path


def run_config(path: str | Path) -> dict | None:
    """The ``config.json`` beside a model (plain JSON, safe to read before any check); None
    when there is none. The one reader of a run's config on the model side (registry, checks,
    ``visform learned``); loading itself parses the verified bytes instead. Read afresh on
    every call (a few kB): each caller gets its own dict."""
    cfg = Path(path).parent / "config.json"
    if not cfg.is_file():
        return None
    try:
        return json.loads(read_file(cfg).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelError(f"{str(cfg)!r} is not valid JSON: {e}") from e
    except RecursionError as e:
        raise ModelError(f"{str(cfg)!r} is nested too deeply to read") from e


def trained_with(train_config: dict | None, name: str, default: Any) -> Any:
    """A ``TrainConfig`` field of a run's ``config.json`` (``default`` when not recorded)."""
    train = train_config.get("train") if isinstance(train_config, dict) else None
    return train.get(name, default) if isinstance(train, dict) else default
