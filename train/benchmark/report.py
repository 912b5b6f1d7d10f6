"""The benchmark's outputs: ``results.csv``, ``results.md`` (tables and the prose read off them)
and, through ``visform.train.benchmark.plots``, the figures, all written atomically."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from visform.train.benchmark.plan import BASE, ID_COLUMNS, METRICS, SHORT, Plan
from visform.train.benchmark.plots import plot_bars, plot_sweep
from visform_env.io import atomic_write, write_text
from visform_env.tables import markdown_table

#: A policy "keeps the view" under a sweep value if its violation fraction rises by at most this.
VIEW_TOLERANCE = 0.01


#: Per metric, after the mean and its Student-t interval: the interquartile mean and its
#: bootstrap interval (``visform.train.stats.iqm_ci``).
IQM_PARTS = ("iqm", "iqm_ci_low", "iqm_ci_high")


def csv_columns() -> list[str]:
    return [
        *ID_COLUMNS,
        *(f"{m}_{p}" for m in METRICS for p in ("mean", "ci_low", "ci_high")),
        *(f"{m}_{p}" for m in METRICS for p in IQM_PARTS),
    ]


def _csv_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_outputs(plan: Plan, rows: list[dict[str, Any]], out: Path, plots: bool = True) -> None:
    cols = csv_columns()

    def write(fh) -> None:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in rows:
            w.writerow([_csv_value(r[c]) for c in cols])

    atomic_write(out / "results.csv", write)
    write_text(out / "results.md", results_markdown(plan, rows))
    if not plots:
        return
    base = [r for r in rows if r["sweep"] == BASE]
    for m in METRICS:
        plot_bars(base, m, out / f"bars_{m}.png")
    for s in plan.sweeps:
        sw = [r for r in rows if r["sweep"] == s.name]
        if sw:
            plot_sweep(sw, s, out / f"sweep_{s.name}.png")


def _fmt(x: float, digits: int = 3) -> str:
    if not math.isfinite(x):
        return "n/a" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if 1e3 <= abs(x) < 1e6:
        return f"{x:.0f}"
    return f"{x:.{digits}g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.2e}"


def _ci(r: dict[str, Any], m: str, scale: float = 1.0) -> str:
    mean, lo, hi = (r[f"{m}_{p}"] * scale for p in ("mean", "ci_low", "ci_high"))
    if not math.isfinite(mean):
        return "n/a"
    half = (hi - lo) / 2 if math.isfinite(hi) and math.isfinite(lo) else math.nan
    if not half > 1e-12 * max(1.0, abs(mean)):  # identical values up to rounding
        return _fmt(mean)
    return f"{_fmt(mean)} ± {_fmt(half, 2)}"


def _md_table(header: list[str], body: list[list[str]]) -> str:
    return "\n".join(markdown_table(header, body))


def _metric_cells(r: dict[str, Any], metrics: Sequence[str]) -> list[str]:
    return [_ci(r, m, 1e6 if m == "wall_time_per_step" else 1.0) for m in metrics]


def _seeds_text(seeds: list[int]) -> str:
    if seeds == list(range(seeds[0], seeds[0] + len(seeds))) and len(seeds) > 2:
        return f"{seeds[0]}..{seeds[-1]}"
    return ", ".join(map(str, seeds))


def results_markdown(plan: Plan, rows: list[dict[str, Any]]) -> str:
    c = plan.config
    base = [r for r in rows if r["sweep"] == BASE]
    parts = [
        "# visform benchmark",
        "",
        f"visform {c['version']}; {len(plan.seeds)} episodes per cell (seeds "
        f"{_seeds_text(plan.seeds)}, the same for every cell); scenarios: "
        f"{', '.join(plan.scenarios)}; policies: {', '.join(c['policies'])}"
        + (f"; overrides: {', '.join(c['sets'])}" if c["sets"] else "")
        + ".",
        "",
        "Each entry is the mean over episodes ± the half-width of its Student-t 95% confidence "
        "interval. `sensing`: where the scenario's collision rows get positions "
        "(`ground_truth`, `range`: the range sensor, or `off`: no collision rows); "
        "`violations`: fraction of steps with a leader out of the image (h < 0); "
        "`min h`: the smallest barrier value (eq. 12); `final err`/`rms err`: the largest "
        "|formation error| at the end / its RMS over the episode; `t form`: time after which "
        "the error stays below 0.2 m, over the episodes that reached formation (`reached`: "
        "their fraction); `interv.`: fraction of follower steps the shield changed the input; "
        "`correction`: mean ||u_safe - u_nominal||; `infeasible`: QP steps relaxed by slack; "
        "`coasting`/`lost`: follower steps whose leader rows rest on dead reckoning / with a "
        "leader that gave no row; `out of contract`: steps whose innovation left the "
        "shield's contract; `contract viol.`: feasible steps within the contract that still "
        "ended with a leader out of the image (the contract promises 0); `in contract`: the "
        "share of follower-steps within the contract (docs/contract.md), steps lost to "
        "occlusion set aside (nan without the shield); `occluded`: leader-steps another "
        "robot's body hid (lost to occlusion); "
        "`µs/step`: wall time per environment step and copy. All columns are deterministic "
        "given the seeds except `µs/step` (wall time, which varies with the machine and its "
        "load; it is excluded when runs are compared for determinism).",
    ]
    if plan.notes:
        parts += ["", "Notes: " + "; ".join(plan.notes) + "."]
    parts += ["", "## Base scenarios", ""]
    parts.append(
        _md_table(
            ["scenario", "policy", "sensing", *(SHORT[m] for m in METRICS)],
            [[r["scenario"], r["policy"], plan.sensing.get(r["scenario"], "n/a"),
              *_metric_cells(r, METRICS)] for r in base],
        )
    )
    parts += ["", "## Summary", "", *summary_lines(plan, base)]
    parts += ["", "## Transfer", "", transfer_paragraph(plan, base)]
    sweep_metrics = (
        "violation_fraction",
        "min_barrier",
        "final_formation_error",
        "rms_formation_error",
        "formation_reached",
        "intervention_rate",
    )
    for s in plan.sweeps:
        sw = [r for r in rows if r["sweep"] == s.name]
        if not sw:
            continue
        parts += [
            "",
            f"## Sweep: {s.name} (`{s.field}`, {s.label or s.field}) on {plan.sweep_scenario}",
            "",
            _md_table(
                ["policy", s.field, *(SHORT[m] for m in sweep_metrics)],
                [
                    [r["policy"], _csv_value(r["value"]), *_metric_cells(r, sweep_metrics)]
                    for r in sw
                ],
            ),
        ]
        if s.name == "calibration":
            parts += ["", calibration_paragraph(sw)]
    return "\n".join(parts) + "\n"


def _mean(r: dict[str, Any], m: str) -> float:
    return float(r[f"{m}_mean"])


def summary_lines(plan: Plan, base: list[dict[str, Any]]) -> list[str]:
    """Per scenario: the policy with the fewest violations (ties by final formation error),
    its cost, and the worst view keeper; computed from the table."""
    lines = []
    for s in plan.scenarios:
        rs = [r for r in base if r["scenario"] == s]
        if not rs:
            continue

        def rank(r):
            v, e = _mean(r, "violation_fraction"), _mean(r, "final_formation_error")
            return (v if math.isfinite(v) else math.inf, e if math.isfinite(e) else math.inf)

        ranked = sorted(rs, key=rank)
        best, worst = ranked[0], ranked[-1]
        walls = [_mean(r, "wall_time_per_step") for r in rs]
        cheapest = rs[int(np.argmin(walls))]
        ratio = _mean(best, "wall_time_per_step") / max(min(walls), 1e-12)
        line = (
            f"- **{s}**: best is **{best['policy']}**: violations "
            f"{_ci(best, 'violation_fraction')}, final formation error "
            f"{_ci(best, 'final_formation_error')} m, formation reached in "
            f"{_mean(best, 'formation_reached'):.0%} of episodes; cost: shield intervention "
            f"rate {_fmt(_mean(best, 'intervention_rate'))}, mean correction "
            f"{_fmt(_mean(best, 'mean_correction'))}, "
            f"{_fmt(_mean(best, 'wall_time_per_step') * 1e6)} µs per step "
            f"({ratio:.1f}x {cheapest['policy']}, the cheapest)."
        )
        if worst is not best:
            line += (
                f" Worst: {worst['policy']} (violations {_ci(worst, 'violation_fraction')}, "
                f"final error {_ci(worst, 'final_formation_error')} m)."
            )
        lines.append(line)
    return lines


def transfer_paragraph(plan: Plan, base: list[dict[str, Any]]) -> str:
    """Each learned policy on its training scenario vs the other scenarios."""
    learned = [p for p in plan.policies if p.kind == "model"]
    if not learned:
        return (
            "No learned policy is in this benchmark (not selected or not available), so there "
            "is no transfer comparison."
        )
    text = [
        "A PPO policy trained on one formation runs unchanged on every other (all followers "
        "share one observation space). Violations / final formation error, on the training "
        "scenario vs the others:",
        "",
    ]
    for p in learned:
        rs = {r["scenario"]: r for r in base if r["policy"] == p.name}
        cell = {
            s: (_mean(r, "violation_fraction"), _mean(r, "final_formation_error"))
            for s, r in rs.items()
        }
        trained = p.trained_on or "an unknown scenario"
        if p.trained_on in cell:
            v0, e0 = cell[p.trained_on]
            others = {s: ve for s, ve in cell.items() if s != p.trained_on}
            line = f"- **{p.name}** (trained on {trained}): {_fmt(v0)} / {_fmt(e0)} m there"
            if others:
                vs = [ve[0] for ve in others.values()]
                es = [ve[1] for ve in others.values()]
                mv, me = float(np.nanmean(vs)), float(np.nanmean(es))
                line += "; elsewhere " + ", ".join(
                    f"{s} {_fmt(v)} / {_fmt(e)} m" for s, (v, e) in others.items()
                )
                rel = (
                    "more"
                    if mv > v0 + VIEW_TOLERANCE
                    else ("fewer" if mv < v0 - VIEW_TOLERANCE else "about as many")
                )
                ratio = f"{me / e0:.1f}x" if e0 > 0 and math.isfinite(me) else "n/a"
                line += (
                    f" (mean {_fmt(mv)} / {_fmt(me)} m: {rel} violations off its training "
                    f"scenario, formation error {ratio} that on it)."
                )
            else:
                line += "; no other scenario was benchmarked."
        else:
            line = (
                f"- **{p.name}** (trained on {trained}, not in this benchmark): "
                + ", ".join(f"{s} {_fmt(v)} / {_fmt(e)} m" for s, (v, e) in cell.items())
                + "."
            )
        text.append(line)
    return "\n".join(text)


def calibration_paragraph(rows: list[dict[str, Any]]) -> str:
    """What the focal-length sweep measured, per policy, from the numbers: whether the leaders
    stayed in view and whether the formation was still reached (final error below
    ``FORMATION_THRESHOLD``) at each focal_scale."""
    from visform.baselines.rollout import FORMATION_THRESHOLD as thr

    by_policy: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_policy.setdefault(r["policy"], []).append(r)
    lines = [
        "The paper claims image-based control is robust to calibration errors. Here the "
        "follower assumes a focal length `focal_scale` times the true one: the image is "
        "unchanged, only what the follower reconstructs from it (e.g. distance from the "
        "feature's apparent height) is off. Measured (mean violation fraction; mean final "
        "formation error):",
        "",
    ]
    view_ok, form_ok = [], []
    for p, rs in by_policy.items():
        rs = sorted(rs, key=lambda r: float(r["value"]))
        vals = [float(r["value"]) for r in rs]
        i_ref = int(np.argmin([abs(v - 1.0) for v in vals]))
        ref = vals[i_ref]
        v = [_mean(r, "violation_fraction") for r in rs]
        e = [_mean(r, "final_formation_error") for r in rs]
        i_v = int(np.nanargmax(v)) if not all(math.isnan(x) for x in v) else i_ref
        i_e = int(np.nanargmax(e)) if not all(math.isnan(x) for x in e) else i_ref
        v_ref, v_max = v[i_ref], v[i_v]
        if v_max <= VIEW_TOLERANCE:
            view = f"kept its leaders in view at every focal_scale (violations <= {_fmt(v_max)})"
            view_ok.append(p)
        elif v_max - v_ref <= VIEW_TOLERANCE:
            view = (
                f"violated about as often as when calibrated ({_fmt(v_ref)} at {_fmt(ref)}, "
                f"at most {_fmt(v_max)})"
            )
        else:
            view = (
                f"violated more when miscalibrated ({_fmt(v_ref)} at {_fmt(ref)}, "
                f"{_fmt(v_max)} at {_fmt(vals[i_v])})"
            )
        held = [s for s, x in zip(vals, e, strict=True) if x < thr]
        if len(held) == len(vals):
            form = f"its final formation error stayed below {thr} m at every focal_scale"
            form_ok.append(p)
        elif held:
            form = (
                f"its final formation error was below {thr} m only at focal_scale "
                f"{', '.join(_fmt(s) for s in held)}"
            )
        else:
            form = f"its final formation error was never below {thr} m"
        errors = ", ".join(f"{_fmt(x)} m at {_fmt(s)}" for s, x in zip(vals, e, strict=True))
        lines.append(
            f"- **{p}** {view}; {form} ({errors}; worst {_fmt(e[i_e])} m at "
            f"{_fmt(vals[i_e])} vs {_fmt(e[i_ref])} m at {_fmt(ref)})."
        )
    lines += [
        "",
        "So, in this benchmark, view keeping was robust to the calibration error for "
        + (", ".join(view_ok) if view_ok else "no policy")
        + f"; formation accuracy (final error < {thr} m at every focal_scale) for "
        + (", ".join(form_ok) if form_ok else "no policy")
        + ".",
    ]
    return "\n".join(lines)


def read_results(path: str | Path) -> list[dict[str, str]]:
    """``results.csv`` as a list of string dicts (for comparisons and tests)."""
    with Path(path).open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))
