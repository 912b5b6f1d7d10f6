"""A training run's checkpoints: saving one (the signed manifest last), choosing the newest
complete one, and loading it with every random generator restored.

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

import pickle
import random
import shutil
import time
import warnings
from pathlib import Path

import numpy as np

from visform_env.io import ManifestError, atomic_write, read_manifest, write_manifest

CHECKPOINT = "checkpoint"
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
