"""The benchmark's figures: grouped bars per metric and one line plot per sweep, each policy in
its ``visform_env.palette`` series colour."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from train.benchmark.plan import _SHORT, Sweep, _unique
from visform_env.io import save_figure
from visform_env.palette import series_colors


def plot_bars(base: list[dict[str, Any]], metric: str, path: Path) -> Path:
    """Grouped bars: one group per scenario, one bar per policy, 95% CI whiskers."""
    from matplotlib.figure import Figure

    scenarios = _unique([r["scenario"] for r in base])
    policies = _unique([r["policy"] for r in base])
    colors = series_colors(policies)
    scale = 1e6 if metric == "wall_time_per_step" else 1.0
    fig = Figure(figsize=(max(6.0, 1.0 + 0.35 * len(scenarios) * len(policies)), 4.2))
    ax = fig.add_subplot()
    width = 0.8 / max(1, len(policies))
    for j, p in enumerate(policies):
        xs, ys, lo, hi = [], [], [], []
        for i, s in enumerate(scenarios):
            r = next((r for r in base if r["scenario"] == s and r["policy"] == p), None)
            if r is None or not math.isfinite(r[f"{metric}_mean"]):
                continue
            m = r[f"{metric}_mean"] * scale
            low, high = r[f"{metric}_ci_low"] * scale, r[f"{metric}_ci_high"] * scale
            xs.append(i - 0.4 + width * (j + 0.5))
            ys.append(m)
            lo.append(max(0.0, m - low) if math.isfinite(low) else 0.0)
            hi.append(max(0.0, high - m) if math.isfinite(high) else 0.0)
        if xs:
            ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, color=colors[p], label=p)
    ax.set_xticks(range(len(scenarios)))
    ax.set_xticklabels(scenarios, rotation=20, ha="right")
    ax.set_ylabel(_SHORT[metric] if metric == "wall_time_per_step" else metric)
    ax.set_title(f"{metric} (mean, 95% CI)")
    ax.axhline(0.0, color="black", lw=0.6)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_sweep(rows: list[dict[str, Any]], sweep: Sweep, path: Path) -> Path:
    """violation_fraction and final_formation_error vs the swept value, one line per policy
    with its 95% CI band."""
    from matplotlib.figure import Figure

    policies = _unique([r["policy"] for r in rows])
    colors = series_colors(policies)
    fig = Figure(figsize=(10.0, 4.0))
    axes = fig.subplots(1, 2)
    for ax, metric in zip(axes, ("violation_fraction", "final_formation_error"), strict=True):
        for p in policies:
            rs = sorted((r for r in rows if r["policy"] == p), key=lambda r: float(r["value"]))
            x = np.array([float(r["value"]) for r in rs])
            y = np.array([r[f"{metric}_mean"] for r in rs])
            lo = np.array([r[f"{metric}_ci_low"] for r in rs])
            hi = np.array([r[f"{metric}_ci_high"] for r in rs])
            ax.plot(x, y, marker="o", color=colors[p], label=p)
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
