"""``visform convert-model OLD NEW``: a model folder of an older visform, converted once.

Older folders hold ``vecnormalize.pkl``, a pickle of SB3's ``VecNormalize``, beside
``model.zip``. visform no longer loads pickles (``train.policy``); this converts such a folder
into the current layout: the same ``model.zip`` (its weights are read without unpickling
anyway), ``vecnormalize.json`` with the same statistics written exactly, ``config.json`` and the
rest copied, and a new manifest (signed on this account: converting is vouching for it).

Even the conversion runs nothing from the file: the pickle is read by an unpickler that knows
only numpy's array and scalar constructors and turns SB3's and gymnasium's objects into plain
records of their attributes (``_Record``); any other name in the pickle (``os.system``, a
payload's ``exec``) stops it with an error naming it.
"""

from __future__ import annotations

import io
import pickle
import shutil
from pathlib import Path

from visform.train.policy import stats_data
from visform.train.run_folder import MODEL, OLD_STATS, STATS, ModelError, model_path
from visform_env.io import atomic_write, write_manifest

#: Names the converter's unpickler resolves: numpy's data constructors (they build arrays and
#: scalars from bytes, nothing else).
NUMPY_NAMES = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
}  # fmt: skip
#: Classes read as plain records of their attributes (never constructed).
_RECORDS = {
    ("stable_baselines3.common.vec_env.vec_normalize", "VecNormalize"),
    ("stable_baselines3.common.running_mean_std", "RunningMeanStd"),
    ("gymnasium.spaces.box", "Box"),
    ("gymnasium.spaces.dict", "Dict"),
}
#: The random generator of a space (``Box._np_random``): not needed, read as a record.
_RNG = {
    ("numpy.random._pickle", "__generator_ctor"), ("numpy.random._pickle", "__bit_generator_ctor"),
    ("numpy.random._pickle", "__randomstate_ctor"), ("numpy.random._pcg64", "PCG64"),
    ("numpy.random.bit_generator", "SeedSequence"),
    ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
}  # fmt: skip


class _Record:
    """What a pickled object's state was, as attributes; nothing of its class runs."""

    def __init__(self, *args, **kwargs):
        self.args = args

    def __setstate__(self, state):
        parts = state if isinstance(state, tuple) else (state,)  # (dict, slots) or dict
        for part in parts:
            if isinstance(part, dict):
                self.__dict__.update({k: v for k, v in part.items() if isinstance(k, str)})

    def __call__(self, *args, **kwargs):  # a generator's constructor's result, called again
        return _Record(*args)


def _record(*args, **kwargs) -> _Record:
    return _Record(*args)


class _DataUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) in NUMPY_NAMES:
            return super().find_class(module, name)
        if (module, name) in _RECORDS:
            return type(name, (_Record,), {})
        if (module, name) in _RNG:
            return _record
        raise pickle.UnpicklingError(
            f"refuses {module}.{name}: not part of normalisation statistics (a pickle that "
            "would run code?)"
        )


def read_old_stats(blob: bytes, where: Path) -> dict:
    """The statistics of an old ``vecnormalize.pkl``'s bytes as ``vecnormalize.json`` data,
    read without running anything from them."""
    try:
        data = stats_data(_DataUnpickler(io.BytesIO(blob)).load())
    except Exception as e:  # a damaged or hostile pickle raises many kinds
        raise ModelError(f"cannot convert {str(where)!r}: {type(e).__name__}: {e}") from None
    return data


def convert_model(old: str | Path, new: str | Path, sign: bool = True) -> Path:
    """Convert the model folder ``old`` (``model.zip`` + ``vecnormalize.pkl``) into ``new``
    (which must not exist yet); returns ``new / "model.zip"``. ``old`` is left as it was. The
    new manifest is signed on this account unless ``sign`` is False (the shipped models, which
    ``visform.train.policy.SHIPPED`` pins by hash instead)."""
    from visform_env.io import read_file, write_json

    src = model_path(old).parent
    dest = Path(new)
    if dest.exists():
        raise ModelError(f"{str(dest)!r} already exists; give a new folder")
    if not (src / OLD_STATS).is_file():
        raise ModelError(f"{str(src)!r} holds no {OLD_STATS}: nothing to convert")
    stats = read_old_stats(read_file(src / OLD_STATS), src / OLD_STATS)
    tmp = dest.with_name(f".{dest.name}.converting")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        keep = [p for p in sorted(src.iterdir()) if p.is_file() and not p.is_symlink()
                and p.name not in (OLD_STATS, "manifest.json")]  # fmt: skip
        for p in keep:
            blob = read_file(p)
            atomic_write(tmp / p.name, lambda fh, b=blob: fh.write(b), "wb")
        write_json(tmp / STATS, stats)
        names = [n for n in (MODEL, STATS, "config.json") if (tmp / n).is_file()]
        write_manifest(tmp, names, sign=sign, converted_from=src.name)
        tmp.rename(dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest / MODEL
