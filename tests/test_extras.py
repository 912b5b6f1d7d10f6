"""The optional dependencies: a command that needs a missing extra names the install command
(exit 2), instead of an internal error; ``visform benchmark``'s default list skips the trained
models without the train extra, with a note."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import visform.train.benchmark.plan as plan_module
from visform.train.benchmark import BenchmarkSpec, plan_benchmark
from visform.train.extras import EXTRAS, MissingExtra, missing, require

ROOT = Path(__file__).resolve().parents[1]

#: Runs ``python -m visform ...`` with the train extra's modules refusing to import (an import
#: hook raising what Python raises for a module that is not installed)
BLOCKED = textwrap.dedent(
    """
    import runpy, sys
    class Block:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("torch", "stable_baselines3"):
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
    sys.meta_path.insert(0, Block())
    sys.argv = ["visform", *sys.argv[1:]]
    runpy.run_module("visform", run_name="__main__")
    """
)


def test_require_names_the_missing_modules_and_the_extra(monkeypatch):
    assert missing("train") == ()  # this suite runs with the train extra
    require("train", "training")  # no error
    monkeypatch.setitem(EXTRAS, "train", ("torch", "no_such_module_here"))
    assert missing("train") == ("no_such_module_here",)
    with pytest.raises(MissingExtra, match=r"training needs no_such_module_here, not installed: "
                       r"pip install 'visform\[train\]'"):  # fmt: skip
        require("train", "training")
    assert issubclass(MissingExtra, ValueError)  # the CLI's user errors: exit 2, not a bug
    with pytest.raises(KeyError, match="unknown extra 'gpu'"):
        missing("gpu")


@pytest.mark.slow
@pytest.mark.parametrize(
    "args",
    [
        ["train", "--scenario", "paper_single", "--timesteps", "64"],
        ["bench", "--quick"],
    ],
)
def test_cli_without_torch_says_what_to_install(args, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run(
        [sys.executable, "-c", BLOCKED, *args, "--out", str(tmp_path / "out")],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr
    assert "pip install 'visform[train]'" in res.stderr
    assert "internal error" not in res.stderr
    assert not (tmp_path / "out").exists()  # refused before any work


def test_benchmark_default_list_skips_models_without_the_train_extra(monkeypatch):
    monkeypatch.setattr(plan_module, "missing", lambda extra: ("torch",))
    plan = plan_benchmark(BenchmarkSpec(scenarios=("paper_single",), sweeps=()))
    assert [p.name for p in plan.policies] == ["nominal", "cbf", "random+shield"]
    skipped = [n for n in plan.notes if "pip install 'visform[train]'" in n]
    assert skipped and all(": unavailable, skipped" in n for n in skipped)
