"""A trained PPO model as a visform ``Policy``: loaded from ``model.zip`` and its stats.

A training run's folder holds ``model.zip`` (SB3), ``vecnormalize.pkl`` (observation
normalisation statistics) and ``config.json`` (the resolved training configuration). Loading
checks each before any work starts and says what is wrong with which file.

Trust. ``model.zip`` and ``vecnormalize.pkl`` are pickles, and unpickling runs whatever code
the file names. So a model is opened only when its folder's ``manifest.json``
(``visform_env.io.read_manifest``) matches its files and it is either one of the shipped models
(``train/models/*``) or was written by visform on this account (a signed manifest). Anything
else, a model from elsewhere, loads only with ``trust=True`` (``--trust-model``), with a
warning.
"""

from __future__ import annotations

import functools
import json
import pickle
import pickletools
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from baselines.policy import Policy
from train.run_folder import trained_with as _trained_with
from visform_env.core import OBS_DIM
from visform_env.io import ManifestError, UntrustedError, read_manifest

#: The shipped models: trusted where they are, once their manifests match.
SHIPPED_DIR = Path(__file__).resolve().parent / "models"


class ModelError(ValueError):
    """A model file that is missing, corrupt or does not fit the scenario."""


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


def _model_path(path: Path) -> Path:
    path = Path(path)
    if path.is_dir():
        path = path / "model.zip"
    if not path.is_file():
        raise ModelError(f"model file not found: {str(path)!r}")
    if not zipfile.is_zipfile(path):
        raise ModelError(f"{str(path)!r} is not an SB3 model (not a zip archive)")
    return path


def _once_per_version(read: Callable[[Path], object]) -> Callable[[Path], object]:
    """``read(path)`` once per process per version of the file: cached on the resolved path,
    mtime, ctime, size and inode, so a file written again (a re-trained run) is read anew. The
    benchmark asks for each model's files in ``parse_policy``, its checks and the worker's
    load. A failed read is not cached. The result is shared: only for immutable results (or
    ones kept private to this module)."""

    @functools.lru_cache(maxsize=256)
    def cached(resolved: str, _version: tuple[int, ...]):
        return read(Path(resolved))

    @functools.wraps(read)
    def reader(path: Path):
        st = path.stat()
        return cached(str(path.resolve()), (st.st_mtime_ns, st.st_ctime_ns, st.st_size, st.st_ino))

    return reader


@_once_per_version
def _archive_spaces(path: Path) -> tuple:
    """The ``data`` record's observation and action spaces of an SB3 archive (plain JSON)."""
    with zipfile.ZipFile(path) as z:
        data = json.loads(z.read("data"))
    return data["observation_space"], data["action_space"]


def model_shapes(path: str | Path) -> tuple[tuple | None, tuple | None]:
    """The observation and action spaces' shapes of an SB3 archive, read without unpickling
    anything (SB3 stores them readable next to the pickled space); ``None`` where absent."""
    path = _model_path(Path(path))
    try:
        spaces = _archive_spaces(path)
    except Exception as e:  # a damaged archive raises many kinds
        raise ModelError(f"cannot load {str(path)!r}: {type(e).__name__}: {e}") from None
    shapes = [s.get("_shape") if isinstance(s, dict) else None for s in spaces]
    return tuple(tuple(s) if s is not None else None for s in shapes)  # type: ignore[return-value]


def _inspect(path: Path) -> None:
    """What can be checked without unpickling anything: the archive's ``data`` record and its
    spaces' shapes, and that ``vecnormalize.pkl`` is one complete pickle stream (parsed, not
    run)."""
    shape, act_shape = model_shapes(path)
    if shape is not None:
        _check_obs_shape(path, tuple(shape), run_config(path))
    shape = act_shape
    if shape is not None and list(shape) != [2]:
        raise ModelError(f"{str(path)!r}: action space of shape {tuple(shape)}, expected Box (2,)")
    stats = path.parent / "vecnormalize.pkl"
    if stats.is_file():
        try:
            ops = list(pickletools.genops(stats.read_bytes()))
            if not ops or ops[-1][0].name != "STOP":
                raise ValueError("no end of pickle")
        except Exception as e:
            raise ModelError(
                f"cannot read normalisation statistics {str(stats)!r}: not a complete pickle ({e})"
            ) from None


def verify_model(path: str | Path, trust: bool = False) -> Path:
    """The model file of ``path`` once its folder may be unpickled (see the module notes);
    ``ModelError`` otherwise. With ``trust`` an unverified model passes, with a warning."""
    path = _model_path(Path(path))
    _inspect(path)
    folder = path.parent
    required = tuple(n for n in (path.name, "vecnormalize.pkl") if (folder / n).is_file())
    shipped = folder.resolve().parent == SHIPPED_DIR
    try:
        read_manifest(folder, required, trust=shipped)
    except ManifestError as e:
        if not trust:
            hint = "" if isinstance(e, UntrustedError) else "; loading it unpickles code from it"
            raise ModelError(
                f"refusing to load {str(path)!r}: {e}{hint}. Only if you trust where it came "
                "from: pass --trust-model (Python: trust=True)"
            ) from None
        warnings.warn(
            f"loading the unverified model {str(path)!r} because you trust it ({e}); its "
            "pickles can run arbitrary code",
            UserWarning,
            stacklevel=3,
        )
    return path


def load_model(path: str | Path, trust: bool = False):
    """``(model, obs_rms or None, clip_obs, train_config dict or None)`` from a model path,
    verified first (``verify_model``; ``trust`` loads an unverified model)."""
    path = verify_model(path, trust)
    try:
        from stable_baselines3 import PPO
    except ImportError as e:  # the [train] extra is not installed
        raise ModelError(
            f"loading {str(path)!r} needs stable-baselines3 and torch: pip install 'visform[train]'"
        ) from e
    try:
        model = PPO.load(path, device="cpu")
    except Exception as e:  # SB3 raises many kinds for a damaged archive
        raise ModelError(f"cannot load {str(path)!r}: {type(e).__name__}: {e}") from e
    train_config = run_config(path)
    dim = _check_obs_shape(path, getattr(model.observation_space, "shape", None), train_config)
    if getattr(model.action_space, "shape", None) != (2,):
        raise ModelError(f"{str(path)!r}: action space {model.action_space}, expected Box (2,)")
    obs_rms, clip_obs = None, 10.0
    stats = path.parent / "vecnormalize.pkl"
    if stats.is_file():
        try:
            with stats.open("rb") as fh:
                vn = pickle.load(fh)
            obs_rms = (np.asarray(vn.obs_rms.mean), np.asarray(vn.obs_rms.var))
            clip_obs = float(vn.clip_obs)
        except Exception as e:
            raise ModelError(f"cannot read normalisation statistics {str(stats)!r}: {e}") from e
        if obs_rms[0].shape != (dim,):
            raise ModelError(
                f"{str(stats)!r}: statistics of shape {obs_rms[0].shape}, expected ({dim},)"
            )
    # a visform run (its config.json's train table) trained with normalize_obs needs its
    # statistics; a model that does not say how it was trained is loaded as it is
    if obs_rms is None and _trained_with(train_config, "normalize_obs", False):
        warnings.warn(
            f"{str(path)!r}: no vecnormalize.pkl beside it, so the model runs on unnormalised "
            "observations; it was trained with normalize_obs, so its actions are not the "
            "trained ones",
            MissingStatsWarning,
            stacklevel=2,
        )
    return model, obs_rms, clip_obs, train_config


def run_config(path: str | Path) -> dict | None:
    """The ``config.json`` beside a model (plain JSON, safe to read before any unpickling);
    None when there is none. The one reader of a run's config on the model side (registry,
    checks, loading, ``visform learned``). Read afresh on every call (a few kB): each caller
    gets its own dict, and a file rewritten within one timestamp tick is never read stale."""
    cfg = Path(path).parent / "config.json"
    if not cfg.is_file():
        return None
    try:
        return json.loads(cfg.read_text())
    except json.JSONDecodeError as e:
        raise ModelError(f"{str(cfg)!r} is not valid JSON: {e}") from e


def _check_obs_shape(path: Path, shape, train_config: dict | None) -> int:
    """The observation length the model's run says it observes (``train.observe``); a
    ``ModelError`` naming both shapes when the model's space has another."""
    from train.observe import observation_dim, observe_of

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


def load_learned_policy(path: str | Path, trust: bool = False) -> Callable:
    """A policy factory ``env -> LearnedPolicy`` (the model is verified and loaded once, now;
    ``trust`` as in ``load_model``); a residual model's (``config.json``: ``train.policy =
    "residual"``) adds the nominal controller's action (``train.residual.ResidualPolicy``), a
    velocity-observing one's (``train.observe = "velocity"``) appends the follower's leader
    velocity estimates to what it sees (``train.observe.VelocityObsPolicy``)."""
    model, obs_rms, clip_obs, train_config = load_model(path, trust)
    label = Path(path).parent.name if Path(path).suffix == ".zip" else Path(path).name

    def factory(env) -> LearnedPolicy:
        return LearnedPolicy.for_env(
            env, model=model, obs_rms=obs_rms, clip_obs=clip_obs, label=f"ppo[{label}]"
        )

    from train.observe import observe_factory, observe_of

    factory = observe_factory(factory, observe_of(train_config))  # train.observe
    if _trained_with(train_config, "policy", "mlp") == "residual":  # train.residual
        from train.residual import residual_factory

        return residual_factory(factory)
    return factory
