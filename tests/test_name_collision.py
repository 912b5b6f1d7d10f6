"""PyPI's ``safety``, ``baselines`` and ``train`` share visform's top-level package names:
``import visform`` must refuse a foreign one by name, with the fix, never half-work."""

from __future__ import annotations

import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

import visform
from visform import _layers

ROOT = Path(__file__).resolve().parents[1]


def test_every_layer_carries_the_marker():
    import baselines
    import safety
    import train
    import visform_env

    for module in (visform_env, safety, baselines, train):
        assert getattr(module, _layers.MARKER) is True, module.__name__
    assert _layers.LAYERS == ("visform_env", "safety", "baselines", "train")
    assert _layers.foreign_layers() == []
    _layers.check_layers()  # no error on this checkout


@pytest.mark.slow
def test_a_foreign_module_already_imported_is_named(monkeypatch):
    fake = types.ModuleType("baselines")
    fake.__file__ = "/somewhere/site-packages/baselines/__init__.py"
    monkeypatch.setitem(sys.modules, "baselines", fake)
    problems = _layers.foreign_layers()
    assert problems == [
        "'baselines' imported from /somewhere/site-packages/baselines/__init__.py is not "
        "visform's package"
    ]
    with pytest.raises(ImportError, match=r"taken 'baselines'") as err:
        _layers.check_layers()
    assert err.value.name == "baselines"
    assert "pip uninstall baselines" in str(err.value)


@pytest.mark.slow
def test_import_visform_refuses_pypis_safety_on_the_path(tmp_path):
    """A foreign ``safety`` distribution, installed where Python finds it before ours (the same
    outcome as pip overwriting ``safety/__init__.py``): a clear ImportError naming it."""
    site = tmp_path / "site"
    (site / "safety").mkdir(parents=True)
    (site / "safety" / "__init__.py").write_text('"""a dependency scanner"""\nVERSION = "3.2"\n')
    info = site / "safety-3.2.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: safety\nVersion: 3.2.0\n")
    (info / "top_level.txt").write_text("safety\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    # run from tmp_path: the current directory comes first on sys.path and holds our checkout
    proc = subprocess.run(
        [sys.executable, "-c", "import visform"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1
    last = proc.stderr.strip().splitlines()
    message = "\n".join(last[last.index(next(ln for ln in last if ln.startswith("ImportError"))) :])
    assert message.startswith("ImportError: visform's top-level packages are")
    assert f"'safety' imported from {site / 'safety' / '__init__.py'} is not visform's" in message
    assert "installed by the distribution 'safety'" in message
    assert "pip uninstall safety" in message
    # only safety is named: baselines and train are ours
    assert "'baselines' imported" not in message and "'train' imported" not in message


def test_the_guard_runs_first():
    """``visform/__init__`` imports the guard before any layer's API."""
    source = Path(visform.__file__).read_text()
    first_import = next(
        ln
        for ln in source.splitlines()
        if ln.startswith(("import ", "from ")) and "__future__" not in ln
    )
    assert first_import.startswith("from visform import _layers")
