"""The training curve of a run: held-out evaluation metrics against environment steps."""

from __future__ import annotations

import csv
from pathlib import Path

from matplotlib.figure import Figure

from visform_env.io import save_figure


def read_eval(run: str | Path) -> dict[str, list[float]]:
    """``eval.csv`` of a run as columns."""
    with (Path(run) / "eval.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    return {k: [float(r[k]) for r in rows] for k in (rows[0] if rows else {})}


def plot_training_curve(run: str | Path, path: str | Path, title: str = "") -> Path:
    """Final and RMS formation error, and the shield's intervention rate, per evaluation."""
    cols = read_eval(run)
    steps = [s / 1e6 for s in cols["num_timesteps"]]
    fig = Figure(figsize=(6.4, 3.4))
    ax = fig.add_subplot()
    ax.plot(steps, cols["final_formation_error"], marker="o", ms=3, label="final error (m)")
    ax.plot(steps, cols["rms_formation_error"], marker="o", ms=3, label="RMS error (m)")
    ax.set_yscale("log")
    ax.set_xlabel("environment steps (millions)")
    ax.set_ylabel("formation error (m), held-out seeds")
    ax.grid(alpha=0.3, which="both")
    ax2 = ax.twinx()
    ax2.plot(steps, cols["intervention_rate"], color="0.5", ls="--", label="shield interventions")
    ax2.set_ylim(0, 1)
    ax2.set_ylabel("intervention rate")
    lines = ax.get_lines() + ax2.get_lines()
    ax.legend(lines, [ln.get_label() for ln in lines], fontsize=8, loc="upper right")
    ax.set_title(title or f"training curve: {Path(run).name}")
    fig.tight_layout()
    return save_figure(fig, path)
