"""The benchmark's figures read off their data: every scenario's bars on a scale of their own,
and sweep lines on the same values told apart."""

from __future__ import annotations

import math

import pytest

import visform.train.benchmark.plots as plots
from visform.train.benchmark.plan import Sweep


@pytest.fixture
def captured(monkeypatch, tmp_path):
    figs = []

    def keep(fig, path):
        figs.append(fig)
        return path

    monkeypatch.setattr(plots, "save_figure", keep)
    return figs


def _row(scenario, policy, mean, **extra):
    return {
        "scenario": scenario,
        "policy": policy,
        "final_formation_error_mean": mean,
        "final_formation_error_ci_low": mean * 0.9,
        "final_formation_error_ci_high": mean * 1.1,
        **extra,
    }


def test_bars_give_each_scenario_its_own_scale(captured, tmp_path):
    base = [
        _row("paper_single", "nominal", 0.01),
        _row("paper_single", "cbf", 0.02),
        _row("wedge10", "nominal", 20.0),
        _row("wedge10", "cbf", math.nan),  # a missing value leaves a gap, no error
    ]
    plots.plot_bars(base, "final_formation_error", tmp_path / "b.png")
    (fig,) = captured
    visible = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in visible] == ["paper_single", "wedge10"]
    single, wedge = visible
    # paper_single's tallest bar (with its CI) fills most of its own panel
    assert 0.022 <= single.get_ylim()[1] < 0.03
    assert wedge.get_ylim()[1] >= 22.0
    assert [len(ax.patches) for ax in visible] == [2, 1]
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["nominal", "cbf"]


def test_sweep_lines_on_the_same_values_differ_in_marker_and_size(captured, tmp_path):
    rows = []
    for p in ("cbf", "random+shield", "ppo+shield"):
        for v in (0.8, 1.0):
            rows.append(
                {
                    "policy": p,
                    "value": v,
                    **{
                        f"{m}_{k}": 0.0
                        for m in ("violation_fraction", "final_formation_error")
                        for k in ("mean", "ci_low", "ci_high")
                    },  # fmt: skip
                }
            )
    sweep = Sweep("calibration", "noise.focal_scale", (0.8, 1.0), "assumed / true")
    plots.plot_sweep(rows, sweep, tmp_path / "s.png")
    (fig,) = captured
    lines = fig.axes[0].get_lines()
    assert len({ln.get_marker() for ln in lines}) == 3
    assert len({ln.get_markersize() for ln in lines}) == 3
    assert all(ln.get_markerfacecolor() == "none" for ln in lines)  # hollow: nested marks show
