"""visform's layers, their import names, and where their code lives (docs/packaging.md).

The layers, lowest first: ``visform_env`` <- ``visform.safety`` <- ``visform.baselines`` <-
``visform.train`` <- ``visform`` (CONTRIBUTING.md). The repository keeps the layout the design
names, one top-level folder per layer (``safety/``, ``baselines/``, ``train/``); installed,
those three are subpackages of ``visform``: pyproject.toml's ``[tool.setuptools.package-dir]``
maps ``visform.safety`` to the folder ``safety/`` and so on, for ``pip install .`` and
``pip install -e .`` alike. The import names ``safety``, ``baselines`` and ``train`` are other
projects on PyPI (pyup's dependency scanner, OpenAI's baselines, a ``train`` package); visform
never imports them, so installing any of them beside visform changes nothing for either.

What this module adds is the third way visform runs: from a checkout without installing it
(``python -m pytest`` or ``python -m visform`` in the repository's root, ``PYTHONPATH=.``).
Python then finds ``visform`` as the folder ``visform/`` on ``sys.path``, and that folder holds
no ``safety/``. An editable install's finder would map the name, but setuptools appends it to
``sys.meta_path`` behind the path finder, and it may belong to another checkout of the
project (a second worktree, an older clone): ``visform`` from one tree and ``visform.safety``
from another would run silently mixed. So when ``visform`` itself is imported from a source
tree (its folder has no ``safety/``, the folder above has ``pyproject.toml`` and the three
layer folders), ``install()`` puts :class:`SourceLayers` first on ``sys.meta_path``: it maps
exactly the three names to the folders beside this ``visform/``, and nothing else; their
modules (``visform.safety.filter``, ...) are then found through the package's ``__path__`` as
usual. An installed ``visform`` (a wheel: ``site-packages/visform/safety/`` exists) needs no
finder, and gets none.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import sys
from pathlib import Path

#: The subpackages of ``visform`` that are top-level folders of the repository: import name
#: -> folder (the same mapping as pyproject.toml's ``[tool.setuptools.package-dir]``).
SUBPACKAGES = {
    "visform.safety": "safety",
    "visform.baselines": "baselines",
    "visform.train": "train",
}

#: Every layer's import name, lowest first; each may import only the ones before it.
LAYERS = ("visform_env", "visform.safety", "visform.baselines", "visform.train", "visform")


def source_root(package_dir: Path | None = None) -> Path | None:
    """The repository's root if ``visform`` runs from a source tree, else ``None``.

    ``package_dir`` is the folder of ``visform/__init__.py`` (default: this package's). A source
    tree is recognised by what an installed package never has beside it: ``pyproject.toml``
    and every layer's folder with an ``__init__.py``, while the package's own folder has none
    of the layers inside (a wheel puts them there)."""
    here = Path(package_dir if package_dir is not None else Path(__file__).parent).resolve()
    root = here.parent
    folders = SUBPACKAGES.values()
    if any((here / folder).is_dir() for folder in folders):
        return None
    if not (root / "pyproject.toml").is_file():
        return None
    if not all((root / folder / "__init__.py").is_file() for folder in folders):
        return None
    return root


class SourceLayers(importlib.abc.MetaPathFinder):
    """Finds ``visform.safety``, ``visform.baselines`` and ``visform.train`` in the folders
    ``safety/``, ``baselines/`` and ``train/`` of one source tree (``root``); every other name
    is left to the finders after it."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def find_spec(self, fullname, path=None, target=None):
        folder = SUBPACKAGES.get(fullname)
        if folder is None:
            return None
        init = self.root / folder / "__init__.py"
        return importlib.util.spec_from_file_location(
            fullname, init, submodule_search_locations=[str(init.parent)]
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r})"


def install(package_dir: Path | None = None) -> SourceLayers | None:
    """Put a :class:`SourceLayers` for this source tree first on ``sys.meta_path`` (once); the
    finder, or ``None`` for an installed ``visform``."""
    root = source_root(package_dir)
    if root is None:
        return None
    for finder in sys.meta_path:
        if isinstance(finder, SourceLayers) and finder.root == root:
            return finder
    finder = SourceLayers(root)
    sys.meta_path.insert(0, finder)
    return finder


# on import: ``visform/__init__`` imports this module before any layer
install()
