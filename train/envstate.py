"""A training env's whole state as JSON and plain arrays, restored into an env built from code.

A checkpoint must carry everything the future of the training env depends on (every array of
every copy's simulation, the shield's trackers, the random generators, the normalisation
statistics, counters), and must not be a pickle: unpickling runs whatever code the file names.
So the state is *data only*: ``capture`` walks the object graph of a live env chain and writes
down its values (arrays into an ``.npz`` without object arrays, everything else JSON); the
classes are recorded by name only to check the shape of the graph. ``restore`` builds nothing
from the file: the env chain is built again from the run's configuration by the same code that
built it in the first place (``visform.train.ppo.make_vec_env``), and the recorded values are copied
into it, attribute by attribute, in place (so views into an array stay views). A file whose
graph differs from the one the code builds (another class, another length, an object where
data is expected) is refused, naming the attribute path.

Configurations (frozen dataclasses) are not state: they come from the run's ``config.json``.
The one exception is a scenario-distribution run (``visform.train.mixture.MixtureVecEnv``), whose
groups are redrawn during training: its groups' scenarios are recorded (plain data) and the groups
rebuilt from them before the values are copied in.
"""

from __future__ import annotations

import dataclasses
import io
import math
import types
from collections import deque
from typing import Any

import numpy as np

#: Attributes never recorded: rebuilt by the classes themselves (``PicklableWrapper``'s
#: members table), or references that are not state.
_SKIP_ATTRS = frozenset({"class_attributes"})


class StateError(ValueError):
    """A recorded env state that does not fit the env the code builds."""


def _is_code(x: Any) -> bool:
    return isinstance(
        x, (types.FunctionType, types.BuiltinFunctionType, types.MethodType, type,
            types.ModuleType)  # fmt: skip
    ) or type(x).__module__.split(".")[0] in ("numba", "torch")


def _is_config(x: Any) -> bool:
    return dataclasses.is_dataclass(x) and not isinstance(x, type) and bool(
        getattr(type(x), "__dataclass_params__", None) and type(x).__dataclass_params__.frozen
    )


def _scalar(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return {"f": repr(x)}
    return x


def _unscalar(x: Any) -> Any:
    if isinstance(x, dict) and set(x) == {"f"}:
        return float(x["f"])
    return x


def _plain(x: Any, loose: bool = False) -> Any:
    """JSON data for plain Python data (lists/dicts of scalars), non-finite floats encoded;
    ``loose``: tuples and arrays as lists too (a generator's state, a scenario's data)."""
    if isinstance(x, (bool, int, str)) or x is None:
        return x
    if isinstance(x, float):
        return _scalar(x)
    if loose and isinstance(x, (np.ndarray, np.generic)):
        return _plain(x.tolist(), loose)
    if type(x) is list or (loose and isinstance(x, tuple)):  # else a tuple stays one
        return [_plain(v, loose) for v in x]
    if type(x) is dict and all(isinstance(k, str) for k in x):
        return {k: _plain(v, loose) for k, v in x.items()}
    raise TypeError(f"not plain data: {type(x).__name__}")


def _unplain(x: Any) -> Any:
    if isinstance(x, list):
        return [_unplain(v) for v in x]
    if isinstance(x, dict) and set(x) != {"f"}:
        return {k: _unplain(v) for k, v in x.items()}
    return _unscalar(x)


def _qualname(x: Any) -> str:
    return f"{type(x).__module__}.{type(x).__qualname__}"


def capture(root: Any) -> tuple[dict, dict[str, np.ndarray]]:
    """``(tree, arrays)``: the values of ``root``'s object graph (JSON data) and its arrays
    (numeric, keyed as the tree names them)."""
    arrays: dict[str, np.ndarray] = {}
    seen: dict[int, str] = {}

    def walk(x: Any, path: str) -> Any:
        if isinstance(x, np.ndarray) or isinstance(x, np.generic):
            a = np.asarray(x)
            if a.dtype.hasobject:
                raise StateError(f"{path}: an object array cannot be recorded")
            key = f"a{len(arrays)}"
            arrays[key] = a.copy()
            return {"a": key, "scalar": isinstance(x, np.generic)}
        try:
            return {"v": _plain(x)}
        except TypeError:
            pass
        if _is_code(x):
            return {"code": True}
        if isinstance(x, np.dtype):
            return {"dtype": str(x)}
        if isinstance(x, slice):
            return {"slice": _plain([x.start, x.stop, x.step], loose=True)}
        if _is_config(x):
            data = x.to_dict() if hasattr(x, "to_dict") else None
            return {"config": _qualname(x), "data": None if data is None else _plain(data, True)}
        if id(x) in seen:  # shared or cyclic: restored through its first path
            return {"ref": seen[id(x)]}
        seen[id(x)] = path
        if isinstance(x, np.random.Generator):
            return {"gen": _plain(x.bit_generator.state, loose=True)}
        if isinstance(x, np.random.RandomState):
            return {"legacy": walk(x.get_state(legacy=False), path)}
        if isinstance(x, (list, tuple, deque)):
            kind = "list" if isinstance(x, list) else "deque" if isinstance(x, deque) else "tuple"
            return {kind: [walk(v, f"{path}[{i}]") for i, v in enumerate(x)],
                    "cls": _qualname(x)}  # fmt: skip
        if isinstance(x, dict):
            if not all(isinstance(k, (str, int)) for k in x):
                raise StateError(f"{path}: a dict with keys other than str/int cannot be recorded")
            return {"dict": [[k, walk(v, f"{path}[{k!r}]")] for k, v in x.items()]}
        attrs = getattr(x, "__dict__", None)
        if attrs is None:
            raise StateError(f"{path}: {_qualname(x)} cannot be recorded")
        return {
            "obj": _qualname(x),
            "attrs": {k: walk(v, f"{path}.{k}") for k, v in attrs.items() if k not in _SKIP_ATTRS},
        }

    return walk(root, "env"), arrays


def _rebuild_groups(fresh: Any, node: dict, path: str) -> None:
    """A distribution run's groups, rebuilt from their recorded scenarios (they are redrawn
    during training, so the code's first draw is not what the checkpoint holds)."""
    from visform_env.config import ScenarioConfig
    from visform_env.scenario import apply

    groups = node["attrs"].get("groups", {}).get("list")
    if groups is None or len(groups) != len(fresh.groups):
        raise StateError(f"{path}.groups: {len(groups or [])} groups recorded, the run has "
                         f"{len(fresh.groups)}")  # fmt: skip
    for k, g in enumerate(groups):
        cfg = _find_config(g)
        if cfg is None:
            raise StateError(f"{path}.groups[{k}]: no recorded scenario")
        config = apply(ScenarioConfig(), _unplain(cfg))
        fresh.groups[k] = fresh.group_for(config)


def _find_config(node: dict) -> Any:
    """The recorded ``config`` (a scenario's data) of a group: ``FormationVecEnv.config``,
    under whatever wrappers."""
    while "obj" in node:
        attrs = node["attrs"]
        if "config" in attrs and attrs["config"].get("data") is not None:
            return attrs["config"]["data"]
        node = attrs.get("venv", {})
    return None


def restore(fresh: Any, tree: dict, arrays: dict[str, np.ndarray]) -> None:
    """Copy the recorded values into ``fresh`` (the env chain the run's configuration builds),
    in place; ``StateError`` naming the attribute path where the recording does not fit."""
    from visform.train.mixture import MixtureVecEnv

    def array(node: dict, path: str) -> np.ndarray:
        if node.get("a") not in arrays:
            raise StateError(f"{path}: recorded array {node.get('a')!r} missing")
        return arrays[node["a"]]

    def value(node: dict, have: Any, path: str) -> Any:
        """The value to put where ``have`` is (``have`` itself when restored in place)."""
        if not isinstance(node, dict):
            raise StateError(f"{path}: damaged record")
        if "v" in node:
            return _unplain(node["v"])
        if "a" in node:
            a = array(node, path)
            if node.get("scalar"):
                return a[()]
            if isinstance(have, np.ndarray) and have.shape == a.shape and have.dtype == a.dtype:
                if have.flags.writeable:
                    np.copyto(have, a)
                    return have
            return a.copy()
        if "code" in node or "ref" in node:
            return have
        if "slice" in node:
            return slice(*node["slice"])
        if "dtype" in node:
            if str(have) != node["dtype"]:
                raise StateError(f"{path}: dtype {node['dtype']} recorded, {have} here")
            return have
        if "gen" in node:
            if not isinstance(have, np.random.Generator):
                raise StateError(f"{path}: a random generator recorded, {type(have).__name__} here")
            state = _unplain(node["gen"])
            if state.get("bit_generator") != type(have.bit_generator).__name__:
                raise StateError(f"{path}: a {state.get('bit_generator')} generator recorded")
            have.bit_generator.state = state
            return have
        if "legacy" in node:
            have.set_state(tuple(value(node["legacy"], None, path)))
            return have
        if "config" in node:
            if node["config"] != _qualname(have):
                raise StateError(f"{path}: {node['config']} recorded, {_qualname(have)} here")
            data = node.get("data")
            if data is not None and _plain(have.to_dict(), True) != data:
                raise StateError(f"{path}: the recorded state is of another scenario than this "
                                 "run's config.json")  # fmt: skip
            return have
        for kind, make in (("list", list), ("tuple", tuple), ("deque", None)):
            if kind in node:
                items = node[kind]
                if kind == "deque":
                    if not isinstance(have, deque):
                        raise StateError(f"{path}: a deque recorded, {type(have).__name__} here")
                    have.clear()
                    have.extend(value(v, None, f"{path}[{i}]") for i, v in enumerate(items))
                    return have
                old = list(have) if isinstance(have, (list, tuple)) else [None] * len(items)
                if len(old) != len(items):
                    if all("v" in v or "a" in v for v in items):
                        old = [None] * len(items)
                    else:
                        raise StateError(f"{path}: {len(items)} items recorded, {len(old)} here")
                if have is not None and node.get("cls") != _qualname(have):
                    raise StateError(f"{path}: {node.get('cls')} recorded, {_qualname(have)} here")
                pairs = enumerate(zip(items, old, strict=True))
                new = [value(v, h, f"{path}[{i}]") for i, (v, h) in pairs]
                if isinstance(have, list):
                    have[:] = new
                    return have
                if hasattr(have, "_fields"):  # a named tuple
                    return type(have)(*new)
                return make(new)
        if "dict" in node:
            d = have if isinstance(have, dict) else {}
            for k, v in node["dict"]:
                d[k] = value(v, d.get(k), f"{path}[{k!r}]")
            return d
        if "obj" in node:
            if have is None or node["obj"] != _qualname(have):
                raise StateError(f"{path}: {node['obj']} recorded, {_qualname(have)} here")
            if isinstance(have, MixtureVecEnv):
                _rebuild_groups(have, node, path)
            attrs = have.__dict__
            for k, v in node["attrs"].items():
                if not isinstance(k, str) or k.startswith("__") or k in _SKIP_ATTRS:
                    raise StateError(f"{path}: attribute {k!r} refused")
                old = attrs.get(k)
                if k not in attrs and not ("v" in v or "a" in v):
                    raise StateError(f"{path}.{k}: recorded, but this env has no such attribute")
                attrs[k] = value(v, old, f"{path}.{k}")
            return have
        raise StateError(f"{path}: damaged record")

    value(tree, fresh, "env")


def save_arrays(arrays: dict[str, np.ndarray]) -> bytes:
    """``arrays`` as the bytes of an ``.npz`` (no object arrays: loadable without pickle)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def load_arrays(data: bytes) -> dict[str, np.ndarray]:
    """The arrays of ``.npz`` bytes, never unpickled (``allow_pickle=False``)."""
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
