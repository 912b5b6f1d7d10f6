"""Every ```python block of README.md and docs/*.md runs, each in a fresh namespace (with the
Agg matplotlib backend). A block whose first line is ``# requires: MODULE`` is skipped, naming
the module and the import error, when that module does not import. Also: the ``visform``
commands of the README and the docs pages parse; every page of mkdocs.yml's nav exists, the
README's and the pages' links resolve, and the API reference has a page for every public
module; the newcomer files (LICENSE, CITATION.cff, the example scenario) exist and say what
they must."""

from __future__ import annotations

import importlib
import importlib.util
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


@pytest.mark.slow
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


def pages() -> list[Path]:
    """README.md and the hand-written pages (docs/*.md; what the commands generate in docs/'s
    subfolders is checked by the commands' own tests)."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def commands() -> list:
    """Every ``visform ...`` command of the bash blocks of the README and the docs pages (not
    run: they are long jobs)."""
    text = "\n".join(p.read_text(encoding="utf-8") for p in pages())
    out = []
    for m in BASH.finditer(text):
        # a command continued over lines (a trailing backslash) is one command
        for line in m.group(1).replace("\\\n", " ").splitlines():
            for part in line.split("&&"):
                if part.strip().startswith("visform "):
                    words = shlex.split(part, comments=True)
                    out.append(pytest.param(words[1:], id=" ".join(words[:2])))
    return out


def test_the_readme_names_commands():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len([m for m in BASH.finditer(readme) if "visform " in m.group(1)]) >= 3
    assert len(commands()) >= 10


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


# ------------------------------------------------------------------ the documentation site


def nav_pages(nav) -> list[str]:
    """Every page a ``nav`` (mkdocs.yml's, nested lists of ``{title: page or list}``) names."""
    out = []
    for item in nav:
        value = next(iter(item.values())) if isinstance(item, dict) else item
        out.extend(nav_pages(value) if isinstance(value, list) else [value])
    return out


def mkdocs_config() -> dict:
    yaml = pytest.importorskip("yaml")

    class Loader(yaml.SafeLoader):  # mkdocs.yml may carry mkdocs' own tags (!ENV, ...)
        pass

    Loader.add_multi_constructor("!", lambda loader, suffix, node: None)
    return yaml.load((ROOT / "mkdocs.yml").read_text(encoding="utf-8"), Loader=Loader)


def test_every_nav_page_exists():
    config = mkdocs_config()
    listed = nav_pages(config["nav"])
    assert "index.md" in listed and "api/index.md" in listed
    missing = [page for page in listed if not (ROOT / "docs" / page).is_file()]
    assert not missing, f"mkdocs.yml's nav names pages that docs/ does not have: {missing}"
    # and every hand-written page is in it: none is built but unreachable from the nav
    written = {p.name for p in (ROOT / "docs").glob("*.md")}
    assert written <= set(listed), sorted(written - set(listed))


#: a Markdown link or image target, up to an anchor or a title
LINK = re.compile(r"\]\(([^)\s#]+)(?:#[^)\s]*)?(?:\s+\"[^\"]*\")?\)")


def local_links(path: Path) -> list[str]:
    text = FENCE.sub("", path.read_text(encoding="utf-8"))  # code is not prose
    return [t for t in LINK.findall(text) if "://" not in t and not t.startswith("mailto:")]


@pytest.mark.parametrize("path", pages(), ids=lambda p: p.name)
def test_links_resolve(path):
    """Every relative link of the README and the docs pages names a file of the checkout (the
    site's strict build checks the pages' links again, and their anchors)."""
    links = local_links(path)
    if path.name == "README.md":
        assert len(links) >= 15 and "docs/contract.md" in links
    generated = {ROOT / "docs" / load_hook().page_path(m) for m in api_modules()}
    broken = [t for t in links
              if not (path.parent / t).exists() and (path.parent / t).resolve() not in generated]
    assert not broken, f"{path.name}: links to nothing: {broken}"


def test_the_pages_include_readme_sections_that_exist():
    """Pages include the README's install, quick start, env card, scenario table, Gymnasium
    snippet, reproduction table and CLI synopsis (pymdownx.snippets, ``--8<-- "README.md:NAME"``)
    rather than copy them: each section is marked in the README once, start before end."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    included = set()
    for page in sorted((ROOT / "docs").glob("*.md")):
        included.update(re.findall(r'^--8<-- "README\.md:(\w+)"$', page.read_text("utf-8"), re.M))
    assert {"commands", "quickstart", "card", "synopsis"} <= included
    for name in included:
        start, end = f"<!-- --8<-- [start:{name}] -->", f"<!-- --8<-- [end:{name}] -->"
        assert readme.count(start) == 1 and readme.count(end) == 1, name
        assert readme.index(start) < readme.index(end), name
    marked = set(re.findall(r"<!-- --8<-- \[start:(\w+)\] -->", readme))
    assert marked == included, "a README section is marked for a page that does not include it"


def load_hook():
    """docs/api_pages.py, the mkdocs hook that generates the API reference."""
    spec = importlib.util.spec_from_file_location("api_pages", ROOT / "docs" / "api_pages.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def api_modules() -> list[str]:
    hook = load_hook()
    return [m for layer in hook.LAYERS for m in hook.modules(layer)]


def test_the_api_reference_has_a_page_for_every_public_module():
    hook = load_hook()
    public = set()
    for pkg in hook.LAYERS:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            parts = parts[:-1] if parts[-1] == "__init__" else parts
            if not any(x.startswith("_") for x in parts):
                public.add(".".join(parts))
    paged = set(api_modules())
    assert paged == public and len(paged) > 70
    for m in sorted(paged):
        text = hook.page_text(m)
        assert f"::: {m}\n" in text, m
    # a package re-exports by link, not a second copy: every name visform exports is linked
    text = hook.page_text("visform")
    for name in ("SafetyShield", "parallel_env", "BatchedFormationEnv", "check_scenario"):
        assert f"[`{name}`][" in text, name
    assert "[`load_scenario`][visform_env.scenario.load_scenario]" in text  # through __getattr__


def test_the_hook_serves_figures_from_outside_docs():
    """A page may show a figure the commands write beside their code (train/models/): the hook
    serves it under its repository path and drops the ``../`` from the page's link."""
    hook = load_hook()
    text = "![a](../train/models/paper_single/training_curve.png) [b](env.md) ![c](../nowhere.png)"
    assert hook.outside_targets("learned.md", text) == {
        "../train/models/paper_single/training_curve.png":
            "train/models/paper_single/training_curve.png"}  # fmt: skip
    assert hook.outside_targets("sub/page.md", "![a](../../CITATION.cff)") == {
        "../../CITATION.cff": "CITATION.cff"}  # fmt: skip


def test_the_readme_reproduction_table_is_what_reproduce_wrote():
    """The README's short table of the paper's claims quotes ``visform reproduce``'s report
    (docs/reproduction/REPRODUCTION.md) rounded to three decimals: a change that moves the
    report and leaves the README behind fails here (it did once: 0.155 against 0.1300)."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    table = readme.split("[start:reproduction] -->", 1)[1].split("<!-- --8<-- [end:", 1)[0]
    report = (ROOT / "docs" / "reproduction" / "REPRODUCTION.md").read_text(encoding="utf-8")
    cbf = re.search(r"With the CBF, h stays >= 0 throughout.*?min h = ([0-9.]+)", report)
    tri = re.search(r"min h R3->R1: ([0-9.]+), R3->R2: ([0-9.]+) \(R2->R1: ([0-9.]+)\)", report)
    err = re.search(r"final R2->R1: ([0-9.]+) m.*?R3->R1: ([0-9.]+) m.*?R3->R2: ([0-9.]+) m",
                    report)  # fmt: skip
    assert cbf and tri and err, "REPRODUCTION.md's claim rows changed shape"

    def r3(x: str) -> str:
        return f"{float(x):.3f}"

    assert f"min h = {r3(cbf[1])}," in table
    assert f"R3→R1 {r3(tri[1])}, R3→R2 {r3(tri[2])} (R2→R1 {r3(tri[3])})" in table
    assert f"final \\|e\\|: {r3(err[1])}, {r3(err[2])}, {r3(err[3])} m" in table
