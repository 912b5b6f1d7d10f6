"""The packages form layers and every import points down them (CONTRIBUTING.md):
``visform_env`` <- ``safety`` <- ``baselines`` <- ``train`` <- ``visform``.

Every import counts: at module level, inside functions (lazy), under ``if TYPE_CHECKING:``. A
lazy import up the layers is still a dependency up the layers; it only hides the cycle."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
#: the layers' folders, lowest first: a package may import the ones before it, never the ones
#: after it (``safety/`` is the package ``visform.safety``, ... : ``visform._layers``)
LAYERS = ("visform_env", "safety", "baselines", "train", "visform")


def layer_of(module: str) -> str | None:
    """The layer (folder) of an imported module's dotted name, ``None`` outside the project:
    ``visform.safety.qp`` is in ``safety``, ``visform.cli`` in ``visform``. A bare ``safety.qp``
    counts as ``safety`` too: ``test_name_collision`` forbids those names on their own."""
    parts = module.split(".")
    if parts[0] == "visform" and len(parts) > 1 and parts[1] in LAYERS[1:4]:
        return parts[1]
    return parts[0] if parts[0] in LAYERS else None


#: Known offenders, ``(file, imported module)``, still on this branch while issue 10's other
#: parts land. The final form of this tuple is empty: remove an entry once its import is gone.
ALLOWED: tuple[tuple[str, str], ...] = ()


def upward_imports(path: Path, own: str) -> list[tuple[int, str]]:
    """``(line, module)`` for every import in ``path`` of a layer above ``own``."""
    rank = LAYERS.index(own)
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):  # every node: function bodies and TYPE_CHECKING blocks too
        if isinstance(node, ast.Import):
            modules = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            # each name may be a module itself: ``from visform import train`` is visform.train
            modules = [f"{node.module}.{alias.name}" for alias in node.names]
        else:  # a relative import stays inside its own package
            continue
        for module in modules:
            layer = layer_of(module)
            if layer is not None and LAYERS.index(layer) > rank:
                found.append((node.lineno, module))
    return found


def layer_files() -> list[tuple[Path, str]]:
    return [(p, pkg) for pkg in LAYERS for p in sorted((ROOT / pkg).rglob("*.py"))]


def test_every_layer_is_a_package_with_modules():
    for pkg in LAYERS:
        assert (ROOT / pkg / "__init__.py").is_file(), pkg
    assert len(layer_files()) > 30


def test_no_import_runs_up_the_layers():
    offences = []
    for path, pkg in layer_files():
        rel = path.relative_to(ROOT).as_posix()
        for line, module in upward_imports(path, pkg):
            if (rel, module) not in ALLOWED:
                above = layer_of(module)
                offences.append(f"{rel}:{line}: imports {module} ({pkg} is below {above})")
    assert not offences, (
        "imports up the layers " + " <- ".join(LAYERS) + ":\n" + "\n".join(offences)
    )


def test_the_allow_list_names_real_files():
    for rel, module in ALLOWED:
        assert (ROOT / rel).is_file(), rel
        assert layer_of(module) is not None, module


@pytest.mark.parametrize(
    "source",
    [
        "import train.ppo\n",
        "from train import ppo\n",
        "def f():\n    from train.policy import LearnedPolicy\n",
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from train.ppo import TrainConfig\n",
        "class A:\n    def m(self):\n        import visform.cli as c\n",
        "from visform import train\n",
        "from visform.train import ppo\n",
    ],
)
def test_the_check_sees_every_kind_of_import(tmp_path, source):
    path = tmp_path / "mod.py"
    path.write_text(source)
    found = upward_imports(path, "safety")
    assert len(found) == 1
    line, module = found[0]
    assert layer_of(module) in ("train", "visform")
    assert source.splitlines()[line - 1].strip().startswith(("import", "from"))


def test_the_check_allows_imports_down_and_relative(tmp_path):
    path = tmp_path / "mod.py"
    path.write_text(
        "import numpy\nfrom visform_env.core import OBS_DIM\nfrom . import qp\n"
        "import safety.qp\n"
    )
    assert upward_imports(path, "safety") == []


def test_contributing_lists_every_module():
    """CONTRIBUTING.md's layout names every module of the five packages by its path."""
    text = (ROOT / "CONTRIBUTING.md").read_text(encoding="utf-8")
    missing = [
        str(path.relative_to(ROOT))
        for pkg in LAYERS
        for path in sorted((ROOT / pkg).rglob("*.py"))
        if f"`{path.relative_to(ROOT).as_posix()}`" not in text
    ]
    assert not missing, f"CONTRIBUTING.md's layout does not list: {', '.join(missing)}"


def test_the_distribution_ships_every_package():
    """``pip install .`` (not editable) installs only the packages pyproject lists, each from
    the folder its ``package-dir`` names: a subpackage missing there works in the checkout and
    is absent for users."""
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folder_of = {name: folder for name, folder in setuptools.get("package-dir", {}).items()}

    def folder(package: str) -> str:
        """The folder setuptools takes ``package`` from (the longest mapped prefix)."""
        parts = package.split(".")
        for n in range(len(parts), 0, -1):
            head = ".".join(parts[:n])
            if head in folder_of:
                return "/".join([folder_of[head], *parts[n:]])
        return "/".join(parts)

    listed = {folder(p) for p in setuptools["packages"]}
    found = {
        init.parent.relative_to(ROOT).as_posix()
        for pkg in LAYERS
        for init in (ROOT / pkg).rglob("__init__.py")
    }
    assert found <= listed, f"pyproject.toml's packages miss the folders {sorted(found - listed)}"
    assert listed <= found, f"pyproject.toml lists packages with no folder {sorted(listed - found)}"
