"""``check_scenario``: conformance checks of one scenario, for ``visform check`` and for users'
own test suites::

    from visform import check_scenario

    def test_my_scenario():
        check_scenario("scenarios/my_formation.toml")   # raises ScenarioCheckError on failure

Each check runs on its own, so one report lists every failure:

- ``load``: the TOML parses and validates (``visform_env.config``); nothing else runs if not;
- ``pettingzoo parallel_api_test`` / ``pettingzoo api_test``: PettingZoo's conformance tests on
  the parallel env and its AEC form;
- ``gymnasium check_env``: Gymnasium's checker on the single-agent form, for scenarios with one
  follower (skipped, with the reason, when the installed visform has no Gymnasium form);
- ``determinism``: two episodes from the same seed, with the same seeded random actions, give
  identical observations, rewards, ends and infos;
- ``shielded rollout``: the nominal controller and random actions, each behind the safety
  filter, over whole episodes from several seeds: no NaN or inf anywhere, and the true barrier
  (eq. 12) never below zero after a step whose QP (eq. 13) was feasible. A step whose QP had to
  be relaxed (no input keeps the leader in view, e.g. a start with a leader outside the image)
  is reported, not failed: the filter cannot promise h >= 0 there.
"""

from __future__ import annotations

import contextlib
import io
import traceback
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from visform_env.config import ConfigError, ScenarioConfig
from visform_env.scenario import load_scenario

OK, FAILED, SKIPPED = "ok", "FAILED", "skipped"

#: Every check, in the order they run (module docstring).
CHECKS = (
    "load",
    "pettingzoo parallel_api_test",
    "pettingzoo api_test",
    "gymnasium check_env",
    "determinism",
    "shielded rollout",
)

#: PettingZoo's api_test advises "agent_0"-style names; visform's robots are R1..RN on purpose.
_NAMING_ADVICE = "We recommend agents to be named"


@dataclass(frozen=True)
class CheckResult:
    """One check: its name, ``"ok"``, ``"FAILED"`` or ``"skipped"``, and what was seen."""

    name: str
    status: str
    detail: str = ""
    warnings: tuple[str, ...] = ()


@dataclass
class CheckReport:
    """Every check run on one scenario."""

    scenario: str
    results: list[CheckResult] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(r.status != FAILED for r in self.results)

    @property
    def failures(self) -> list[CheckResult]:
        return [r for r in self.results if r.status == FAILED]

    def format(self) -> str:
        lines = [f"visform check {self.scenario}"]
        for r in self.results:
            lines.append(f"  {r.status:<8} {r.name}" + (f": {r.detail}" if r.detail else ""))
            lines.extend(f"           warning: {w}" for w in r.warnings)
        n = len(self.failures)
        lines.append("all checks passed" if n == 0 else f"{n} check{'s' * (n > 1)} failed")
        return "\n".join(lines)


class ScenarioCheckError(AssertionError):
    """Raised by ``check_scenario`` when a check fails; ``.report`` is the full report."""

    def __init__(self, report: CheckReport):
        super().__init__(report.format())
        self.report = report


def _short(exc: BaseException) -> str:
    """The exception and the frame that raised it: enough to find the cause, no wall of text."""
    if isinstance(exc, ConfigError):  # it names the field already; where it was raised is noise
        return f"{type(exc).__name__}: {exc}"
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""
    return f"{type(exc).__name__}: {exc}{where}"


def _run(name: str, check: Callable[[], str]) -> CheckResult:
    """Run one check; its exception, if any, is its failure. Warnings are kept as notes."""
    # PettingZoo's tests print their progress; the report says it once, in one place
    with (
        warnings.catch_warnings(record=True) as caught,
        contextlib.redirect_stdout(io.StringIO()),
    ):
        warnings.simplefilter("always")
        warnings.filterwarnings("ignore", message=_NAMING_ADVICE)
        try:
            detail = check()
            status = OK
        except _Skip as skip:
            detail, status = str(skip), SKIPPED
        except Exception as exc:  # the report is the point: every failure is listed
            detail, status = _short(exc), FAILED
    notes = tuple(dict.fromkeys(f"{w.category.__name__}: {w.message}" for w in caught))
    return CheckResult(name, status, detail, notes)


class _Skip(Exception):
    pass


def _pettingzoo_tests():
    # pettingzoo.test imports PettingZoo's own example envs, which warn about their deprecated
    # creation API: not this scenario's problem
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from pettingzoo.test import api_test, parallel_api_test
    return api_test, parallel_api_test


def _parallel_api(cfg: ScenarioConfig, cycles: int) -> str:
    import visform_env

    _, parallel_api_test = _pettingzoo_tests()
    parallel_api_test(visform_env.parallel_env(cfg), num_cycles=cycles)
    return f"{cycles} cycles"


def _aec_api(cfg: ScenarioConfig, cycles: int) -> str:
    import visform_env

    api_test, _ = _pettingzoo_tests()
    api_test(visform_env.env(cfg, max_cycles=cycles), num_cycles=cycles)
    return f"{cycles} cycles"


def _gymnasium(cfg: ScenarioConfig) -> str:
    followers = len(cfg.formation_graph.names) - 1
    if followers != 1:
        raise _Skip(f"{followers} followers: the Gymnasium form takes single-follower scenarios")
    try:
        from visform_env.gym_env import FormationGymEnv
    except ModuleNotFoundError as exc:
        if exc.name != "visform_env.gym_env":
            raise
        raise _Skip("this version of visform has no Gymnasium form (visform_env.gym_env)") from None
    from gymnasium.utils.env_checker import check_env

    env = FormationGymEnv(cfg)
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()
    return "bare env"


def episode_trace(cfg: ScenarioConfig, seed: int, steps: int) -> list[Any]:
    """Everything one seeded episode returns, step by step, with seeded random actions."""
    import visform_env

    env = visform_env.parallel_env(cfg)
    rng = np.random.default_rng(seed)
    obs, infos = env.reset(seed=seed)
    trace: list[Any] = [obs, infos]
    for _ in range(steps):
        if not env.agents:
            break
        actions = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}
        trace.append(env.step(actions))
    env.close()
    return trace


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return (
            isinstance(b, (list, tuple))
            and len(a) == len(b)
            and all(_same(x, y) for x, y in zip(a, b, strict=True))
        )
    if isinstance(a, (np.ndarray, np.generic, float)) and not isinstance(a, str):
        return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    return a == b


def _first_difference(x: list[Any], y: list[Any]) -> str:
    if len(x) != len(y):
        return f"episodes of different lengths ({len(x) - 2} and {len(y) - 2} steps)"
    k = next(i for i, (a, b) in enumerate(zip(x, y, strict=True)) if not _same(a, b))
    return "reset differs" if k < 2 else f"step {k - 1} differs"


def _determinism(cfg: ScenarioConfig, seed: int, steps: int) -> str:
    first = episode_trace(cfg, seed, steps)
    second = episode_trace(cfg, seed, steps)
    if not _same(first, second):
        raise AssertionError(
            f"seed {seed} twice, different episodes: {_first_difference(first, second)}"
        )
    return f"seed {seed}, {len(first) - 2} steps identical"


def _shielded_rollout(cfg: ScenarioConfig, seeds: Sequence[int]) -> str:
    from visform.baselines.registry import resolve_policy
    from visform.baselines.rollout import rollout
    from visform.safety.qp import QPStatus

    notes, problems = [], []
    for name in ("cbf", "random+shield"):
        factory, shielded, _ = resolve_policy(name, seed=seeds[0])
        rec = rollout(cfg, factory, seeds, shield=shielded)
        mask = rec.slot_mask
        for b, seed in enumerate(rec.seeds):
            n = int(rec.length[b])
            arrays = {
                "poses": rec.poses[: n + 1, b],
                "barrier": rec.barrier[: n + 1, b],
                "applied input": rec.u_safe[:n, b],
                "reward": rec.reward[:n, b],
            }
            bad = [k for k, v in arrays.items() if not np.all(np.isfinite(v))]
            if bad:
                problems.append(f"{name}, seed {seed}: non-finite {', '.join(bad)}")
            feasible = rec.status[:n, b] == QPStatus.OPTIMAL  # (n, F)
            after = rec.barrier[1 : n + 1, b]  # (n, F, 2): h after each step
            broken = feasible[:, :, None] & mask[None] & (after < 0)
            if broken.any():
                k, fi, s = np.argwhere(broken)[0]
                problems.append(
                    f"{name}, seed {seed}: true h = {after[k, fi, s]:.4g} < 0 at "
                    f"t = {rec.t[k + 1]:.2f} s (follower {fi + 1}, leader slot {s}) after a "
                    "feasible QP"
                )
            relaxed = int((rec.status[:n, b] != QPStatus.OPTIMAL).sum())
            if relaxed:
                notes.append(f"{name}, seed {seed}: {relaxed} relaxed QP steps")
    if problems:
        raise AssertionError("; ".join(problems))
    runs = f"cbf and random+shield, seeds {', '.join(map(str, seeds))}: no NaN, h >= 0"
    return runs + (f" ({'; '.join(notes)})" if notes else "")


def check_scenario(
    scenario: str | Path | ScenarioConfig,
    *,
    seeds: Sequence[int] = (0, 1, 2),
    api_cycles: int = 60,
    raise_on_failure: bool = True,
    progress: Callable[[str], None] | None = None,
) -> CheckReport:
    """Run every check (module docstring) on a bundled name, a TOML path or a config.

    ``seeds``: the shielded rollouts' seeds (the first also seeds the determinism check).
    ``progress``: called with each check's name (``CHECKS``) once it has run or been skipped.
    Raises ``ScenarioCheckError`` (an ``AssertionError``, so pytest shows the report) when a
    check fails, unless ``raise_on_failure=False``; returns the report either way otherwise.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds: expected at least one seed, got none")
    if api_cycles < 1:
        raise ValueError(f"api_cycles: expected a positive number of cycles, got {api_cycles!r}")
    label = scenario.name if isinstance(scenario, ScenarioConfig) else str(scenario)
    report = CheckReport(label)
    cfg: ScenarioConfig | None = None

    def load() -> str:
        nonlocal cfg
        cfg = load_scenario(scenario)
        return f"{cfg.name}: {len(cfg.formation_graph.names)} robots, {cfg.episode.steps} steps"

    def add(result: CheckResult) -> None:
        report.results.append(result)
        if progress is not None:
            progress(result.name)

    add(_run("load", load))
    if cfg is None:
        for name in CHECKS[1:]:
            add(CheckResult(name, SKIPPED, "the scenario did not load"))
    else:
        checks: dict[str, Callable[[], str]] = {
            "pettingzoo parallel_api_test": lambda: _parallel_api(cfg, api_cycles),
            "pettingzoo api_test": lambda: _aec_api(cfg, api_cycles),
            "gymnasium check_env": lambda: _gymnasium(cfg),
            "determinism": lambda: _determinism(cfg, seeds[0], cfg.episode.steps),
            "shielded rollout": lambda: _shielded_rollout(cfg, seeds),
        }
        for name in CHECKS[1:]:
            add(_run(name, checks[name]))
    if raise_on_failure and not report.ok:
        raise ScenarioCheckError(report)
    return report


__all__ = ["CHECKS", "CheckReport", "CheckResult", "ScenarioCheckError", "check_scenario"]
