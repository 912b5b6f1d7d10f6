"""A trained model (PPO or SAC) as a visform ``Policy``: weights, statistics and config, verified.

A training run's folder holds ``model.zip`` (the archive SB3 writes), ``vecnormalize.json``
(observation normalisation statistics) and ``config.json`` (the resolved training
configuration), under a ``manifest.json`` (``visform_env.io``). Loading reads each file once,
verifies those bytes against the manifest and builds the policy from them, so a file swapped
after the check is never the one used; it checks each before any work starts and says what is
wrong with which file.

Nothing is unpickled. SB3's archive holds cloudpickled entries (the policy class, schedules,
spaces): they are never opened. The policy is rebuilt by this code (the policy class of the
run's ``train.algorithm``, ``visform.train.algorithms``: ``ActorCriticPolicy`` for PPO,
``SACPolicy`` for SAC, with the plain ``net_arch`` / ``log_std_init`` of the archive's JSON
``data`` entry) and its weights read with ``torch.load(weights_only=True)``, which accepts
tensors and plain containers only. So loading a model from elsewhere cannot run its code; the
trust decision is about provenance.

Provenance. A model loads without a flag when its manifest is signed on this account (trained
here) or its files are one of the shipped models, pinned by their SHA-256 in ``SHIPPED`` (not
by where they lie). Anything else, a model from elsewhere, loads only with ``trust=True``
(``--trust-model``: "I accept an unsigned model"), with a warning. An older folder with a
``vecnormalize.pkl`` is refused: ``visform convert-model OLD NEW`` converts it
(``visform.train.convert``).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from visform.baselines.policy import Policy
from visform.train.run_folder import (
    MODEL,
    OLD_STATS,
    STATS,
    ModelError,
    model_path,
    run_config,
    trained_with,
)
from visform_env.core import OBS_DIM
from visform_env.io import ManifestError, Verified, parse_json, read_file, verify_folder

__all__ = ["SHIPPED", "LearnedPolicy", "MissingStatsWarning", "ModelError", "inference_threads",
           "load_learned_policy", "load_model", "model_shapes", "policy_digest", "run_config",
           "verify_model"]  # fmt: skip

#: The shipped models (``train/models/<name>``), pinned by the SHA-256 of their files: a folder
#: whose files are these, wherever it is, is the shipped model; any other needs a signature.
SHIPPED: dict[str, dict[str, str]] = {
    "paper_single": {
        "model.zip": "b2486063a209240e25b2080774a7ab5d03ac4ef8900cbe09e6e82a3297d7c233",
        "vecnormalize.json": "c267dcdbaf3458d2521e78b24e3f2ed3bf225bed4112b31cd11e7afc1fb7fe80",
        "config.json": "53cbdf5af23e438b1db2797d2fd5fd7bdc60d56d290d6dac5591d7b6c6c2c5d6",
    },
    "paper_triangle": {
        "model.zip": "6e33655ea13a464cbcd5ce574740470fcb38bacb0bdefe4ed4497e6c54fc7621",
        "vecnormalize.json": "34c8eda5470b684bb1ccc38f7f77f1dfc3abee9999bc4236e6078c938112a1d5",
        "config.json": "5a7b132b0e3e8099bd630d1f5a781a406cb2fb608e5dd178c190f1c3905a9e82",
    },
    "generalist": {
        "model.zip": "61dc13c0522fff94dd4298dc50580c6edaa4fc232f75e0257192193bc258f12c",
        "vecnormalize.json": "7a94d36100733877ddf677ae4c3582c796aac612ddc785d933dbbb692859202e",
        "config.json": "d09ef3d1f02c84fba586b6526e96a1fc05189170d092bf5f150d30c04374d6ea",
    },
}

#: ``policy_kwargs`` the pickle-free loader rebuilds (what ``visform train`` sets).
_POLICY_KWARGS = ("net_arch", "log_std_init", "use_sde")


class MissingStatsWarning(UserWarning):
    """A model loaded without the normalisation statistics it was trained with."""


class LearnedPolicy(Policy):
    """Deterministic actions of an SB3 model, with its observation normalisation."""

    name = "ppo"

    def __init__(
        self,
        config,
        agents,
        num_envs=1,
        *,
        model=None,
        obs_rms=None,
        clip_obs: float = 10.0,
        epsilon: float = 1e-8,
        label: str = "ppo",
    ):
        super().__init__(config, agents, num_envs)
        self.model = model
        self.obs_rms = obs_rms
        self.clip_obs = clip_obs
        self.epsilon = epsilon
        self.name = label

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        if self.obs_rms is None:
            return obs
        mean, var = self.obs_rms
        return np.clip((obs - mean) / np.sqrt(var + self.epsilon), -self.clip_obs, self.clip_obs)

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        flat = obs.reshape(-1, obs.shape[-1]).astype(np.float32)
        action, _ = self.model.predict(self.normalize(flat), deterministic=True)
        return np.clip(action, -1.0, 1.0).reshape(obs.shape[:-1] + (2,)).astype(np.float32)



# ----------------------------------------------------------------------------- reading


def policy_digest(files: dict[str, bytes]) -> str:
    """SHA-256 of a model's policy files (``model.zip``, ``vecnormalize.json``): what the
    benchmark plans with and its workers check the verified bytes against."""
    h = hashlib.sha256()
    for name in (MODEL, STATS):
        if name in files:
            h.update(name.encode())
            h.update(files[name])
    return h.hexdigest()


def read_archive(blob: bytes, where: Path) -> tuple[dict, dict, dict[str, Any]]:
    """``(data, policy state_dict, entries)`` of an SB3 archive's bytes: its JSON ``data``
    entry, the policy's weights and every other ``.pth`` entry by name without the suffix (the
    optimisers, ``pytorch_variables``), each read with ``torch.load(weights_only=True)``:
    tensors and plain containers only; no pickled entry is opened."""
    import torch

    try:
        with zipfile.ZipFile(io.BytesIO(blob)) as z:
            data = parse_json(z.read("data"), f"{where}:data", ModelError)
            names = set(z.namelist())

            def weights(name):
                return torch.load(io.BytesIO(z.read(name)), map_location="cpu", weights_only=True)

            policy = weights("policy.pth")
            entries = {n.removesuffix(".pth"): weights(n) for n in sorted(names)
                       if n.endswith(".pth") and n != "policy.pth"}  # fmt: skip
    except ModelError:
        raise
    except Exception as e:  # a damaged archive raises many kinds
        raise ModelError(f"cannot load {str(where)!r}: {type(e).__name__}: {e}") from None
    if not isinstance(data, dict) or not isinstance(policy, dict):
        raise ModelError(f"cannot load {str(where)!r}: not an SB3 archive of a policy")
    return data, policy, entries


def _spaces(data: dict) -> tuple:
    return tuple(
        tuple(s["_shape"]) if isinstance(s, dict) and isinstance(s.get("_shape"), list) else None
        for s in (data.get("observation_space"), data.get("action_space"))
    )


def model_shapes(path: str | Path) -> tuple[tuple | None, tuple | None]:
    """The observation and action spaces' shapes of an SB3 archive, read from its JSON
    ``data`` entry (SB3 stores them readable next to the pickled space); ``None`` where
    absent. A check before loading: the load itself reads the verified bytes again."""
    path = model_path(path)
    try:
        with zipfile.ZipFile(io.BytesIO(read_file(path))) as z:
            data = json.loads(z.read("data"))
    except Exception as e:  # a damaged archive raises many kinds
        raise ModelError(f"cannot load {str(path)!r}: {type(e).__name__}: {e}") from None
    return _spaces(data if isinstance(data, dict) else {})  # type: ignore[return-value]


def policy_kwargs(data: dict, where: Path) -> dict:
    """The archive's ``policy_kwargs`` as plain data; ``ModelError`` for any this loader does
    not rebuild (an activation function or a feature extractor is only stored pickled)."""
    raw = data.get("policy_kwargs") or {}
    if not isinstance(raw, dict):
        raise ModelError(f"{str(where)!r}: policy_kwargs is not a table")
    kwargs = {k: v for k, v in raw.items() if not k.startswith(":")}
    other = sorted(set(kwargs) - set(_POLICY_KWARGS))
    if other:
        raise ModelError(
            f"{str(where)!r}: policy_kwargs {other} cannot be rebuilt without unpickling (the "
            f"loader rebuilds {', '.join(_POLICY_KWARGS)})"
        )
    return kwargs


def build_policy(data: dict, state: dict, where: Path, obs_dim: int, algo: str = "ppo"):
    """The SB3 policy of algorithm ``algo`` (``visform.train.algorithms``: PPO's
    ``ActorCriticPolicy``, SAC's ``SACPolicy``) for an archive: built by this code, its weights
    loaded from ``state`` (every key, no other), in inference mode. The global torch RNG is
    left as it was (building initialises weights that are then replaced)."""
    import torch
    from gymnasium import spaces

    from visform.train.algorithms import algorithm

    entry = algorithm(algo, f"{str(where.parent / 'config.json')!r}: train.algorithm")
    obs_space = spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32)
    act_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    with torch.random.fork_rng(devices=[]):
        policy = entry.policy(obs_space, act_space, policy_kwargs(data, where))
    try:
        policy.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError) as e:
        raise ModelError(f"cannot load {str(where)!r}: weights do not fit: {e}") from None
    policy.set_training_mode(False)
    return policy


def read_stats(blob: bytes, where: Path) -> dict:
    """``vecnormalize.json``: ``{"obs_mean", "obs_var" (float64 arrays), "clip_obs",
    "epsilon", ...}`` checked finite; ``ModelError`` naming the file otherwise."""
    try:
        data = parse_json(blob, where, ModelError)
    except ModelError as e:
        raise ModelError(f"cannot read normalisation statistics: {e}") from None
    try:
        out = dict(data)
        out["obs_mean"] = np.asarray(data["obs_rms"]["mean"], dtype=np.float64)
        out["obs_var"] = np.asarray(data["obs_rms"]["var"], dtype=np.float64)
        out["clip_obs"] = float(data["clip_obs"])
        out["epsilon"] = float(data["epsilon"])
    except (KeyError, TypeError, ValueError) as e:
        raise ModelError(f"cannot read normalisation statistics {str(where)!r}: {e!r}") from None
    for k in ("obs_mean", "obs_var", "clip_obs", "epsilon"):
        if not np.all(np.isfinite(out[k])):
            raise ModelError(f"{str(where)!r}: {k} is not finite")
    return out


def stats_data(vn) -> dict:
    """A ``VecNormalize``'s statistics (or an old pickle's, read as data) as the
    ``vecnormalize.json`` fields."""

    def rms(stats) -> dict:
        return {"mean": np.asarray(stats.mean, np.float64),
                "var": np.asarray(stats.var, np.float64), "count": float(stats.count)}  # fmt: skip

    return {
        "format": 1,
        "norm_obs": bool(vn.norm_obs),
        "norm_reward": bool(vn.norm_reward),
        "clip_obs": float(vn.clip_obs),
        "clip_reward": float(vn.clip_reward),
        "gamma": float(vn.gamma),
        "epsilon": float(vn.epsilon),
        "obs_rms": rms(vn.obs_rms),
        "ret_rms": rms(vn.ret_rms),
    }


def write_stats(vn, fh) -> None:
    """A ``VecNormalize``'s statistics as ``vecnormalize.json`` (floats written exactly)."""
    from visform_env.io import jsonable

    fh.write(json.dumps(jsonable(stats_data(vn)), indent=1, allow_nan=False) + "\n")


# ----------------------------------------------------------------------------- verifying


def _shipped_name(files: dict[str, bytes]) -> str | None:
    """The shipped model whose pinned hashes these files are, if any."""
    have = {n: hashlib.sha256(b).hexdigest() for n, b in files.items()}
    for name, pinned in SHIPPED.items():
        if all(have.get(n) == h for n, h in pinned.items()):
            return name
    return None


def _inspect(path: Path) -> None:
    """What can be said of a model's files before their provenance, for a message naming the
    real problem: the archive's spaces against its run's config, the statistics' form. (A
    check only: loading uses the verified bytes.)"""
    shape, act_shape = model_shapes(path)
    if shape is not None:
        _check_obs_shape(path, tuple(shape), run_config(path))
    if act_shape is not None and tuple(act_shape) != (2,):
        raise ModelError(f"{str(path)!r}: action space of shape {act_shape}, expected Box (2,)")
    stats = path.parent / STATS
    if stats.is_file():
        read_stats(read_file(stats), stats)


def verify_model(path: str | Path, trust: bool = False) -> Verified:
    """The verified files of the model at ``path`` (``Verified``: the manifest and the bytes
    read, which the caller uses), once its folder may be loaded (see the module notes);
    ``ModelError`` otherwise. With ``trust`` an unsigned model passes, with a warning. The
    folder is resolved (a symbolic link to it is followed, then its files verified); a file
    that is itself a link is refused."""
    path = model_path(path)
    folder = path.resolve().parent
    if (folder / OLD_STATS).exists() and not (folder / STATS).exists():
        raise ModelError(
            f"{str(path)!r} is in the older format with pickled statistics ({OLD_STATS}), "
            f"which visform no longer loads; convert it once with: visform convert-model "
            f"{path.parent} NEW_FOLDER"
        )
    _inspect(path)
    required = tuple(n for n in (MODEL, STATS, "config.json") if (folder / n).exists())
    try:
        verified = verify_folder(folder, required, trust=True)
        if _shipped_name(verified.files) is None:
            verified.require_signature()
    except ManifestError as e:
        if not trust:
            raise ModelError(
                f"refusing to load {str(path)!r}: {e}. Only if you accept a model from "
                "elsewhere: pass --trust-model (Python: trust=True); nothing in it is run either "
                "way, the flag accepts its provenance"
            ) from None
        warnings.warn(
            f"loading the unverified model {str(path)!r} because you accept it ({e})",
            UserWarning,
            stacklevel=3,
        )
        try:
            verified = verify_folder(folder, required, trust=True)
        except ManifestError:  # no manifest, or not matching: the files as they are, read once
            files = {n: read_file(folder / n) for n in required}
            verified = Verified(folder, {}, files)
    return verified


def inference_threads() -> int:
    """The CPU threads torch runs a loaded policy with: ``OMP_NUM_THREADS`` if the user set it
    (a positive integer), else 1. The policy is a small MLP on a batch of a few followers, so
    a second thread saves nothing and costs synchronisation: torch's default (every core) made
    learned-policy evaluation about 50 times slower than cbf on a loaded 2-core machine, where
    one thread ran at cbf's pace."""
    raw = os.environ.get("OMP_NUM_THREADS", "").strip()
    return int(raw) if raw.isdigit() and int(raw) >= 1 else 1


def load_model(path: str | Path, trust: bool = False, digest: str | None = None):
    """``(policy, obs_rms or None, clip_obs, train_config dict or None)`` from a model path,
    verified first (``verify_model``; ``trust`` accepts an unsigned model) and built from the
    bytes verified. ``digest``: the ``policy_digest`` those bytes must have (the benchmark's
    plan), else ``ModelError``. Sets torch's threads to ``inference_threads()``: every path
    that runs a learned policy (``visform evaluate``, the benchmark's workers, ``visform
    learned``) loads it here."""
    import torch

    from visform.train.extras import require

    require("train", f"loading the model {str(path)!r}")
    torch.set_num_threads(inference_threads())
    verified = verify_model(path, trust)
    path = model_path(path)
    if digest is not None and policy_digest(verified.files) != digest:
        raise ModelError(f"{str(path)!r} changed since the benchmark was planned")
    folder = verified.folder
    cfg_blob = verified.get("config.json")
    train_config = None
    if cfg_blob is not None:
        train_config = parse_json(cfg_blob, folder / "config.json", ModelError)
    data, state, _ = read_archive(verified[MODEL], path)
    obs_shape, act_shape = _spaces(data)
    dim = _check_obs_shape(path, obs_shape, train_config)
    if act_shape != (2,):
        raise ModelError(f"{str(path)!r}: action space of shape {act_shape}, expected Box (2,)")
    try:
        algo = trained_with(train_config, "algorithm", "ppo")
        policy = build_policy(data, state, path, dim, algo)
    except ValueError as e:  # an algorithm this version does not know
        raise ModelError(str(e)) from None
    obs_rms, clip_obs = None, 10.0
    if verified.get(STATS) is not None:
        stats = read_stats(verified[STATS], folder / STATS)
        obs_rms = (stats["obs_mean"], stats["obs_var"])
        clip_obs = stats["clip_obs"]
        if stats["obs_mean"].shape != (dim,):
            raise ModelError(
                f"{str(folder / STATS)!r}: statistics of shape {stats['obs_mean'].shape}, "
                f"expected ({dim},)"
            )
    # a visform run (its config.json's train table) trained with normalize_obs needs its
    # statistics; a model that does not say how it was trained is loaded as it is
    if obs_rms is None and trained_with(train_config, "normalize_obs", False):
        warnings.warn(
            f"{str(path)!r}: no {STATS} beside it, so the model runs on unnormalised "
            "observations; it was trained with normalize_obs, so its actions are not the "
            "trained ones",
            MissingStatsWarning,
            stacklevel=2,
        )
    return policy, obs_rms, clip_obs, train_config


def _check_obs_shape(path: Path, shape, train_config: dict | None) -> int:
    """The observation length the model's run says it observes (``train.observe``); a
    ``ModelError`` naming both shapes when the model's space has another."""
    from visform.train.observe import observation_dim, observe_of

    observe = observe_of(train_config)
    try:
        dim = observation_dim(observe)
    except ValueError as e:
        raise ModelError(f"{str(path.parent / 'config.json')!r}: {e}") from None
    if shape != (dim,):
        what = f"visform's ({OBS_DIM},) follower observation"
        if dim != OBS_DIM:
            what = f"the ({dim},) observation of its run's train.observe={observe!r}"
        raise ModelError(f"{str(path)!r}: observation space of shape {shape} does not fit {what}")
    return dim


def load_learned_policy(path: str | Path, trust: bool = False, digest: str | None = None
                        ) -> Callable:  # fmt: skip
    """A policy factory ``env -> LearnedPolicy`` (the model is verified and loaded once, now;
    ``trust`` and ``digest`` as in ``load_model``); a residual model's (``config.json``:
    ``train.policy = "residual"``) adds the nominal controller's action
    (``visform.train.residual.ResidualPolicy``), a velocity-observing one's (``train.observe =
    "velocity"``) appends the follower's leader velocity estimates to what it sees
    (``visform.train.observe.VelocityObsPolicy``)."""
    model, obs_rms, clip_obs, train_config = load_model(path, trust, digest)
    label = Path(path).parent.name if Path(path).suffix == ".zip" else Path(path).name
    algo = trained_with(train_config, "algorithm", "ppo")

    def factory(env) -> LearnedPolicy:
        return LearnedPolicy.for_env(
            env, model=model, obs_rms=obs_rms, clip_obs=clip_obs, label=f"{algo}[{label}]"
        )

    from visform.train.observe import observe_factory, observe_of

    factory = observe_factory(factory, observe_of(train_config))  # train.observe
    if trained_with(train_config, "policy", "mlp") == "residual":  # visform.train.residual
        from visform.train.residual import residual_factory

        return residual_factory(factory, trained_with(train_config, "residual_scale", 1.0))
    return factory


# kept importable under their old names for callers outside this module's owner's files
_model_path = model_path
_trained_with = trained_with
