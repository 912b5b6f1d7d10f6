"""Every ```python block of README.md and docs/*.md runs, each in a fresh namespace (with the
Agg matplotlib backend). A block whose first line is ``# requires: MODULE`` is skipped, naming
the module and the import error, when that module does not import. Also: the README's
``visform`` commands parse, and the newcomer files (LICENSE, CITATION.cff, the example
scenario) exist and say what they must."""

from __future__ import annotations

import importlib
import os
import re
import shlex
from dataclasses import fields
from pathlib import Path

import pytest

import visform_env
from visform_env.config import ScenarioConfig
from visform_env.scenario import tomllib

ROOT = Path(__file__).resolve().parent.parent
FENCE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def blocks() -> list:
    out = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]:
        text = doc.read_text(encoding="utf-8")
        for m in FENCE.finditer(text):
            line = text.count("\n", 0, m.start()) + 1
            rel = doc.relative_to(ROOT)
            out.append(pytest.param(m.group(1), id=f"{rel}:{line}"))
    return out


def test_the_readme_has_python_blocks():
    assert len(blocks()) >= 8


@pytest.mark.filterwarnings("ignore::UserWarning:torchrl")
@pytest.mark.filterwarnings("ignore::DeprecationWarning:torchrl")
@pytest.mark.parametrize("code", blocks())
def test_snippet_runs(code, monkeypatch, tmp_path):
    first = code.splitlines()[0]
    if first.startswith("# requires:"):
        module = first.split(":", 1)[1].strip()
        try:
            importlib.import_module(module)
        except ImportError as e:  # absent, or installed without its own dependencies
            pytest.skip(f"needs {module}, which does not import here: {e}")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.chdir(tmp_path)  # whatever a snippet writes lands here
    exec(compile(code, "<README snippet>", "exec"), {"__name__": "__readme__"})  # noqa: S102


BASH = re.compile(r"^```bash\n(.*?)^```", re.S | re.M)


def commands() -> list:
    """Every ``visform ...`` command of the README's bash blocks (not run: they are long jobs)."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    out = []
    for m in BASH.finditer(text):
        for line in m.group(1).splitlines():
            for part in line.split("&&"):
                if part.strip().startswith("visform "):
                    words = shlex.split(part, comments=True)
                    out.append(pytest.param(words[1:], id=" ".join(words[:2])))
    return out


def test_the_readme_names_commands():
    assert len(commands()) >= 3


@pytest.mark.parametrize("args", commands())
def test_readme_command_parses(args):
    """Its options exist (click rejects an unknown option before it acts on ``--help``)."""
    from typer.testing import CliRunner

    result = CliRunner().invoke(cli_app(), [*args, "--help"])
    assert result.exit_code == 0, (args, result.output)
    assert "Usage" in result.output


def cli_app():
    try:
        from visform.cli import app
    except ImportError:  # before the CLI moved to the visform package
        from visform_env.cli import app
    return app


# ------------------------------------------------------------------ newcomer files


def test_license_is_mit_as_pyproject_says():
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "the visform authors" in text
    assert 'license = { text = "MIT" }' in (ROOT / "pyproject.toml").read_text()


def test_citation_cites_the_software_and_the_paper():
    text = (ROOT / "CITATION.cff").read_text()
    for key in ("cff-version: 1.2.0", "message:", "title:", "authors:", "license: MIT",
                "references:"):  # fmt: skip
        assert re.search(rf"^{re.escape(key)}", text, re.M), key
    assert 'title: "Vision-based Formation Control with Control Barrier Function"' in text
    version = re.search(r'^version = "(.*)"', (ROOT / "pyproject.toml").read_text(), re.M)
    assert f"version: {version.group(1)}" in text


def test_example_scenario_loads_and_names_every_field():
    path = ROOT / "docs" / "example_scenario.toml"
    text = path.read_text()
    data = tomllib.loads(text)
    env = visform_env.parallel_env(str(path))
    env.reset(seed=0)
    assert env.config.name == "example_scenario" and len(env.possible_agents) == 2
    for section in fields(ScenarioConfig):
        if section.name in ("name", "description"):
            continue
        assert section.name in data, f"[{section.name}] missing"
        for f in fields(getattr(env.config, section.name)):
            # set in the file, or shown commented out (``# key = ...``, ``# [section.key]``)
            commented = rf"^#\s*(\[{section.name}\.)?{f.name}\b"
            shown = f.name in data[section.name] or re.search(commented, text, re.M)
            assert shown, f"{section.name}.{f.name} not in the example"
    assert os.path.basename(path) in (ROOT / "README.md").read_text()
