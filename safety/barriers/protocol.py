"""The barrier protocol: how a barrier enters the shield, and how the shield composes them.

A barrier is a constraint on each follower's input ``u = (v, omega)`` over the coming step that
keeps some ``h >= 0`` (a leader in the image, two bodies apart, a line of sight clear). The
filter's QP takes two kinds:

- the visibility rows (eq. 13 on the barrier of eq. 12), not linear in the input, computed and
  re-linearised inside the compiled kernel (``visform.safety.filter_kernels``) from the camera's
  measurements: the instance ``visibility`` (``visform.safety.barriers.visibility``) names them;
- linear rows ``A u >= b`` per follower, which the kernel takes as its *extra* rows
  (``SafetyFilter.filter(..., extra=...)``): every other barrier gives these, through

      Barrier.rows(env) -> (A (B, F, K, 2), b (B, F, K), active (B, F, K)) or None

  called with the unwrapped env (its public ``sim_state`` and the scenario's config) before
  every step's filter, with the copy axis ``B`` always present (1 for the PettingZoo env).

A barrier module registers a ``BarrierSpec``: its ``name`` (what ``[barriers] priority``
lists), ``build(config, table) -> Barrier | None`` (None: off in this scenario) and the
frozen dataclass of its ``[barriers.<name>]`` table, whose ``__post_init__`` validates it
(``section``; None for a barrier configured by a scenario section of its own, as
``collision`` by ``[collision]``). ``registry()`` imports every module of this package once,
so a new barrier is one new module here (CONTRIBUTING.md, "Adding a barrier").

Composition (``compose``, what both shields call). ``[barriers] priority`` orders the barriers,
highest first (``visform_env.config_barriers.DEFAULT_PRIORITY``: collision, line_of_sight,
user, visibility); a registered barrier not in the list is off. Where ``visibility`` stands is
the softening order when a follower's QP is infeasible: the barriers before it keep their rows
before the leaders' (their squared slack weighs ``EXTRA_ROW_SCALE^2`` times a leader row's,
``visform.safety.filter``); the barriers after it *yield*: their rows give way first, strictly
(each kept as far as the rows above allow, ``visform.safety.qp_kernel.qp_point_yielding``;
``BarrierSet.yields``), and a step on which only they gave way keeps the leaders' promise.
Among the extra rows, priority decides which rows the
follower keeps when they are more than the filter's budget (``MAX_EXTRA_ROWS`` per follower):

1. while the barriers' rows fit, they are the concatenation in priority order, unchanged
   (with one barrier, its arrays themselves): the shield's rows before this protocol;
2. beyond it, per follower, a row that is inactive or implied by the actuator box
   (``min over the box of A u >= b``: every input the filter can apply meets it, so dropping
   it changes nothing) is dropped, and of the rest the first ``MAX_EXTRA_ROWS`` in priority
   order are kept; the others are dropped and counted (``BarrierSet.dropped``, per copy and
   follower, for the last step), their guarantee void for that step.

The extra rows above visibility then share one weight in a relaxed QP (the kernel's; its order
within them is not a softening order); those below it yield one after the other, in priority
order.
"""

from __future__ import annotations

import dataclasses
import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from visform.safety.filter import MAX_EXTRA_ROWS
from visform_env.batched import BatchedFormationEnv
from visform_env.config import ConfigError, ScenarioConfig

#: ``(A (B, F, K, 2), b (B, F, K), active (B, F, K))``: rows ``A u >= b`` where active
Rows = tuple[np.ndarray, np.ndarray, np.ndarray]
#: The barrier whose rows the compiled kernel computes: always last in the priority
VISIBILITY = "visibility"


class Barrier(Protocol):
    """What the shield calls every step (module docstring). Optional, where a barrier needs
    them: ``attach(filter)`` (it reads the shield's leader tracks or QP boxes; ``BarrierSet.
    attach``) and ``get_state() / set_state(state)`` (it keeps state between steps, which the
    shields' snapshot then holds)."""

    name: str

    def rows(self, env: Any) -> Rows | None:
        """The step's rows from the unwrapped env's state, with the copy axis."""


@dataclass(frozen=True)
class BarrierSpec:
    """A barrier as its module registers it: ``name``, ``build(config, table) -> Barrier |
    None`` (``table`` the validated ``section`` instance, or None without one), ``section``
    the dataclass of ``[barriers.<name>]`` (or None), ``summary`` one line for messages."""

    name: str
    build: Callable[[ScenarioConfig, Any], Barrier | None]
    section: type | None
    summary: str


_REGISTRY: dict[str, BarrierSpec] = {}
_LOADED = False


def register(spec: BarrierSpec) -> BarrierSpec:
    """Add a barrier (its module calls this at import); a name registered twice is a bug."""
    if spec.name in _REGISTRY and _REGISTRY[spec.name] is not spec:
        raise RuntimeError(f"barrier {spec.name!r} registered twice")
    _REGISTRY[spec.name] = spec
    return spec


def registry() -> dict[str, BarrierSpec]:
    """Every barrier, by name: the modules of this package, each imported once."""
    global _LOADED
    if not _LOADED:
        for info in pkgutil.iter_modules([str(Path(__file__).parent)]):
            if info.name != "protocol":
                importlib.import_module(f"{__package__}.{info.name}")
        _LOADED = True
    return _REGISTRY


def section_values(spec: BarrierSpec, config: ScenarioConfig) -> Any:
    """``[barriers.<name>]`` as ``spec.section``, or a ``ConfigError`` naming the field: an
    unknown one (listing the known), or one its dataclass refuses."""
    table = config.barriers.table(spec.name)
    if spec.section is None:
        if table:
            raise ConfigError(
                f"barriers.{spec.name}: this barrier has no [barriers.{spec.name}] table "
                f"({spec.summary}); got fields {sorted(table)}"
            )
        return None
    names = [f.name for f in dataclasses.fields(spec.section)]
    for key in table:
        if key not in names:
            raise ConfigError(
                f"barriers.{spec.name}.{key}: unknown field; [barriers.{spec.name}] has "
                + ", ".join(names)
            )
    return spec.section(**table)


def check_barriers(config: ScenarioConfig, user: bool = False) -> list[BarrierSpec]:
    """The barriers ``config`` turns on, highest priority first (visibility, the kernel's,
    left out), after checking ``[barriers]``: every name in the priority list and every table
    a known barrier, visibility listed, and ``user`` (the caller gave ``extra_rows``) listed."""
    known = registry()
    prio = config.barriers.priority
    names = ", ".join(sorted(known))
    for name in prio:
        if name not in known:
            raise ConfigError(
                f"barriers.priority: unknown barrier {name!r}; barriers are {names}"
            )
    for name, _ in config.barriers.tables:
        if name not in known:
            raise ConfigError(f"barriers.{name}: unknown barrier; barriers are {names}")
    if VISIBILITY not in prio:
        raise ConfigError(
            f"barriers.priority: expected {VISIBILITY!r} in the list (the leaders' rows, which "
            f"the compiled filter computes; the barriers after it yield to them), got {list(prio)}"
        )
    if user and "user" not in prio:
        raise ConfigError(
            f"barriers.priority: extra_rows was given but the list has no 'user', got {list(prio)}"
        )
    for name, _ in config.barriers.tables:  # validated even where the barrier is not listed
        section_values(known[name], config)
    return [known[name] for name in prio if name != VISIBILITY]


def as_batched(env: Any, rows: Any) -> Rows | None:
    """Rows in the env's own shape (no copy axis for the PettingZoo env) with the copy axis."""
    if rows is None:
        return None
    if not isinstance(rows, (tuple, list)) or len(rows) != 3:
        raise ValueError(
            f"extra_rows must return (A, b, active) or None, got {type(rows).__name__}"
        )
    if isinstance(env, BatchedFormationEnv):
        return tuple(rows)
    return tuple(np.asarray(x)[None] for x in rows)


def as_env_shape(env: Any, rows: Rows | None):
    """The inverse of ``as_batched``: what an ``extra_rows(env)`` callable returns."""
    if rows is None or isinstance(env, BatchedFormationEnv):
        return rows
    return tuple(x[0] for x in rows)


class BarrierSet:
    """The composed extra rows of a shield: callable as ``extra_rows(env) -> (A, b, active)``
    in the env's shape (the shields' hook), the barriers in priority order (module docstring).
    ``dropped`` ``(B, F)`` int: rows beyond the budget the last call dropped."""

    def __init__(self, barriers: list[Barrier], lower: np.ndarray, upper: np.ndarray,
                 yielding: tuple[str, ...] = ()):  # fmt: skip
        self.barriers = tuple(barriers)
        self.names = tuple(b.name for b in barriers)
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.yielding = frozenset(yielding)  # the barriers after visibility in the priority
        self.dropped: np.ndarray | None = None
        self.yields: np.ndarray | None = None

    def __call__(self, env: Any):
        return as_env_shape(env, self.rows(env))

    def __getitem__(self, name: str) -> Barrier:
        return self.barriers[self.names.index(name)]

    def attach(self, source: Any) -> None:
        """Hand the shield's filter to every barrier that reads it (an ``attach(filter)``
        method: its leader tracks, ``SafetyFilter.track_estimates``, or this step's QP boxes,
        ``SafetyFilter.input_box``); both shields call it once, after building their filter,
        and ask for the rows from inside the filter's call (``SafetyFilter.filter``'s callable
        ``extra``), after the frame entered the tracks."""
        for barrier in self.barriers:
            if hasattr(barrier, "attach"):
                barrier.attach(source)

    def get_state(self) -> tuple:
        """What each barrier keeps between steps (its ``get_state()``, None for a stateless
        one), for the shields' snapshot: ``set_state`` continues bit for bit."""
        return tuple(b.get_state() if hasattr(b, "get_state") else None for b in self.barriers)

    def set_state(self, state: tuple) -> None:
        if len(state) != len(self.barriers):
            raise ValueError(f"barrier state for {len(state)} barriers, this set has "
                             f"{len(self.barriers)} ({', '.join(self.names)})")  # fmt: skip
        for barrier, part in zip(self.barriers, state, strict=True):
            if part is not None:
                barrier.set_state(part)

    def yields_for(self, env: Any) -> np.ndarray | None:
        """``yields`` of the last ``rows`` call in the env's shape, or None where no row yields
        (the filter then softens every extra row after the leaders', as before)."""
        if self.yields is None or not self.yields.any():
            return None
        return self.yields if isinstance(env, BatchedFormationEnv) else self.yields[0]

    def rows(self, env: Any) -> Rows | None:
        """Every barrier's rows, composed in priority order (with the copy axis); ``yields``
        ``(B, F, K)`` then marks the rows of the barriers after visibility."""
        got = [(b.name, b.rows(env)) for b in self.barriers]
        parts = [r for _, r in got if r is not None]
        self.dropped = self.yields = None
        if not parts:
            return None
        ylds = [np.full(np.shape(r[1]), name in self.yielding) for name, r in got if r is not None]
        if len(parts) == 1 and parts[0][1].shape[-1] <= MAX_EXTRA_ROWS:
            self.yields = ylds[0]
            return parts[0]  # one barrier's rows, as the shield took them before
        A = np.concatenate([np.asarray(p[0], float) for p in parts], axis=-2)
        b = np.concatenate([np.asarray(p[1], float) for p in parts], axis=-1)
        act = np.concatenate([np.asarray(p[2], bool) for p in parts], axis=-1)
        self.yields = np.concatenate(ylds, axis=-1)
        if b.shape[-1] <= MAX_EXTRA_ROWS:
            return A, b, act
        A, b, act, self.dropped, self.yields = fit_budget(A, b, act, self.lower, self.upper,
                                                          MAX_EXTRA_ROWS, self.yields)  # fmt: skip
        return A, b, act


def box_implies(A: np.ndarray, b: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Rows ``A u >= b`` that every ``u`` of the box ``lower <= u <= upper`` meets: the box's
    least ``A u`` is ``sum_c min(A_c lower_c, A_c upper_c)``."""
    least = np.minimum(A * lower, A * upper).sum(-1)
    return least >= b


def fit_budget(A: np.ndarray, b: np.ndarray, active: np.ndarray, lower: np.ndarray,
               upper: np.ndarray, budget: int,
               yields: np.ndarray | None = None) -> tuple[np.ndarray, ...]:  # fmt: skip
    """Rows ``(..., K, .)`` in priority order cut to ``budget`` per follower (module docstring,
    step 2): inactive and box-implied rows dropped, then the first ``budget`` kept. Returns the
    rows, how many rows that mattered were dropped ``(...)`` and the kept rows' ``yields``
    (None: none yields)."""
    yields = np.zeros(active.shape, bool) if yields is None else yields
    keep = active & ~box_implies(A, b, lower, upper)
    order = np.argsort(~keep, axis=-1, kind="stable")[..., :budget]  # kept rows first, in order
    out_act = np.take_along_axis(keep, order, -1)
    out_A = np.where(out_act[..., None], np.take_along_axis(A, order[..., None], -2), 0.0)
    out_b = np.where(out_act, np.take_along_axis(b, order, -1), 0.0)
    dropped = keep.sum(-1) - out_act.sum(-1)
    out_yields = out_act & np.take_along_axis(yields, order, -1)
    return out_A, out_b, out_act, dropped, out_yields


def compose(config: ScenarioConfig, extra_rows: Any = None) -> BarrierSet | None:
    """The shields' extra rows for ``config``: its barriers in ``[barriers] priority`` order,
    the caller's ``extra_rows`` as the ``user`` barrier, or None when no barrier gives rows
    (the paper's scenarios without a caller's rows)."""
    specs = check_barriers(config, user=extra_rows is not None)
    built = []
    for spec in specs:
        if spec.name == "user":  # the caller's rows (visform.safety.barriers.user)
            barrier = None if extra_rows is None else spec.build(config, extra_rows)
        else:
            barrier = spec.build(config, section_values(spec, config))
        if barrier is not None:
            built.append(barrier)
    if not built:
        return None
    drive = config.drive()
    prio = config.barriers.priority
    return BarrierSet(built, drive.lower, drive.upper, prio[prio.index(VISIBILITY) + 1 :])
