"""MkDocs hook (``hooks:`` in mkdocs.yml): the API reference, one page per public module of the
five layers, generated at build time from the source tree, and its entries in the nav; and the
repository files outside docs/ that a page shows (``![...](../train/models/.../curve.png)``).

Generated rather than written by hand so that a module added, moved or split needs no edit
here and none is left out: each page is a single mkdocstrings directive (``::: module``), and
the docstrings are the reference. A module is public unless a part of its dotted name starts
with an underscore (``visform._layers``); a package's page is its ``__init__``.
"""

from __future__ import annotations

import ast
import posixpath
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: the layers, top first, as a reader meets them (the imports point the other way)
LAYERS = ("visform", "visform_env", "safety", "baselines", "train")
#: the nav entry (mkdocs.yml) whose page the generated section starts with
NAV_TITLE = "API reference"
FOLDER = "api"


#: the layers installed under ``visform.`` (``visform.safety`` is the folder ``safety/``,
#: docs/packaging.md): the pages name modules by folder, which griffe loads statically
MAPPED = ("safety", "baselines", "train")


def folder_module(module: str) -> str:
    """``module`` by its folder (``visform.safety.filter`` -> ``safety.filter``)."""
    head, _, rest = module.partition(".")
    if head == "visform" and rest.split(".")[0] in MAPPED:
        return rest
    return module


def import_name(module: str) -> str:
    """``module`` as users import it (``safety.filter`` -> ``visform.safety.filter``)."""
    return f"visform.{module}" if module.split(".")[0] in MAPPED else module


def modules(layer: str) -> list[str]:
    """Dotted names of the layer's public modules, the package itself first."""
    names = []
    for path in sorted((ROOT / layer).rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if any(p.startswith("_") for p in parts):
            continue
        names.append(".".join(parts))
    return sorted(names, key=lambda n: (n.count(".") > 0, n))


def page_path(module: str) -> str:
    """Where ``module``'s page goes, relative to the docs folder."""
    return f"{FOLDER}/{module.replace('.', '/')}.md"


def source(module: str) -> Path:
    base = ROOT / module.replace(".", "/")
    return base / "__init__.py" if base.is_dir() else base.with_suffix(".py")


def top_level(module: str) -> tuple[dict[str, str], set[str]]:
    """What a module's top level imports (``{name: dotted target}``) and defines."""
    imported, defined = {}, set()
    body = ast.parse(source(module).read_text(encoding="utf-8")).body
    # a lazy face (PEP 562 ``__getattr__``) names its targets under ``if TYPE_CHECKING:``
    for node in list(body):
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            body.extend(node.body)
    for node in body:
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for alias in node.names:
                imported[alias.asname or alias.name] = f"{folder_module(node.module)}.{alias.name}"
        elif isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            defined.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            defined.update(t.id for t in targets if isinstance(t, ast.Name))
    return imported, defined


def defined_at(target: str) -> str:
    """Follow a re-export chain (``visform`` <- ``visform_env`` <- ``visform_env.config`` <-
    ...) to the module that defines the name. A name a module hands out through a module-level
    ``__getattr__`` (``visform_env.config``'s loader names) is found where its layer defines it,
    when exactly one module there does."""
    if source(target).is_file():  # a module (``from visform import cli``)
        return target
    module, name = target.rsplit(".", 1)
    if not source(module).is_file():
        return target
    imported, defined = top_level(module)
    if name in imported:
        return defined_at(imported[name])
    if name in defined:
        return target
    layer = module.split(".")[0]
    definers = [m for m in modules(layer) if name in top_level(m)[1]]
    return f"{definers[0]}.{name}" if len(definers) == 1 else target


def exports(module: str) -> tuple[list[str], dict[str, str]]:
    """A package's public names: those defined in its ``__init__``, and ``{name: dotted
    target}`` for those it imports from elsewhere (``__all__`` if it has one, else every
    public name it imports)."""
    imported, defined = top_level(module)
    listed = list(imported)
    for node in ast.parse(source(module).read_text(encoding="utf-8")).body:
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets
        ):
            listed = ast.literal_eval(node.value)
    public = [n for n in listed if not n.startswith("_")]
    return [n for n in public if n in defined], {n: imported[n] for n in public if n in imported}


def link(target: str, from_page: str) -> str:
    """Markdown for ``target``: a module's page, or the object by its identifier (resolved by
    mkdocs-autorefs; an object no page documents fails the strict build)."""
    here = posixpath.dirname(from_page)
    if source(target).is_file():  # a module
        return f"[`{target}`]({posixpath.relpath(page_path(target), here)})"
    return f"[`{target.rsplit('.', 1)[1]}`][{target}]"


def page_text(module: str) -> str:
    """A module's page: its docstring and every public member. A package's page documents what
    its ``__init__`` defines and links each name it re-exports to the module that defines it,
    so nothing is documented twice."""
    head = f"# `{import_name(module)}`\n\n::: {module}\n"
    if source(module).name != "__init__.py":
        return head
    local, imported = exports(module)
    here = page_path(module)
    members = "[" + ", ".join(local) + "]" if local else "false"
    text = f"{head}    options:\n      members: {members}\n"
    rows = []
    for target in sorted(map(defined_at, imported.values()), key=lambda t: t.rsplit(".", 1)[1]):
        if any(p.startswith("_") for p in target.split(".")):
            continue  # private (``visform._version.__version__``)
        where = "a module" if source(target).is_file() else link(target.rsplit(".", 1)[0], here)
        rows.append(f"| {link(target, here)} | {where} |")
    if rows:
        table = "| name | defined in |\n|---|---|\n" + "\n".join(rows)
        text += f"\n## Names it re-exports\n\n{table}\n"
    return text


def nav_section() -> list:
    """The API section's children: one group per layer, one page per module."""
    return [{layer: [{m: page_path(m)} for m in modules(layer)]} for layer in LAYERS]


#: a link (or image) target in a page's Markdown
LINK = re.compile(r"\]\(([^)\s#]+)")


def outside_targets(page_uri: str, text: str) -> dict[str, str]:
    """``{link: repository path}`` for the page's links to files above docs/ that are not
    pages (figures the commands write next to their code, e.g. ``train/models/``)."""
    out = {}
    for link in LINK.findall(text):
        target = posixpath.normpath(posixpath.join(posixpath.dirname(page_uri), link))
        if not target.startswith("../") or target.endswith(".md"):
            continue
        repo_path = target[3:]
        if (ROOT / repo_path).is_file():
            out[link] = repo_path
    return out


def on_config(config, **kwargs):
    for i, item in enumerate(config.nav or []):
        if isinstance(item, dict) and set(item) == {NAV_TITLE}:
            index = item[NAV_TITLE]
            config.nav[i] = {NAV_TITLE: [index, *nav_section()]}
            return config
    raise ValueError(f"mkdocs.yml's nav has no {NAV_TITLE!r} entry for the generated pages")


def on_files(files, config, **kwargs):
    from mkdocs.structure.files import File

    for layer in LAYERS:
        for m in modules(layer):
            files.append(File.generated(config, page_path(m), content=page_text(m)))
    # served under the same path as in the repository, so the page's link only loses its ../
    wanted = set()
    for f in list(files.documentation_pages()):
        if f.abs_src_path:
            text = Path(f.abs_src_path).read_text(encoding="utf-8")
            wanted.update(outside_targets(f.src_uri, text).values())
    for repo_path in sorted(wanted):
        files.append(File(repo_path, str(ROOT), config.site_dir, config.use_directory_urls))
    return files


def on_page_markdown(markdown, page, **kwargs):
    for link, repo_path in outside_targets(page.file.src_uri, markdown).items():
        new = posixpath.relpath(repo_path, posixpath.dirname(page.file.src_uri) or ".")
        markdown = markdown.replace(f"]({link}", f"]({new}")
    return markdown
