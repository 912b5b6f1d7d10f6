"""The packages form layers and every import points down them (CONTRIBUTING.md):
``visform_env`` <- ``safety`` <- ``baselines`` <- ``train`` <- ``visform``.

Every import counts: at module level, inside functions (lazy), under ``if TYPE_CHECKING:``. A
lazy import up the layers is still a dependency up the layers; it only hides the cycle."""

from __future__ import annotations

import ast
import re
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
    ``visform.safety.qp`` is in ``safety``, ``visform.cli`` in ``visform``. A module under a bare
    layer name counts as that layer too: ``test_name_collision`` forbids those names on their
    own."""
    parts = module.split(".")
    if parts[0] == "visform" and len(parts) > 1 and parts[1] in LAYERS[1:4]:
        return parts[1]
    return parts[0] if parts[0] in LAYERS else None


def import_name(module: str) -> str:
    """A module's dotted name as Python imports it: the file safety/qp.py is
    ``visform.safety.qp``, whether its importer spells it with the bare layer name or not (both
    compare alike while the imports' rename, docs/packaging.md, is pending); every other name
    stays."""
    return f"visform.{module}" if module.split(".")[0] in LAYERS[1:4] else module


#: Known offenders, ``(file, imported module)``, still on this branch while issue 10's other
#: parts land. The final form of this tuple is empty: remove an entry once its import is gone.
ALLOWED: tuple[tuple[str, str], ...] = (
)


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


#: Known file circles still open on other branches this session, as the sorted modules of each
#: circle. The final form of this tuple is empty.
ALLOWED_CIRCLES: tuple[frozenset[str], ...] = ()


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def module_name(path: Path, root: Path = ROOT) -> str:
    """The module a file is, by its import name (``safety/qp.py`` is ``visform.safety.qp``)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    return import_name(".".join(parts[:-1] if parts[-1] == "__init__" else parts))


def run_time_imports(path: Path, modules: set[str], root: Path = ROOT) -> set[str]:
    """The project modules ``path`` imports at run time: at module level and lazily inside
    functions, not under ``if TYPE_CHECKING:`` (a type-only import runs nowhere, so it closes
    no circle). ``from pkg import name`` names the submodule ``pkg.name`` when there is one."""
    own = module_name(path, root)
    package = own if path.name == "__init__.py" else own.rpartition(".")[0]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(import_name(a.name) for a in node.names if import_name(a.name) in modules)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = import_name(node.module or "")
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if sub in modules:
                    found.add(sub)
                elif target in modules:
                    found.add(target)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)))
    found.discard(own)
    return found


def import_circles(files: list[Path], root: Path = ROOT) -> list[frozenset[str]]:
    """The strongly connected components of more than one module in the run-time import graph
    (Tarjan's algorithm): each is a set of files that import one another round a circle."""
    modules = {module_name(p, root): p for p in files}
    graph = {m: sorted(run_time_imports(p, set(modules), root)) for m, p in modules.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[frozenset[str]] = []

    def strongconnect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(frozenset(component))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return circles


def test_no_file_imports_itself_round_a_circle():
    """No circle of run-time imports between files (lazy ones count: a lazy import dodges the
    circle at import time and keeps it in the design); type-only imports are exempt."""
    circles = [
        c for c in import_circles([p for p, _ in layer_files()]) if c not in ALLOWED_CIRCLES
    ]
    assert not circles, "import circles between files:\n" + "\n".join(
        " <-> ".join(sorted(c)) for c in circles
    )


def test_the_circle_check_sees_lazy_imports_and_spares_type_only_ones(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.b import f\n")
    (pkg / "b.py").write_text("def f():\n    from pkg import a\n")
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                              "    from pkg.d import g\n")  # fmt: skip
    (pkg / "d.py").write_text("from . import c\n")
    files = sorted(pkg.rglob("*.py"))
    assert import_circles(files, tmp_path) == [frozenset({"pkg.a", "pkg.b"})]


#: Private names still imported across modules on other branches this session, as
#: ``(importing file, "module.name")`` by import name: the names issue 26's files own
#: (train/policy.py, train/checkpoints.py, train/registry.py, train/benchmark/plan.py). The
#: final form of this tuple is empty.
ALLOWED_PRIVATE: tuple[tuple[str, str], ...] = (
    ("train/benchmark/plots.py", "visform.train.benchmark.plan._SHORT"),
    ("train/benchmark/plots.py", "visform.train.benchmark.plan._unique"),
    ("train/benchmark/report.py", "visform.train.benchmark.plan._SHORT"),
    ("train/benchmark/run.py", "visform.train.registry._digest"),
    ("train/ppo.py", "visform.train.checkpoints._WALL"),
    ("train/registry.py", "visform.train.policy._model_path"),
)


def private_imports(path: Path, modules: set[str]) -> list[tuple[int, str]]:
    """``(line, "module.name")`` for each private name (``_x``, not ``__x__``) ``path`` imports
    from another module of the project. A private *module* (``from visform import _layers``)
    is its package's own file, not a name inside a module, and is not counted."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if not (isinstance(node, ast.ImportFrom) and node.module and node.level == 0):
            continue
        if node.module.split(".")[0] not in LAYERS:
            continue
        module = import_name(node.module)
        for alias in node.names:
            name = alias.name
            private = name.startswith("_") and not (name.startswith("__") and name.endswith("__"))
            if private and f"{module}.{name}" not in modules:
                found.append((node.lineno, f"{module}.{name}"))
    return found


def test_no_private_name_is_imported_across_modules():
    """A name another module needs is public (or the use moves into the module that owns it):
    a private one may change without notice, and its importer breaks. Tests and scripts too."""
    files = [p for p, _ in layer_files()]
    modules = {module_name(p) for p in files}
    found = []
    for path in files + sorted((ROOT / "tests").glob("*.py")) + sorted(
        (ROOT / "scripts").glob("*.py")
    ):
        rel = path.relative_to(ROOT).as_posix()
        for line, name in private_imports(path, modules):
            if (rel, name) not in ALLOWED_PRIVATE:
                found.append(f"{rel}:{line}: imports {name}")
    assert not found, "private names imported across modules:\n" + "\n".join(found)


def test_the_private_allow_list_is_still_needed():
    """Each allowed private import is still there: an entry its branch fixed must go."""
    files = [p for p, _ in layer_files()]
    modules = {module_name(p) for p in files}
    seen = {
        (path.relative_to(ROOT).as_posix(), name)
        for path in files
        for _, name in private_imports(path, modules)
    }
    assert not set(ALLOWED_PRIVATE) - seen, sorted(set(ALLOWED_PRIVATE) - seen)


def test_the_private_check_sees_names_and_spares_dunders_and_modules(tmp_path):
    path = tmp_path / "mod.py"
    path.write_text("from visform_env.checks import _fail, ConfigError\n"
                    "from visform import __version__, _layers\nfrom numpy import _x\n")  # fmt: skip
    assert private_imports(path, {"visform._layers"}) == [
        (1, "visform_env.checks._fail")
    ]


def test_the_design_notes_cite_files_that_exist():
    """Every ``pkg/file.py`` path docs/design.md and CONTRIBUTING.md cite is a file here."""
    path = re.compile(r"`((?:" + "|".join(LAYERS) + r")/[\w/]+\.py)`")
    cited = set()
    for doc in ("docs/design.md", "CONTRIBUTING.md"):
        cited |= set(path.findall((ROOT / doc).read_text(encoding="utf-8")))
    missing = sorted(p for p in cited if not (ROOT / p).is_file())
    assert cited and not missing, f"cited but not in the tree: {missing}"


#: ``episode.dt`` readers still on other branches. The final form of this tuple is empty.
ALLOWED_DT_READERS: tuple[str, ...] = ()


def dt_reads(path: Path) -> list[int]:
    """Lines of ``path`` that read ``<something>.episode.dt`` (code, not text)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    return [
        node.lineno
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute) and node.attr == "dt"
        and isinstance(node.value, ast.Attribute) and node.value.attr == "episode"
    ]  # fmt: skip


def test_episode_dt_is_read_in_one_place():
    """The control period has one reader, ``ScenarioConfig.drive()`` (``Drive.dt``), which
    hands it down: the env, the tracker, the filter, the collision rows, the rollouts and the
    scenario's own checks take it from there."""
    readers = {
        f"{path.relative_to(ROOT).as_posix()}:{line}"
        for path in [p for p, _ in layer_files()] + sorted((ROOT / "scripts").glob("*.py"))
        if path.relative_to(ROOT).as_posix() not in ALLOWED_DT_READERS
        for line in dt_reads(path)
    }
    owner = {f"visform_env/config.py:{line}" for line in dt_reads(ROOT / "visform_env/config.py")}
    assert len(owner) == 1, owner  # drive()
    assert readers == owner, f"episode.dt read outside ScenarioConfig.drive(): {readers - owner}"
    assert all(dt_reads(ROOT / p) for p in ALLOWED_DT_READERS), "drop the fixed allow-list entry"
