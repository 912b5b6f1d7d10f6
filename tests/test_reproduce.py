"""``visform reproduce``: the paper's Figs. 2-6 and REPRODUCTION.md, whose claims must be the
numbers measured in the same run (summary.json), not just text."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from visform.baselines.analysis import fmt_intervals, negative_intervals
from visform.baselines.rollout import Recording
from visform.cli import app
from visform_env.scenario import load_scenario

FIGURES = [
    "fig2_nominal_trajectory.png",
    "fig3_cbf_trajectory.png",
    "fig4a_nominal_barrier.png",
    "fig4b_cbf_barrier.png",
    "fig5_triangle_trajectory.png",
    "fig6a_triangle_barrier.png",
    "fig6b_triangle_formation_error.png",
    "ablation_continuous_barrier.png",
]
SHIELDED_DISCRETE = [
    "single_cbf",
    "triangle_cbf",
    "single_cbf_feedforward",
    "triangle_cbf_feedforward",
]
RUNS = [
    "single_nominal",
    "single_cbf",
    "triangle_cbf",
    "triangle_nominal",
    "single_cbf_continuous",
    "triangle_cbf_continuous",
    "single_cbf_feedforward",
    "triangle_cbf_feedforward",
]


def _strict(text: str):
    def reject(name):
        raise ValueError(name)

    return json.loads(text, parse_constant=reject)


@pytest.mark.slow
def test_reproduce_writes_figures_and_a_truthful_report(tmp_path):
    out = tmp_path / "repro"
    res = CliRunner().invoke(app, ["reproduce", "--out", str(out)])
    assert res.exit_code == 0, res.output
    for name in FIGURES:
        with Image.open(out / name) as im:
            assert im.format == "PNG" and im.size[0] > 300, name
    summary = _strict((out / "summary.json").read_text())
    assert list(summary) == RUNS
    for run in RUNS:
        per_run = _strict((out / run / "metrics.json").read_text())
        assert per_run == summary[run]
        assert (out / run / "timeseries.csv").is_file()
        assert run in res.stdout

    # the shielded runs keep h >= 0 at every step with every QP feasible: measured
    for run in SHIELDED_DISCRETE:
        m = summary[run]
        assert m["min_barrier"] >= 0, run
        assert m["violation_fraction"] == 0 and m["infeasible_steps"] == 0, run
        assert m["shield_interventions"] > 0, run
    # the nominal controller alone loses the leader (Figs. 2, 4a)
    for run in ("single_nominal", "triangle_nominal"):
        assert summary[run]["min_barrier"] < 0 and summary[run]["shield_interventions"] == 0
    # eq. (13) as written violates on the triangle (the reason for the discrete condition)
    assert summary["triangle_cbf_continuous"]["min_barrier"] < 0

    report = (out / "REPRODUCTION.md").read_text()
    cbf = summary["single_cbf"]
    row = next(line for line in report.splitlines() if "h stays >= 0 throughout" in line)
    assert f"min h = {cbf['min_barrier']:.4f}" in row
    assert f"violation fraction {cbf['violation_fraction']:.3f}" in row
    assert f"{cbf['infeasible_steps']} infeasible QPs" in row
    assert row.rstrip().endswith("| reproduced |")

    # the triangle row's per-edge minima are those of triangle_cbf's timeseries
    ts = np.genfromtxt(out / "triangle_cbf" / "timeseries.csv", delimiter=",", names=True)
    tri_row = next(line for line in report.splitlines() if "both of R3's constraints" in line)
    for edge in ("R3_R1", "R3_R2"):
        h = ts[f"barrier_{edge}"]
        assert h.min() >= 0
        label = edge.replace("_", "->")
        got = float(re.search(re.escape(label) + r": (-?[0-9.]+)", tri_row).group(1))
        assert got == pytest.approx(h.min(), abs=6e-5)
    assert tri_row.rstrip().endswith("| reproduced |")
    assert summary["triangle_cbf"]["min_barrier"] == pytest.approx(
        min(ts["barrier_R2_R1"].min(), ts["barrier_R3_R1"].min(), ts["barrier_R3_R2"].min()),
        abs=1e-5,
    )

    # the "All runs" table is summary.json
    for run in RUNS:
        m = summary[run]
        line = next(ln for ln in report.splitlines() if ln.startswith(f"| {run} |"))
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert float(cells[1]) == pytest.approx(m["min_barrier"], rel=1e-3, abs=1e-4)
        assert float(cells[2]) == pytest.approx(m["violation_fraction"], abs=6e-4)
        assert float(cells[3]) == pytest.approx(m["final_formation_error"], abs=6e-4)
        assert int(cells[5]) == m["shield_interventions"]

    # every figure the report embeds exists
    for name in re.findall(r"\]\(([^)]+\.png)\)", report):
        assert (out / name).is_file(), name


@pytest.mark.slow
def test_reproduce_twice_gives_the_same_bytes(tmp_path):
    """Rerunning the README's main command leaves a checkout clean: every file but the
    untracked wall-time file is byte-identical between two runs, figures included."""
    from visform.baselines.reproduce import TIMING_FILE, reproduce

    a, b = tmp_path / "a", tmp_path / "b"
    reproduce(a)
    reproduce(b)
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b
    assert any(f.suffix == ".png" for f in files_a)
    differing = [str(f) for f in files_a if (a / f).read_bytes() != (b / f).read_bytes()]
    assert set(differing) <= {TIMING_FILE}
    # the wall times live there and nowhere else
    timing = _strict((a / TIMING_FILE).read_text())
    assert set(RUNS) <= set(timing)  # and the runs behind the explanations (analysis/)
    assert all(t["wall_time"] > 0 and t["wall_time_per_step"] > 0 for t in timing.values())
    per_run = [a / run / "metrics.json" for run in RUNS] + sorted(a.glob("analysis/*/metrics.json"))
    assert len(per_run) == len(timing)
    for path in per_run:
        assert "wall_time_per_step" not in _strict(path.read_text()), path
    # the repository keeps the timing file out of git (regenerating docs/ leaves it clean)
    from pathlib import Path

    gitignore = (Path(__file__).resolve().parents[1] / ".gitignore").read_text().splitlines()
    assert f"/docs/reproduction/{TIMING_FILE}" in gitignore


def test_negative_intervals():
    cfg = load_scenario("paper_single")
    T = 6
    h = np.array([0.5, -0.1, -0.2, 0.3, 0.1, -0.4, -0.1])
    rec = Recording(
        config=cfg,
        seeds=[0],
        shielded=False,
        t=np.arange(T + 1) * 0.5,
        poses=np.zeros((T + 1, 1, 2, 3)),
        pixel=np.zeros((T + 1, 1, 1, 2, 2)),
        seen=np.zeros((T + 1, 1, 1, 2), bool),
        barrier=np.stack([h, np.zeros(T + 1)], -1)[:, None, None, :],
        formation_error=np.zeros((T + 1, 1, 1, 2)),
        visible=np.zeros((T + 1, 1, 1, 2), bool),
        u_nominal=np.zeros((T, 1, 1, 2)),
        u_safe=np.zeros((T, 1, 1, 2)),
        delta=np.zeros((T, 1, 1)),
        status=np.zeros((T, 1, 1), np.int8),
        slack=np.zeros((T, 1, 1, 2)),
        reward=np.zeros((T, 1, 1)),
        length=np.array([T]),
        wall_time=0.0,
        slot_mask=np.array([[True, False]]),
    )
    iv = negative_intervals(rec, 0, 0)
    assert iv == [(0.5, 1.5), (2.5, 3.0)]
    assert fmt_intervals(iv) == "0.50-1.50 s, 2.50-3.00 s"
    assert fmt_intervals([]) == "none"
