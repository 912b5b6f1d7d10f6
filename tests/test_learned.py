"""`visform learned`: methods trained as sweeps on the distribution, benchmarked as seed groups
(tiny runs only: a few hundred steps, two seeds, one scenario), resume, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from visform.train.learned import (
    DEFAULT_METHODS,
    METHODS,
    LearnedError,
    LearnedSpec,
    run_learned,
    sweep_specs,
)

#: a few hundred steps on 2 formation sizes, 16-step episodes
TINY_HP = (
    "groups=2", "copies=1", "n_steps=16", "batch_size=176", "n_epochs=1", "eval_every=0",
    "eval_episodes=1", "checkpoint_every=0",
)  # fmt: skip
TINY = LearnedSpec(
    methods=("ppo", "lagrangian_shield"),
    seeds=(0, 1),
    timesteps=300,
    hp=TINY_HP,
    sets=("episode.max_cycles=16",),
    scenarios=("paper_single",),
    heldout=None,
    episodes=2,
    references=("cbf",),
)


@pytest.fixture(scope="module")
def done(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("learned")
    run_learned(TINY, root / "runs", root / "out", progress=False)
    return root


def test_every_method_is_a_valid_sweep_on_the_distribution():
    specs = sweep_specs(LearnedSpec(hp=TINY_HP))
    assert list(specs) == list(DEFAULT_METHODS) and set(DEFAULT_METHODS) < set(METHODS)
    for m, sw in specs.items():
        assert sw.seeds == (0, 1, 2, 3, 4)
        assert sw.base.scenario.endswith("generalist.toml") and sw.base.timesteps == 300_000
        assert sw.grid == METHODS[m].grid


@pytest.mark.training
def test_tiny_run_trains_benchmarks_and_writes_the_table(done):
    out = done / "out"
    result = json.loads((out / "learned.json").read_text())
    tr = result["training"]
    assert [s["seed"] for s in tr["ppo"]["seeds"]] == [0, 1]
    assert all(s["timesteps"] >= 300 for t in tr.values() for s in t["seeds"])
    # behind the shield no leader leaves the image in training: nothing for lambda to price
    assert all(s["train_cost_rate"] == 0 for s in tr["lagrangian_shield"]["seeds"])
    assert all(s["cost_multiplier"] == 0 for s in tr["lagrangian_shield"]["seeds"])
    md = (out / "learned.md").read_text()
    for label in ("nominal + shield (cbf)", "PPO", "PPO-Lagrangian + shield"):
        assert f"| paper_single | {label} |" in md
    assert "## Training" in md and "| PPO-Lagrangian + shield | 0 [0, 0] |" in md
    # training violations in / out of the shield's contract, summed over the seeds: the
    # unshielded run's are all out of contract (there is none)
    ppo_row = next(line for line in md.splitlines() if line.startswith("| PPO | "))
    total = sum(s["train_violations"] for s in tr["ppo"]["seeds"])
    assert f" | 0 (0) / {total} | " in ppo_row
    assert all(s["train_contract_violations"] == 0 for s in tr["lagrangian_shield"]["seeds"])
    assert all(s["train_exact_contract_violations"] == 0 for t in tr.values() for s in t["seeds"])
    cells = [json.loads(p.read_text()) for p in (out / "cells").glob("*.json")]
    assert len(cells) == 3 and all(len(c["episodes"]) == 2 for c in cells)
    ppo = next(c for c in cells if c["policy"].endswith("/ppo"))
    assert not ppo["shield"] and [e["seed"] for e in ppo["episodes"]] == [0, 1]


@pytest.mark.training
def test_resume_trains_nothing_again(done):
    trials = sorted((done / "runs").glob("*/trials/*/model.zip"))
    assert len(trials) == 4
    before = {p: p.stat().st_mtime_ns for p in trials}
    md = (done / "out" / "learned.md").read_text()
    run_learned(TINY, done / "runs", done / "out", resume=True, progress=False)
    assert {p: p.stat().st_mtime_ns for p in trials} == before
    assert (done / "out" / "learned.md").read_text() == md


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"methods": ("ppo", "bogus")}, "unknown \\['bogus'\\]; valid: ppo, ppo_shield"),
        ({"methods": ("ppo", "ppo")}, "given twice"),
        ({"episodes": 3}, "3 is not a multiple of the 2 seeds"),
    ],
)
def test_bad_spec_is_named(changes, match):
    import dataclasses

    with pytest.raises(LearnedError, match=match):
        dataclasses.replace(TINY, **changes)


def test_cli_names_an_unknown_method(tmp_path):
    from typer.testing import CliRunner

    from visform.cli import app

    args = ["learned", "--methods", "ppo", "dqn", "--out", str(tmp_path / "o")]
    result = CliRunner().invoke(app, [*args, "--runs", str(tmp_path / "r")])
    assert result.exit_code == 2 and "unknown ['dqn']" in result.output
    assert not (tmp_path / "r").exists()


def test_a_sweep_plans_on_a_distribution_and_names_a_bad_field(tmp_path):
    """``visform sweep`` takes a scenario distribution (``[distribution]``) as its scenario;
    a scenario field it does not have fails before any work, naming it."""
    from visform.train.sweep.run import SweepError, SweepSpec, plan_sweep

    base = sweep_specs(TINY)["ppo"].base
    plan = plan_sweep(SweepSpec(("noise.pixel_std=0,1",), (0,), base), tmp_path)
    sets = [t.config.scenario_config().sets[-1] for t in plan.trials]
    assert sets == ["noise.pixel_std=0", "noise.pixel_std=1"]
    with pytest.raises(SweepError, match="noise.bogus: unknown field"):
        plan_sweep(SweepSpec(("noise.bogus=1",), (0,), base), tmp_path)


def test_ablation_counts_the_scenarios_each_side_wins():
    from visform.train.learned import ABLATIONS, ablation_lines

    assert all(a in METHODS and b in METHODS for a, b in ABLATIONS.items())

    def row(s, p, final, rms):
        r = {"scenario": s, "policy": p}
        for m, v in (("final_formation_error", final), ("rms_formation_error", rms)):
            r.update({f"{m}_mean": v, f"{m}_ci_low": v - 0.1, f"{m}_ci_high": v + 0.1})
        return r

    rows = [row("s1", "a", 1.0, 0.5), row("s1", "b", 0.5, 0.6), row("s2", "a", 1.0, 0.5),
            row("s2", "b", 2.0, 0.4), row("s3", "a", 1.0, 1.0), row("s3", "b", 0.9, 0.9),
            row("s4", "a", 1.0, 1.0)]  # fmt: skip  (s4: no row of b, left out)
    lines = ablation_lines(rows, "a", "b", "without", "with")
    assert [ln.split(" | ")[0] for ln in lines[2:5]] == ["| s1", "| s2", "| s3"]
    assert lines[2].endswith("| with / without |") and lines[3].endswith("| without / with |")
    assert lines[-1] == (
        "- Lower final error: with on 2 of 3 scenarios, without on 1; lower RMS error: with on "
        "2, without on 1 (means; a tie counts for without)."
    )


def test_a_run_without_its_training_config_is_named(tmp_path):
    """``training_record`` on a method folder whose run lost its config.json: a ModelError
    naming the file, not a TypeError from deep inside."""
    import zipfile

    from visform.train.learned import training_record
    from visform.train.policy import ModelError

    run = tmp_path / "ppo" / "trials" / "t0"
    run.mkdir(parents=True)
    with zipfile.ZipFile(run / "model.zip", "w") as z:
        z.writestr("data", "{}")
    (run / "summary.json").write_text(json.dumps({"num_timesteps": 1}))
    with pytest.raises(ModelError, match=r"t0/config.json.*no training config"):
        training_record(tmp_path, "ppo")


@pytest.mark.training
def test_final_and_late_error_have_intervals_over_training_seeds(done):
    """Each seed's own mean over its share of a cell's episodes; their mean is the pooled
    mean (equal shares) and the interval is over the seeds, not the episodes."""
    result = json.loads((done / "out" / "learned.json").read_text())
    cell = result["over_seeds"]["ppo"]["paper_single"]
    assert cell["seeds"] == [0, 1]
    rows = {r["policy"]: r for r in csv_rows(done / "out" / "results.csv")
            if r["scenario"] == "paper_single"}  # fmt: skip
    pooled = next(r for p, r in rows.items() if p.endswith("ppo"))
    for m in ("final_formation_error", "late_formation_error"):
        per = cell[m]["per_seed"]
        mean, lo, hi = cell[m]["mean_ci"]
        assert len(per) == 2 and mean == pytest.approx(sum(per) / 2)
        assert mean == pytest.approx(float(pooled[f"{m}_mean"]), rel=1e-9)
        assert lo <= mean <= hi
    md = (done / "out" / "learned.md").read_text()
    assert "## Final / late error (m) over training seeds" in md


def csv_rows(path):
    import csv

    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
