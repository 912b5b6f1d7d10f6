"""A sweep's outputs: ``sweep.csv``, ``sweep.md`` and ``sweep.png`` from its trials' records
(``visform.train.sweep.run`` plans and runs the trials).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from visform.train.ppo import EVAL_METRICS
from visform_env.io import atomic_write, save_figure, write_text
from visform_env.palette import SWEEP_MEAN, SWEEP_SEED, SWEEP_ZERO
from visform_env.tables import markdown_table

if TYPE_CHECKING:
    from visform.train.sweep.run import SweepPlan, Trial

RUN_METRICS = ("num_timesteps", "train_violations", "wall_time_s", "steps_per_second")


#: What a trial's record says of how it ended.
FINISHED, STOPPED = "finished", "stopped"


def trial_record(trial: Trial, result: dict[str, Any], status: str) -> dict[str, Any]:
    """The driver's record of a completed trial (``out/trials/<key>.json``) from its last
    result: the evaluation metrics and the run's (NaN where a trial stopped early has none);
    ``restored_at`` the step a Tune trial last continued from (0: never restored); under PBT
    ``hp`` the hyper-parameters it ended with and ``lineage`` the trial whose checkpoint (and
    planned configuration) it last continued."""
    step = int(result["num_timesteps"])
    wall = float(result.get("wall_time_s", result.get("time_total_s", math.nan)))
    return {
        "key": trial.key,
        "params": [list(p) for p in trial.params],
        "seed": trial.seed,
        "train": trial.config.to_dict(),
        "eval": {k: result[k] for k in EVAL_METRICS},
        "num_timesteps": step,
        "train_violations": result.get("train_violations", math.nan),
        "wall_time_s": wall,
        "steps_per_second": result.get("steps_per_second", step / wall if wall else math.nan),
        "status": status,
        "restored_at": int(result.get("restored_at", 0)),
        **({"hp": dict(result["hp"]), "lineage": result["lineage"]} if "hp" in result else {}),
    }


def csv_columns(plan: SweepPlan) -> list[str]:
    return ["trial", *(a.name for a in plan.axes), "seed", *EVAL_METRICS, *RUN_METRICS, "status"]


def trial_row(plan: SweepPlan, rec: dict[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {"trial": rec["key"]}
    row.update({name: value for name, value in rec["params"]})
    row["seed"] = rec["seed"]
    row.update({k: _num(rec["eval"][k]) for k in EVAL_METRICS})
    row.update({k: _num(rec[k]) if k != "num_timesteps" else rec[k] for k in RUN_METRICS})
    # "stopped": an early-stopping scheduler (ASHA) ended it at its last evaluation
    row["status"] = rec.get("status", "finished")
    return row


def _num(x: Any) -> float:
    """Undo ``write_json``'s encoding of non-finite floats."""
    return math.nan if x is None else float(x)


def _label(row: dict[str, Any], plan: SweepPlan) -> str:
    return ", ".join(f"{a.name}={_text(row[a.name])}" for a in plan.axes)


def _text(v: Any) -> str:
    if isinstance(v, list | tuple):
        return "[" + ",".join(map(str, v)) + "]"
    return str(v)


def _points(plan: SweepPlan, rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Rows grouped by grid point (over seeds), in grid order."""
    out: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault(_label(r, plan), []).append(r)
    return out


def sweep_markdown(plan: SweepPlan, rows: list[dict[str, Any]]) -> str:
    base = plan.spec.base
    lines = [
        "# Sweep",
        "",
        f"Trainer: `visform.train.ppo` on `{base.scenario}`, {base.timesteps} steps per trial, "
        f"shield {'on' if base.shield else 'off'}; seeds {list(plan.spec.seeds)}; final "
        f"evaluation on {base.eval_episodes} held-out episodes (seeds from {base.eval_seed}). "
        "Each value: the mean over seeds, with the lowest and highest seed in brackets.",
        "",
    ]
    stopped = [r for r in rows if r.get("status") == "stopped"]
    if stopped:
        lines[-1:-1] = [
            f"{len(stopped)} of {len(rows)} trials were stopped early by the scheduler; "
            "theirs is the last evaluation they reached (num_timesteps in sweep.csv)."
        ]
    header = ["grid point", "final err (m)", "rms err (m)", "min h", "violations", "interv.",
              "return", "wall (s)"]  # fmt: skip
    metrics = ["final_formation_error", "rms_formation_error", "min_barrier",
               "violation_fraction", "intervention_rate", "return", "wall_time_s"]  # fmt: skip
    body = []
    for label, group in _points(plan, rows).items():
        cells = [label]
        for m in metrics:
            xs = [float(r[m]) for r in group]
            mean = sum(xs) / len(xs)
            cells.append(
                f"{mean:.4g}" if len(xs) == 1 else f"{mean:.4g} [{min(xs):.4g}, {max(xs):.4g}]"
            )
        body.append(cells)
    lines += markdown_table(header, body)
    return "\n".join(lines) + "\n"


def plot_sweep(plan: SweepPlan, rows: list[dict[str, Any]], path: Path) -> Path:
    """Final formation error and minimum barrier per grid point: one dot per seed, a bar for
    the mean."""
    from matplotlib.figure import Figure

    points = _points(plan, rows)
    fig = Figure(figsize=(max(6.0, 1.2 + 0.9 * len(points)), 6.0))
    panels = (("final_formation_error", "final formation error (m)"), ("min_barrier", "min h"))
    for k, (m, title) in enumerate(panels):
        ax = fig.add_subplot(2, 1, k + 1)
        for i, group in enumerate(points.values()):
            ys = [float(r[m]) for r in group]
            ax.bar(i, sum(ys) / len(ys), color=SWEEP_MEAN, width=0.6)
            ax.plot([i] * len(ys), ys, "o", color=SWEEP_SEED, ms=4)
        ax.set_ylabel(title)
        ax.set_xticks(range(len(points)))
        ax.set_xticklabels(list(points) if k == 1 else [], rotation=20, ha="right", fontsize=8)
        if m == "min_barrier":
            ax.axhline(0.0, color=SWEEP_ZERO, lw=0.8)
    fig.tight_layout()
    return save_figure(fig, path)


def write_outputs(plan: SweepPlan, rows: list[dict[str, Any]], out: Path) -> None:
    cols = csv_columns(plan)

    def write(fh) -> None:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in rows:
            w.writerow([_text(r[c]) if not isinstance(r[c], float) else repr(r[c]) for c in cols])

    atomic_write(out / "sweep.csv", write)
    write_text(out / "sweep.md", sweep_markdown(plan, rows))
    plot_sweep(plan, rows, out / "sweep.png")
