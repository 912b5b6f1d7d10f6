"""The guard against PyPI's packages of the same names as visform's layers.

visform's layers are the top-level packages ``visform_env``, ``safety``, ``baselines`` and
``train`` (CONTRIBUTING.md). Three of those names are also taken on PyPI: ``safety`` (pyup's
dependency scanner), ``baselines`` (OpenAI's) and ``train``. pip installs a second distribution
into the same folder without a word, and the one installed last owns ``safety/__init__.py``;
or a foreign package earlier on ``sys.path`` shadows ours. Either way ``from safety import
SafetyShield`` then fails far from the cause, or, worse, half of ``safety`` is ours and half
is theirs.

Each layer's ``__init__`` carries the marker ``__visform__ = True``; importing this module
checks every layer for it, and ``import visform`` (which every entry point goes through: the
top-level API, ``python -m visform``, the console script) imports it before anything else. A
layer without the marker raises one ``ImportError`` that names the package, the file it came
from, the other distributions that install that name, and the fix. The marker, not the file's
location, decides: an overwritten ``__init__.py`` sits at exactly the path ours would.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import sys

#: visform's top-level packages below the face, lowest first.
LAYERS = ("visform_env", "safety", "baselines", "train")

#: The attribute every layer's ``__init__`` sets to ``True``.
MARKER = "__visform__"


def _other_distributions(name: str) -> list[str]:
    """The installed distributions other than visform that provide top-level ``name``."""
    try:
        owners = importlib.metadata.packages_distributions().get(name, [])
    except Exception:  # pragma: no cover - broken metadata must not hide the real message
        return []
    return sorted({d for d in owners if d.lower() != "visform"})


def foreign_layers() -> list[str]:
    """One message per layer that is not visform's own package (empty when all are)."""
    problems = []
    for name in LAYERS:
        module = sys.modules.get(name)
        if module is None:
            try:
                module = importlib.import_module(name)
            except ImportError as exc:
                problems.append(f"'{name}' cannot be imported ({exc})")
                continue
        if getattr(module, MARKER, False) is True:
            continue
        where = getattr(module, "__file__", None) or "a namespace package"
        others = _other_distributions(name)
        by = (
            f" (installed by the distribution{'s' if len(others) > 1 else ''} "
            + ", ".join(repr(d) for d in others)
            + ")"
            if others
            else ""
        )
        problems.append(f"'{name}' imported from {where} is not visform's package{by}")
    return problems


def check_layers() -> None:
    """Raise ``ImportError`` if any layer resolves to a package that is not visform's."""
    problems = foreign_layers()
    if not problems:
        return
    names = [p.split("'")[1] for p in problems]
    raise ImportError(
        "visform's top-level packages are visform_env, safety, baselines and train, and "
        "another package has taken "
        + ", ".join(repr(n) for n in names)
        + ":\n  - "
        + "\n  - ".join(problems)
        + "\nPyPI's 'safety' (a dependency scanner), 'baselines' and 'train' install packages of "
        "the same names. Fix: uninstall the other distribution and reinstall visform "
        f"(`pip uninstall {' '.join(names)}` then `pip install --force-reinstall --no-deps "
        "visform`, or `pip install -e .` in a checkout), or keep the two in separate virtual "
        "environments; if a folder of that name on sys.path shadows visform's (e.g. the "
        "current directory), run from elsewhere.",
        name=names[0],
    )


# on import: ``visform/__init__`` imports this module before any layer's API
check_layers()
