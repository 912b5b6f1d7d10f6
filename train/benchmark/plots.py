"""The benchmark's figures: grouped bars per metric and one line plot per sweep, each policy in
its ``visform_env.palette`` series colour."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from visform.train.benchmark.plan import SHORT, Sweep, unique
from visform_env.io import save_figure
from visform_env.palette import series_colors


def plot_bars(base: list[dict[str, Any]], metric: str, path: Path) -> Path:
    """One panel per scenario, each on its own y scale, one bar per policy with its 95% CI
    whiskers: on a shared linear axis one scenario's large values flattened the others' bars
    (``paper_single``'s errors are a hundredth of ``wedge10``'s)."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    scenarios = unique([r["scenario"] for r in base])
    policies = unique([r["policy"] for r in base])
    colors = series_colors(policies)
    scale = 1e6 if metric == "wall_time_per_step" else 1.0
    cols = min(3, max(1, len(scenarios)))
    rows = math.ceil(len(scenarios) / cols)
    fig = Figure(figsize=(max(6.0, 0.32 * len(policies) * cols + 1.2 * cols), 2.3 * rows + 1.0))
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    for ax, s in zip(axes, scenarios, strict=False):
        for j, p in enumerate(policies):
            r = next((r for r in base if r["scenario"] == s and r["policy"] == p), None)
            if r is None or not math.isfinite(r[f"{metric}_mean"]):
                continue
            m = r[f"{metric}_mean"] * scale
            low, high = r[f"{metric}_ci_low"] * scale, r[f"{metric}_ci_high"] * scale
            err = [
                [max(0.0, m - low) if math.isfinite(low) else 0.0],
                [max(0.0, high - m) if math.isfinite(high) else 0.0],
            ]
            ax.bar(j, m, 0.8, yerr=err, capsize=2, color=colors[p])
        ax.set_title(s, fontsize=9)
        ax.set_xticks([])
        ax.axhline(0.0, color="black", lw=0.6)
        ax.grid(axis="y", alpha=0.3)
        ax.tick_params(axis="y", labelsize=7)
    for ax in axes[len(scenarios) :]:
        ax.set_visible(False)
    label = SHORT[metric] if metric == "wall_time_per_step" else metric
    fig.supylabel(label, fontsize=9)
    fig.suptitle(f"{metric} (mean, 95% CI; each scenario on its own scale)", fontsize=10)
    fig.legend(
        [Patch(color=colors[p]) for p in policies],
        policies,
        loc="lower center",
        ncol=min(len(policies), 7),
        fontsize=7,
        frameon=False,
    )
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return save_figure(fig, path)


#: Sweep lines' markers, largest first and hollow, so policies on the same values (three
#: shielded policies all at zero violations) show as nested marks instead of one line.
_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")


def plot_sweep(rows: list[dict[str, Any]], sweep: Sweep, path: Path) -> Path:
    """violation_fraction and final_formation_error vs the swept value, one line per policy
    with its 95% CI band."""
    from matplotlib.figure import Figure

    policies = unique([r["policy"] for r in rows])
    colors = series_colors(policies)
    fig = Figure(figsize=(10.0, 4.0))
    axes = fig.subplots(1, 2)
    for ax, metric in zip(axes, ("violation_fraction", "final_formation_error"), strict=True):
        for j, p in enumerate(policies):
            rs = sorted((r for r in rows if r["policy"] == p), key=lambda r: float(r["value"]))
            x = np.array([float(r["value"]) for r in rs])
            y = np.array([r[f"{metric}_mean"] for r in rs])
            lo = np.array([r[f"{metric}_ci_low"] for r in rs])
            hi = np.array([r[f"{metric}_ci_high"] for r in rs])
            ax.plot(
                x,
                y,
                marker=_MARKERS[j % len(_MARKERS)],
                ms=max(3.0, 10.0 - 2.0 * j),
                mfc="none",
                mew=1.4,
                lw=1.2,
                ls=("-", "--", "-.", ":")[j % 4],
                color=colors[p],
                label=p,
            )
            ok = np.isfinite(lo) & np.isfinite(hi)
            if ok.any():
                ax.fill_between(x[ok], lo[ok], hi[ok], color=colors[p], alpha=0.2, lw=0)
        ax.set_xlabel(f"{sweep.field}: {sweep.label}" if sweep.label else sweep.field)
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"sweep {sweep.name} (mean, 95% CI)")
    fig.tight_layout()
    return save_figure(fig, path)
