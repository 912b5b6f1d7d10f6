"""The scenario's ``[barriers]`` section: which barriers the shield composes, in what priority,
and each barrier's own table (``[barriers.<name>]``).

The barriers themselves live in ``visform.safety.barriers`` (a layer above this one), each
with the dataclass that validates its table. This section carries the tables as data, checked
here for shape only (a table of scalars or lists per name); the shield checks every name and
field against the barriers it knows when it is built, before any step, and names the field
(``barriers.line_of_sight.margin``, ``barriers.priority``). TOML:

    [barriers]
    priority = ["collision", "line_of_sight", "user", "visibility"]

    [barriers.line_of_sight]
    margin = 0.05
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from visform_env.checks import check

#: The shield's default order: collisions, then lines of sight, then the caller's rows, and the
#: compiled visibility rows last (the filter softens them first); a barrier listed after
#: ``visibility`` would give way before them (``visform.safety.barriers.protocol``).
DEFAULT_PRIORITY = ("collision", "line_of_sight", "user", "visibility")


@dataclass(frozen=True)
class BarriersConfig:
    """``priority``: barrier names, highest first (each once); ``tables``: each barrier's own
    ``[barriers.<name>]`` as ``(name, ((field, value), ...))`` pairs, in the file's order."""

    priority: tuple[str, ...] = DEFAULT_PRIORITY
    tables: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()

    def __post_init__(self) -> None:
        check(
            isinstance(self.priority, tuple)
            and all(isinstance(p, str) and p for p in self.priority),
            "barriers.priority", self.priority, "a list of barrier names",
        )  # fmt: skip
        dup = sorted({p for p in self.priority if self.priority.count(p) > 1})
        check(not dup, "barriers.priority", list(self.priority),
              f"each barrier once (repeated: {', '.join(dup)})")  # fmt: skip
        for name, table in self.tables:
            check(isinstance(table, tuple), f"barriers.{name}", table, "a table")

    def table(self, name: str) -> dict[str, Any]:
        """``[barriers.<name>]`` as a dict (empty when the scenario gives none)."""
        for key, items in self.tables:
            if key == name:
                return dict(items)
        return {}

    def as_data(self) -> dict[str, Any]:
        """The section as TOML data (what ``from_data`` reads back)."""
        out: dict[str, Any] = {"priority": list(self.priority)}
        for name, items in self.tables:
            out[name] = dict(items)
        return out


def barriers_from_data(current: BarriersConfig, values: Mapping[str, Any]) -> BarriersConfig:
    """``current`` with ``values`` (a ``[barriers]`` table as TOML gives it) applied: a
    ``priority`` list and sub-tables ``[barriers.<name>]`` (or dotted keys ``<name>.<field>``),
    which merge field by field into the tables ``current`` has."""
    priority = current.priority
    tables = {name: dict(items) for name, items in current.tables}
    for key, value in values.items():
        if "." in key:  # a dotted override, --set barriers.line_of_sight.margin=0.1
            key, _, field = key.partition(".")
            value = {field: value}
        if key == "priority":
            check(isinstance(value, (list, tuple)), "barriers.priority", value,
                  "a list of barrier names")  # fmt: skip
            priority = tuple(value)
        else:
            check(isinstance(value, Mapping), f"barriers.{key}", value,
                  f"a table [barriers.{key}] of the barrier's fields (or barriers.priority)")
            for field, v in value.items():
                check(isinstance(field, str), f"barriers.{key}", field, "field names")
                if isinstance(v, list):
                    v = tuple(v)
                tables.setdefault(key, {})[field] = v
    return BarriersConfig(
        priority, tuple((name, tuple(items.items())) for name, items in tables.items())
    )
