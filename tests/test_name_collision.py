"""PyPI's ``safety``, ``baselines`` and ``train`` share the names of visform's layer folders:
visform imports its layers as ``visform.safety``, ``visform.baselines`` and ``visform.train``
(docs/packaging.md), so a foreign package of the bare name, installed or earlier on
``sys.path``, breaks nothing, in a checkout (``visform._layers``'s finder) as installed
(pyproject's ``package-dir``)."""

from __future__ import annotations

import ast
import importlib.util
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import visform
from visform import _layers

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
BARE = ("safety", "baselines", "train")


def test_the_finder_maps_the_layers_to_the_folders_beside_visform():
    assert _layers.source_root() == ROOT
    finders = [f for f in sys.meta_path if isinstance(f, _layers.SourceLayers)]
    assert [f.root for f in finders] == [ROOT]
    for name, folder in _layers.SUBPACKAGES.items():
        spec = importlib.util.find_spec(name)
        assert Path(spec.origin) == ROOT / folder / "__init__.py", name
        assert list(spec.submodule_search_locations) == [str(ROOT / folder)]
    # its modules come through the package's path, from the same folder
    assert Path(importlib.util.find_spec("visform.safety.qp").origin) == ROOT / "safety" / "qp.py"
    # only those three names: everything else is for the finders after it
    others = ("visform", "visform.cli", "safety", "train", "visform.visform_env", "visform_env")
    for other in others:
        assert finders[0].find_spec(other) is None, other
    assert _layers.install() is finders[0]  # once


def test_an_installed_visform_gets_no_finder(tmp_path):
    """A wheel puts the layers inside ``visform/``; a folder without ``pyproject.toml`` beside
    it, or without the three layer folders, is not a source tree either."""
    site = tmp_path / "site-packages"
    for folder in ("visform", *(f"visform/{f}" for f in BARE)):
        (site / folder).mkdir(parents=True)
        (site / folder / "__init__.py").write_text("")
    assert _layers.source_root(site / "visform") is None
    tree = tmp_path / "tree"
    (tree / "visform").mkdir(parents=True)
    assert _layers.source_root(tree / "visform") is None  # no pyproject.toml
    (tree / "pyproject.toml").write_text("")
    for folder in BARE[:2]:
        (tree / folder).mkdir()
        (tree / folder / "__init__.py").write_text("")
    assert _layers.source_root(tree / "visform") is None  # no train/
    (tree / "train").mkdir()
    (tree / "train" / "__init__.py").write_text("")
    assert _layers.source_root(tree / "visform") == tree.resolve()


def test_pyproject_maps_the_same_folders():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert setuptools["package-dir"] == _layers.SUBPACKAGES
    assert not set(setuptools["packages"]) & set(BARE), "a bare layer name would be installed"
    assert _layers.LAYERS == (
        "visform_env", "visform.safety", "visform.baselines", "visform.train", "visform",
    )  # fmt: skip


def python_files() -> list[Path]:
    return sorted(
        p
        for p in ROOT.rglob("*.py")
        if not {".git", "build", ".venv", "node_modules"} & set(p.relative_to(ROOT).parts)
    )


def bare_imports(path: Path) -> list[str]:
    """``line: module`` for every import of a bare ``safety``/``baselines``/``train``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            modules = [node.module]
        else:
            continue
        found += [f"{node.lineno}: {m}" for m in modules if m.split(".")[0] in BARE]
    return found


def test_no_file_imports_a_bare_layer_name():
    """Library, tests and scripts alike: a bare ``import safety`` would take PyPI's."""
    offences = [
        f"{path.relative_to(ROOT)}:{hit}" for path in python_files() for hit in bare_imports(path)
    ]
    assert not offences, "imports of the bare names:\n" + "\n".join(offences)


def test_the_import_check_sees_the_bare_names(tmp_path):
    path = tmp_path / "mod.py"
    path.write_text(
        "import safety\nfrom train.ppo import x\nimport baselines.rollout as r\n"
        "from visform.safety import qp\nimport visform.train.ppo\nimport trainer\n"
    )
    assert bare_imports(path) == ["1: safety", "2: train.ppo", "3: baselines.rollout"]


def foreign_site(root: Path) -> Path:
    """A site folder with PyPI-like ``safety``, ``baselines`` and ``train`` distributions (a
    package and its metadata each), whose every module marks itself foreign."""
    site = root / "site"
    for name in BARE:
        pkg = site / name
        pkg.mkdir(parents=True)
        (pkg / "__init__.py").write_text(f'"""PyPI\'s {name}, not visform\'s"""\nFOREIGN = True\n')
        for module in ("shield", "filter", "qp", "nominal", "rollout", "ppo", "policy"):
            (pkg / f"{module}.py").write_text("raise ImportError('foreign module imported')\n")
        info = site / f"{name}-9.9.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 9.9\n")
        (info / "top_level.txt").write_text(f"{name}\n")
    return site


def test_foreign_packages_first_on_the_path_break_nothing(tmp_path):
    """PyPI's three names first on ``sys.path`` (the same outcome as pip installing them into
    visform's site-packages): the top-level API, each layer and the CLI still run visform's
    own code, and the foreign packages stay importable as themselves."""
    site = foreign_site(tmp_path)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    code = (
        "import numpy as np, visform, safety, baselines, train\n"
        "from visform.safety import SafetyShield\n"
        "from visform.baselines.nominal import NominalController\n"
        "from visform.train.hparams import TrainConfig\n"
        "assert safety.FOREIGN and baselines.FOREIGN and train.FOREIGN\n"
        "env = SafetyShield(visform.parallel_env('paper_triangle'))\n"
        "obs, _ = env.reset(seed=0)\n"
        "assert NominalController.__module__ == 'visform.baselines.nominal'\n"
        "env.step({a: np.zeros(2, np.float32) for a in env.agents})\n"
        "assert TrainConfig().scenario\n"
        "print('ok', visform.SafetyShield is SafetyShield)\n"
    )
    # from tmp_path: the current directory comes first on sys.path and must not be our checkout
    run = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["ok", "True"]
    cli = subprocess.run(
        [sys.executable, "-m", "visform", "scenarios"], cwd=tmp_path, env=env,
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert cli.returncode == 0, cli.stderr
    assert "paper_triangle" in cli.stdout.split()


@pytest.mark.slow
def test_another_checkouts_editable_finder_does_not_win(tmp_path):
    """An editable install's finder (appended to ``sys.meta_path``) pointing at another tree:
    ``visform.safety`` still comes from the tree ``visform`` came from."""
    other = tmp_path / "other" / "safety"
    other.mkdir(parents=True)
    (other / "__init__.py").write_text("raise ImportError('the other checkout')\n")
    code = (
        "import importlib.machinery, sys\n"
        "class Other:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'visform.safety':\n"
        f"            return importlib.machinery.PathFinder.find_spec('safety', [{str(other.parent)!r}])\n"  # noqa: E501
        "sys.meta_path.append(Other())\n"
        "import visform, visform.safety\n"
        "print(visform.safety.__file__)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert Path(run.stdout.strip()) == ROOT / "safety" / "__init__.py"


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("git") is None, reason="needs git for the tracked files")
def test_the_wheel_installs_the_layers_under_visform(tmp_path):
    """The wheel ``pip install .`` installs: ``visform/safety/...`` and no top-level
    ``safety/``, ``baselines/`` or ``train/``; the shipped models go with ``visform/train``."""
    pytest.importorskip("setuptools")
    tree = tmp_path / "tree"
    tracked = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split("\n")
    folders = [f"{p}/" for p in _layers.SUBPACKAGES.values()]
    keep = ("pyproject.toml", "README.md", "LICENSE", "visform/", "visform_env/", *folders)
    for rel in filter(None, tracked):
        if rel.startswith(keep) or rel in keep:
            (tree / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, tree / rel)
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(tmp_path / "dist"), str(tree)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr
    (wheel,) = (tmp_path / "dist").glob("visform-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"visform", "visform_env"}
    for folder in _layers.SUBPACKAGES.values():
        assert f"visform/{folder}/__init__.py" in names
    assert "visform/safety/qp.py" in names and "visform/train/benchmark/__init__.py" in names
    assert any(n.startswith("visform/train/models/paper_single/") for n in names)


def test_the_guard_runs_first():
    """``visform/__init__`` imports ``_layers`` (which maps the layers) before any layer."""
    source = Path(visform.__file__).read_text()
    first_import = next(
        ln
        for ln in source.splitlines()
        if ln.startswith(("import ", "from ")) and "__future__" not in ln
    )
    assert first_import.startswith("from visform import _layers")
