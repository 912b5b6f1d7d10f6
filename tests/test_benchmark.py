"""The benchmark: cells, outputs, confidence intervals, resume, determinism, bad input, CLI,
and its processes and files under faults (no orphans after a SIGKILL, one run per out folder,
corrupt cached cells recomputed with a notice)."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
from conftest import descendants, sigkill_and_survivors

import visform.train.benchmark as bm
import visform.train.benchmark.run as bm_run
import visform.train.registry as registry
from visform.train.benchmark import (
    METRICS,
    NONDETERMINISTIC,
    BenchmarkError,
    BenchmarkSpec,
    ModelUnavailable,
    csv_columns,
    plan_benchmark,
    read_results,
    run_benchmark,
)
from visform.train.benchmark.run import out_lock
from visform.train.policy import ModelError
from visform.train.stats import aggregate, mean_ci
from visform_env.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]

#: 2 policies x 1 scenario x 2 episodes, plus a two-value pixel-noise sweep; 2 s episodes keep
#: the whole file fast (the physics is the same as in full-length episodes).
SMALL = BenchmarkSpec(
    scenarios=("paper_single",),
    policies=("nominal", "cbf"),
    episodes=2,
    sweeps=("pixel_noise=0,1",),
    sweep_scenario="paper_single",
    sets=("episode.duration=2",),
)
N_CELLS = 2 + 2 * 2  # base cells + sweep cells


def _deterministic(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if not k.startswith(NONDETERMINISTIC)} for r in rows]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def full(tmp_path_factory) -> Path:
    """An uninterrupted run of SMALL, in-process."""
    out = tmp_path_factory.mktemp("bench") / "full"
    rows = run_benchmark(SMALL, out, jobs=1, resume=False, progress=False)
    assert len(rows) == N_CELLS
    return out


# ----------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_small_benchmark_writes_every_output(full):
    for name in ("results.csv", "results.md", "benchmark.json", "sweep_pixel_noise.png"):
        assert (full / name).is_file(), name
    for m in METRICS:
        assert (full / f"bars_{m}.png").is_file(), m
    assert len(list((full / "cells").glob("*.json"))) == N_CELLS
    assert not list(full.rglob(".*.tmp")), "atomic writes leave no temporary files"

    rows = read_results(full / "results.csv")
    assert list(rows[0]) == csv_columns()
    assert len(rows) == N_CELLS
    got = [(r["scenario"], r["policy"], r["shield"], r["sweep"], r["value"]) for r in rows]
    assert got == [
        ("paper_single", "nominal", "False", "base", ""),
        ("paper_single", "cbf", "True", "base", ""),
        ("paper_single", "nominal", "False", "pixel_noise", "0"),
        ("paper_single", "nominal", "False", "pixel_noise", "1"),
        ("paper_single", "cbf", "True", "pixel_noise", "0"),
        ("paper_single", "cbf", "True", "pixel_noise", "1"),
    ]
    assert {r["episodes"] for r in rows} == {"2"}
    for r in rows:
        for m in METRICS:
            mean, lo, hi = (float(r[f"{m}_{p}"]) for p in ("mean", "ci_low", "ci_high"))
            if m == "time_to_formation" and math.isnan(mean):
                continue  # formation never reached in either episode
            if m == "in_contract_share" and r["shield"] == "False":
                assert math.isnan(mean)  # the contract is the shield's
                continue
            assert lo <= mean <= hi, (m, r)
        assert 0 <= float(r["formation_reached_mean"]) <= 1
    by = {(r["policy"], r["sweep"], r["value"]): r for r in rows}
    # the shield is the difference: no violations behind it, no interventions without it
    assert float(by[("cbf", "base", "")]["violation_fraction_mean"]) == 0.0
    assert float(by[("nominal", "base", "")]["intervention_rate_mean"]) == 0.0
    # pixel_std = 0 is the base scenario itself: the same numbers
    base, zero = by[("cbf", "base", "")], by[("cbf", "pixel_noise", "0")]
    metric_cols = [c for c in csv_columns()[6:] if not c.startswith(NONDETERMINISTIC)]
    assert [base[c] for c in metric_cols] == [zero[c] for c in metric_cols]

    meta = json.loads((full / "benchmark.json").read_text())
    assert meta["scenarios"] == ["paper_single"]
    assert meta["policies"] == ["nominal", "cbf"]
    assert meta["episodes"] == 2 and meta["seeds"] == [0, 1]
    assert meta["sweeps"] == [{"name": "pixel_noise", "field": "noise.pixel_std", "values": [0, 1]}]
    assert meta["version"]

    md = (full / "results.md").read_text()
    for part in ("## Base scenarios", "## Summary", "## Transfer", "## Sweep: pixel_noise"):
        assert part in md
    assert "µs/step" in md and "excluded" in md  # the wall-time caveat
    # each base cell names its collision sensing (issue 25): paper_single has no collision rows
    assert "| scenario | policy | sensing |" in md and "| paper_single | cbf | off |" in md


@pytest.mark.slow
def test_cell_intervals_are_the_t_intervals_of_the_episodes(full):
    rows = {(r["policy"], r["sweep"], r["value"]): r for r in read_results(full / "results.csv")}
    for path in (full / "cells").glob("*.json"):
        rec = json.loads(path.read_text())
        assert [e["seed"] for e in rec["episodes"]] == [0, 1]
        value = "" if rec["value"] is None else str(rec["value"])
        row = rows[(rec["policy"], rec["sweep"], value)]
        for m in ("final_formation_error", "min_barrier", "return"):
            mean, lo, hi = mean_ci([e[m] for e in rec["episodes"]])
            assert float(row[f"{m}_mean"]) == pytest.approx(mean, rel=1e-12)
            assert float(row[f"{m}_ci_low"]) == pytest.approx(lo, rel=1e-12)
            assert float(row[f"{m}_ci_high"]) == pytest.approx(hi, rel=1e-12)


# ----------------------------------------------------------------------------- statistics


def test_mean_ci_matches_a_hand_computed_t_interval():
    mean, lo, hi = mean_ci([1, 2, 3, 4, 5])
    half = 2.7764451051977987 * math.sqrt(2.5) / math.sqrt(5)  # t_{0.975,4} s / sqrt(n)
    assert half == pytest.approx(1.9632432, abs=1e-7)
    assert mean == 3.0
    assert lo == pytest.approx(3.0 - half, abs=1e-9)
    assert hi == pytest.approx(3.0 + half, abs=1e-9)
    # a wider level gives a wider interval
    assert mean_ci([1, 2, 3, 4, 5], level=0.99)[2] > hi


def test_mean_ci_nan_and_small_samples():
    # NaN (formation never reached) is dropped: [1, 3] with t_{0.975,1} = 12.7062047
    mean, lo, hi = mean_ci([1.0, math.nan, 3.0])
    assert mean == 2.0
    assert hi - mean == pytest.approx(12.706204736174704 * math.sqrt(2) / math.sqrt(2))
    assert mean_ci([4.0]) == (4.0, 4.0, 4.0)
    assert all(math.isnan(x) for x in mean_ci([math.nan, math.nan]))
    assert mean_ci([2.0, 2.0, 2.0]) == (2.0, 2.0, 2.0)
    with pytest.raises(ValueError, match="level"):
        mean_ci([1.0, 2.0], level=1.5)
    agg = aggregate([{"t": 1.0}, {"t": math.nan}, {"t": 3.0}])
    assert agg["t"]["mean"] == 2.0 and agg["t"]["n"] == 2


# ----------------------------------------------------------------------------- resume


@pytest.mark.slow
def test_resume_after_an_interruption_gives_the_uninterrupted_table(full, tmp_path, monkeypatch):
    out = tmp_path / "interrupted"
    calls = {"n": 0}
    real = bm.run_job

    def flaky(job):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(job)

    monkeypatch.setattr(bm_run, "run_job", flaky)
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(SMALL, out, jobs=1, resume=False, progress=False, plots=False)
    cached = _snapshot(out / "cells")
    assert 0 < len(cached) < N_CELLS
    assert not (out / "results.csv").exists()

    # existing results without --resume: an error, before any work
    with pytest.raises(BenchmarkError, match="already holds benchmark results.*--resume"):
        run_benchmark(SMALL, out, jobs=1, resume=False, progress=False)

    def counting(job):
        calls["n"] += 1
        return real(job)

    calls["n"] = 0
    monkeypatch.setattr(bm_run, "run_job", counting)
    rows = run_benchmark(SMALL, out, jobs=1, resume=True, progress=False, plots=False)
    assert calls["n"] == 2  # 4 distinct rollouts (pixel_std = 0 is the base), 2 were done
    after = _snapshot(out / "cells")
    assert all(after[k] == v for k, v in cached.items()), "cached cells are not recomputed"
    assert len(after) == N_CELLS
    assert _deterministic(read_results(out / "results.csv")) == _deterministic(
        read_results(full / "results.csv")
    )
    assert len(rows) == N_CELLS

    # deleting cells and resuming recomputes exactly those
    for p in sorted((out / "cells").glob("*.json"))[:2]:
        p.unlink()
    calls["n"] = 0
    run_benchmark(SMALL, out, jobs=1, resume=True, progress=False, plots=False)
    assert 1 <= calls["n"] <= 2
    assert _deterministic(read_results(out / "results.csv")) == _deterministic(
        read_results(full / "results.csv")
    )


@pytest.mark.slow
def test_same_seeds_same_table_also_in_parallel(full, tmp_path):
    out = tmp_path / "again"
    run_benchmark(SMALL, out, jobs=2, resume=False, progress=False, plots=False)  # spawned workers
    a, b = read_results(full / "results.csv"), read_results(out / "results.csv")
    assert _deterministic(a) == _deterministic(b)
    assert all(float(r["wall_time_per_step_mean"]) > 0 for r in b)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.slow
def test_unknown_policy_lists_the_valid_ones(tmp_path):
    spec = BenchmarkSpec(scenarios=("paper_single",), policies=("nominal", "bogus"), sweeps=())
    with pytest.raises(BenchmarkError, match=r"unknown policy 'bogus'.*nominal, cbf"):
        run_benchmark(spec, tmp_path / "out", jobs=1, resume=False, progress=False)
    assert not (tmp_path / "out").exists()
    with pytest.raises(BenchmarkError, match="already runs behind the shield"):
        plan_benchmark(BenchmarkSpec(policies=("cbf+shield",), sweeps=()))


def test_unknown_scenario_and_sweep_and_spec_values(tmp_path):
    spec = BenchmarkSpec(scenarios=("paper_single", "nowhere"), policies=("nominal",))
    with pytest.raises(ConfigError, match=r"unknown name 'nowhere'.*paper_single"):
        run_benchmark(spec, tmp_path / "out", jobs=1, resume=False, progress=False)
    assert not (tmp_path / "out").exists()
    with pytest.raises(BenchmarkError, match=r"unknown sweep 'focus'.*calibration"):
        plan_benchmark(BenchmarkSpec(policies=("nominal",), sweeps=("focus",)))
    with pytest.raises(ConfigError, match="noise.delay_frames"):
        plan_benchmark(BenchmarkSpec(policies=("nominal",), sweeps=("delay=1.5",)))
    with pytest.raises(BenchmarkError, match="episodes"):
        BenchmarkSpec(episodes=0)
    with pytest.raises(BenchmarkError, match="one seed per episode"):
        BenchmarkSpec(episodes=3, seeds=(1, 2))
    with pytest.raises(BenchmarkError, match="jobs"):
        run_benchmark(SMALL, tmp_path / "out", jobs=0, resume=False, progress=False)


@pytest.mark.slow
def test_out_folder_of_a_different_configuration(full):
    before = _snapshot(full)
    other = BenchmarkSpec(**{**SMALL.__dict__, "episodes": 3})
    for resume in (False, True):
        with pytest.raises(BenchmarkError, match=r"different configuration.*episodes.*another"):
            run_benchmark(other, full, jobs=1, resume=resume, progress=False)
    with pytest.raises(BenchmarkError, match="already holds benchmark results"):
        run_benchmark(SMALL, full, jobs=1, resume=False, progress=False)
    assert _snapshot(full) == before  # no work done, nothing written


def test_missing_shipped_models(tmp_path, monkeypatch):
    monkeypatch.setattr(registry, "models_dir", lambda: tmp_path / "no_models")
    # asked for explicitly: an error before any work
    with pytest.raises(ModelUnavailable, match="ppo_single.*no model at.*not trained yet"):
        run_benchmark(
            BenchmarkSpec(policies=("cbf", "ppo_single"), sweeps=()),
            tmp_path / "out",
            jobs=1,
            resume=False,
            progress=False,
        )
    assert not (tmp_path / "out").exists()
    # by default: skipped, with a note
    plan = plan_benchmark(BenchmarkSpec(scenarios=("paper_triangle",)))
    assert [p.name for p in plan.policies] == ["nominal", "cbf", "random+shield"]
    assert [p.name for p in plan.sweep_policies] == ["nominal", "cbf", "random+shield"]
    assert sum("unavailable" in n for n in plan.notes) == 6
    assert plan.config["skipped"] == [
        "ppo_single",
        "ppo_single+shield",
        "ppo_triangle",
        "ppo_triangle+shield",
        "generalist",
        "generalist+shield",
    ]
    assert len(plan.cells) == 3 + 3 * sum(len(s.values) for s in bm.SWEEPS.values())


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> types.SimpleNamespace:
    """Untrained SB3 models: two that fit visform's observation space, one that does not."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    from visform_env.core import OBS_DIM
    from visform_env.io import write_manifest

    def make(folder: Path, dim: int, seed: int = 0) -> Path:
        class Env(gym.Env):
            observation_space = gym.spaces.Box(-1.0, 1.0, (dim,), np.float32)
            action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

        folder.mkdir(parents=True)
        PPO("MlpPolicy", Env(), n_steps=8, batch_size=8, device="cpu", seed=seed).save(
            folder / "model.zip"
        )
        (folder / "config.json").write_text(json.dumps({"scenario": "paper_single"}))
        # a model made here: its signed manifest is what lets the benchmark load it
        write_manifest(folder, ["model.zip", "config.json"])
        return folder / "model.zip"

    root = tmp_path_factory.mktemp("models")
    return types.SimpleNamespace(good=make(root / "good", OBS_DIM), bad=make(root / "bad", 3),
                                 other=make(root / "other", OBS_DIM, seed=1))  # fmt: skip


def test_the_worker_verifies_the_model_again_and_refuses_a_swap(models, tmp_path, monkeypatch):
    """Files swapped between the plan and the worker: the worker verifies with the key and
    compares the planned digest with the bytes it verified, so neither an unsigned file nor
    another signed model is run in the planned one's place."""
    from visform_env.io import write_manifest

    folder = tmp_path / "m"
    shutil.copytree(models.good.parent, folder)
    plan = plan_benchmark(BenchmarkSpec(scenarios=("paper_single",), episodes=1, sweeps=(),
                                        policies=(str(folder / "model.zip"),)))  # fmt: skip
    (job,) = plan.jobs.values()
    bm_run._learned_factory.cache_clear()
    shutil.copy(models.other.parent / "model.zip", folder / "model.zip")  # unsigned now
    with pytest.raises(ModelError, match="--trust-model"):
        bm_run.run_job(job)
    write_manifest(folder, ["model.zip", "config.json"])  # signed, yet another model
    bm_run._learned_factory.cache_clear()
    with pytest.raises(ModelError, match="changed since the benchmark was planned"):
        bm_run.run_job(job)
    shutil.copytree(models.good.parent, folder, dirs_exist_ok=True)  # the planned bytes again
    bm_run._learned_factory.cache_clear()
    assert len(bm_run.run_job(job)["episodes"]) == 1


def test_model_that_does_not_fit_and_broken_files(models, tmp_path):
    spec = BenchmarkSpec(scenarios=("paper_single",), policies=(f"{models.bad}+shield",))
    with pytest.raises(ModelError, match="observation space"):
        run_benchmark(spec, tmp_path / "out", jobs=1, resume=False, progress=False)
    junk = tmp_path / "junk" / "model.zip"
    junk.parent.mkdir()
    junk.write_text("not a model")
    with pytest.raises(ModelError, match="not an SB3 model"):
        plan_benchmark(BenchmarkSpec(policies=(str(junk),), sweeps=()))
    with pytest.raises(ModelError, match="not found"):
        plan_benchmark(BenchmarkSpec(policies=(str(tmp_path / "none" / "model.zip"),)))
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_learned_policy_cells_and_transfer_paragraph(models, tmp_path):
    """A model runs on every scenario; results.md compares it on its training scenario (from
    its config.json) with the others."""
    name = f"{models.good}+shield"
    spec = BenchmarkSpec(
        scenarios=("paper_single", "paper_triangle"),
        policies=("cbf", name),
        episodes=2,
        sweeps=(),
        sets=("episode.duration=1",),
    )
    rows = run_benchmark(spec, tmp_path / "out", jobs=1, resume=False, progress=False, plots=False)
    learned = [r for r in rows if r["policy"] == name]
    assert [r["scenario"] for r in learned] == ["paper_single", "paper_triangle"]
    assert all(r["shield"] and r["violation_fraction_mean"] == 0.0 for r in learned)
    md = (tmp_path / "out" / "results.md").read_text()
    transfer = md.split("## Transfer")[1]
    assert f"**{name}** (trained on paper_single)" in transfer
    assert "elsewhere paper_triangle" in transfer


# ----------------------------------------------------------------------------- paragraphs


def _row(policy: str, value: float, viol: float, err: float) -> dict:
    row = {"scenario": "s", "policy": policy, "shield": False, "sweep": "calibration"}
    row["value"] = value
    for m in METRICS:
        for p in ("mean", "ci_low", "ci_high"):
            row[f"{m}_{p}"] = 0.0
    row["violation_fraction_mean"] = viol
    row["final_formation_error_mean"] = err
    return row


def test_calibration_paragraph_is_computed_from_the_numbers():
    rows = [_row("cbf", s, 0.0, 0.1 + abs(s - 1.0)) for s in (0.8, 1.0, 1.2)] + [
        _row("nominal", s, 0.3 + abs(s - 1.0), 0.2) for s in (0.8, 1.0, 1.2)
    ]
    text = bm.calibration_paragraph(rows)
    assert "**cbf** kept its leaders in view at every focal_scale" in text
    assert "below 0.2 m only at focal_scale 1 (0.3 m at 0.8, 0.1 m at 1, 0.3 m at 1.2;" in text
    assert "**nominal** violated more when miscalibrated (0.3 at 1, 0.5 at 0.8)" in text
    assert "never below 0.2 m" in text
    assert text.endswith(
        "view keeping was robust to the calibration error for cbf; formation accuracy "
        "(final error < 0.2 m at every focal_scale) for no policy."
    )


def test_transfer_paragraph_without_learned_policies():
    plan = types.SimpleNamespace(policies=[bm.parse_policy("cbf")])
    assert "no transfer comparison" in bm.transfer_paragraph(plan, [])


# ----------------------------------------------------------------------------- CLI


@pytest.mark.slow
def test_cli_benchmark(tmp_path):
    from typer.testing import CliRunner

    from visform.cli import app

    out = tmp_path / "tmp"
    args = "benchmark --scenarios paper_single --policies nominal cbf --episodes 2 --sweeps none"
    result = CliRunner().invoke(app, [*args.split(), "--jobs", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    rows = read_results(out / "results.csv")
    assert [(r["policy"], r["sweep"]) for r in rows] == [("nominal", "base"), ("cbf", "base")]
    assert "wrote" in result.output
    # the same folder again without --resume: a clear error, exit code 2
    again = CliRunner().invoke(app, [*args.split(), "--jobs", "1", "--out", str(out)])
    assert again.exit_code == 2
    assert "--resume" in again.output
    bad = CliRunner().invoke(
        app, ["benchmark", "--policies", "bogus", "--out", str(tmp_path / "b")]
    )
    assert bad.exit_code == 2 and "unknown policy 'bogus'" in bad.output


@pytest.mark.slow
def test_cli_list_options_also_repeat(tmp_path):
    """``--policies a --policies b`` is the same as ``--policies a b``."""
    from typer.testing import CliRunner

    from visform.cli import app

    out = tmp_path / "rep"
    result = CliRunner().invoke(
        app,
        [
            "benchmark",
            "--scenarios",
            "paper_single",
            "--policies",
            "nominal",
            "--policies",
            "cbf",
            "--seeds",
            "3",
            "4",
            "--sweeps",
            "none",
            "--set",
            "episode.duration=1",
            "-j",
            "1",
            "-o",
            str(out),
            "--no-progress",
        ],
    )
    assert result.exit_code == 0, result.output
    meta = json.loads((out / "benchmark.json").read_text())
    assert meta["policies"] == ["nominal", "cbf"] and meta["seeds"] == [3, 4]
    assert meta["episodes"] == 2


@pytest.mark.slow
def test_copy_of_a_finished_run_resumes_without_work(full, tmp_path, monkeypatch):
    out = tmp_path / "copy"
    shutil.copytree(full, out)
    monkeypatch.setattr(bm_run, "run_job", lambda job: pytest.fail("no cell should run"))
    rows = run_benchmark(SMALL, out, jobs=1, resume=True, progress=False, plots=False)
    assert len(rows) == N_CELLS
    assert read_results(out / "results.csv") == read_results(full / "results.csv")


@pytest.mark.slow
def test_results_carry_the_iqm_of_each_cells_episodes(full):
    """The IQM columns are the 25%-trimmed mean of the cell's cached episodes (what rliable's
    ``aggregate_iqm`` computes), inside their bootstrap interval."""
    from scipy import stats

    from visform.train.benchmark.report import IQM_PARTS

    rows = read_results(full / "results.csv")
    cells = [json.loads(p.read_text()) for p in (full / "cells").glob("*.json")]
    by_cell = {(c["policy"], c["sweep"], "" if c["value"] is None else str(c["value"])): c
               for c in cells}  # fmt: skip
    for r in rows:
        cell = by_cell[(r["policy"], r["sweep"], r["value"])]
        for m in METRICS:
            iqm, lo, hi = (float(r[f"{m}_{p}"]) for p in IQM_PARTS)
            values = np.array([np.nan if e[m] is None else e[m] for e in cell["episodes"]], float)
            values = values[np.isfinite(values)]
            if values.size == 0:
                assert math.isnan(iqm) and math.isnan(lo) and math.isnan(hi), (m, r)
                continue
            assert iqm == pytest.approx(stats.trim_mean(values, 0.25), rel=1e-12, abs=1e-15)
            assert lo <= iqm <= hi, (m, r)


# ----------------------------------------------------------------------------- the lock


def test_a_second_run_on_a_busy_out_folder_fails_clearly(tmp_path, monkeypatch):
    out = tmp_path / "busy"
    monkeypatch.setattr(bm_run, "run_job", lambda job: pytest.fail("no cell should run"))
    with out_lock(out):
        for resume in (False, True):
            with pytest.raises(BenchmarkError, match=r"in use by another benchmark \(pid \d+\)"):
                run_benchmark(SMALL, out, jobs=1, resume=resume, progress=False)
    assert not (out / "cells").exists()


@pytest.mark.slow
def test_the_lock_is_released_by_a_killed_holder(tmp_path, full):
    """A stale lock file (its holder SIGKILLed) does not block the next run."""
    out = tmp_path / "stale"
    shutil.copytree(full, out)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path; from visform.train.benchmark.run import "
            "out_lock\nwith out_lock(Path(sys.argv[1])):\n print('held', flush=True); "
            "time.sleep(60)",
            str(out),
        ],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(BenchmarkError, match=f"pid {holder.pid}"):
            run_benchmark(SMALL, out, jobs=1, resume=True, progress=False, plots=False)
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    rows = run_benchmark(SMALL, out, jobs=1, resume=True, progress=False, plots=False)
    assert len(rows) == 6


def test_out_naming_a_file_is_refused(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(BenchmarkError, match="is a file"):
        run_benchmark(SMALL, f, jobs=1, resume=False, progress=False)


# ----------------------------------------------------------------------------- cell hashes


@pytest.mark.slow
def test_corrupt_cells_are_recomputed_with_a_notice(full, tmp_path, monkeypatch):
    out = tmp_path / "corrupt"
    shutil.copytree(full, out)
    cells = sorted((out / "cells").glob("*.json"))
    # a number changed (still valid JSON), a truncated file, a file without its checksum
    edited = json.loads(cells[0].read_text())
    edited["aggregate"]["return"]["mean"] += 1.0
    cells[0].write_text(json.dumps(edited))
    cells[1].write_text(cells[1].read_text()[:100])
    stripped = json.loads(cells[2].read_text())
    del stripped["signature"]
    cells[2].write_text(json.dumps(stripped))
    # a result faked by someone without the key: edited, its plain SHA-256 recomputed
    faked = json.loads(cells[3].read_text())
    faked["aggregate"]["min_barrier"]["mean"] = 4242.0
    body = {k: v for k, v in faked.items() if k != "signature"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    faked["signature"] = hashlib.sha256(text.encode()).hexdigest()
    cells[3].write_text(json.dumps(faked))
    # another cell's (signed, intact) record under this cell's name
    cells[4].write_text(cells[5].read_text())

    calls = []
    real = bm_run.run_job
    monkeypatch.setattr(bm_run, "run_job", lambda job: calls.append(job) or real(job))
    notes: list[str] = []
    rows = run_benchmark(
        SMALL, out, jobs=1, resume=True, progress=False, plots=False, log=notes.append
    )
    corrupt = [n for n in notes if "corrupt" in n]
    assert len(corrupt) == 5, notes
    assert any(cells[0].name in n and "signature mismatch" in n for n in corrupt)
    assert any(cells[1].name in n and "unreadable" in n for n in corrupt)
    assert any(cells[2].name in n and "no signature" in n for n in corrupt)
    assert any(cells[3].name in n and "signature mismatch" in n for n in corrupt)
    assert any(cells[4].name in n and "another cell" in n and cells[5].stem in n
               and cells[4].stem in n for n in corrupt)  # fmt: skip
    assert 1 <= len(calls) <= 5  # only the rollouts behind the five cells
    assert len(rows) == 6
    assert _deterministic(read_results(out / "results.csv")) == _deterministic(
        read_results(full / "results.csv")
    )
    assert read_results(out / "results.csv")  # no min_barrier of 4242 in it
    assert all(r["min_barrier_mean"] != 4242.0 for r in read_results(out / "results.csv"))
    for p in cells[:5]:  # rewritten whole, with a signature that holds
        rec = json.loads(p.read_text())
        assert rec["signature"] == bm_run._cell_signature(rec)
    # a clean resume reports nothing and runs nothing
    notes.clear()
    monkeypatch.setattr(bm_run, "run_job", lambda job: pytest.fail("no cell should run"))
    run_benchmark(SMALL, out, jobs=1, resume=True, progress=False, plots=False, log=notes.append)
    assert not [n for n in notes if "corrupt" in n]


# ----------------------------------------------------------------------------- orphans


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_sigkilled_benchmark_leaves_no_worker_processes(tmp_path):
    out = tmp_path / "killed"
    # 20 cells of 4 episodes, most on a 10-robot wedge: minutes of work, killed after the first cell
    cmd = [sys.executable, "-m", "visform", "benchmark", "--scenarios", "paper_single"]
    cmd += ["--policies", "nominal", "cbf", "--episodes", "4", "--sweeps", "pixel_noise"]
    cmd += ["calibration", "--sweep-scenario", "wedge10", "--jobs", "2", "--no-progress"]
    cmd += ["--out", str(out)]
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        kids: set[int] = set()
        deadline = time.monotonic() + 240
        # kill while the workers compute: the first cell is written, more are pending
        while not list(out.glob("cells/*.json")):
            kids |= descendants(proc.pid)
            assert proc.poll() is None, "the benchmark ended before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.05)
        kids |= descendants(proc.pid)
        assert len(kids) >= 2, kids  # two workers (and the resource tracker)
        left = sigkill_and_survivors(proc, kids)
        assert not left, f"orphans still alive 10 s after the SIGKILL: {left}"
        assert len(list(out.glob("cells/*.json"))) < 20  # it was killed mid-run
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ----------------------------------------------------------------------------- seed groups


@pytest.mark.slow
def test_seed_group_pools_its_models_episodes(models, tmp_path):
    """A folder of run folders is one policy: each model runs its equal consecutive share of
    the seeds, and the pooled cell holds exactly the episodes each would give alone."""
    group = tmp_path / "group"
    for sub in ("a", "b"):
        shutil.copytree(models.good.parent, group / sub)
    choice = bm.parse_policy(f"{group}+shield")
    assert choice.kind == "group" and choice.shield
    assert [Path(p).parent.name for p, _ in choice.members] == ["a", "b"]
    common = dict(scenarios=("paper_single",), sweeps=(), sets=("episode.duration=1",))
    spec = BenchmarkSpec(policies=(f"{group}+shield",), episodes=4, **common)
    pooled = run_benchmark(spec, tmp_path / "g", jobs=1, resume=False, progress=False, plots=False)
    cell = json.loads(next((tmp_path / "g" / "cells").glob("*.json")).read_text())
    assert [e["seed"] for e in cell["episodes"]] == [0, 1, 2, 3]
    alone = BenchmarkSpec(policies=(f"{models.good}+shield",), seeds=(2, 3), episodes=2, **common)
    run_benchmark(alone, tmp_path / "m", jobs=1, resume=False, progress=False, plots=False)
    single = json.loads(next((tmp_path / "m" / "cells").glob("*.json")).read_text())
    keep = [m for m in METRICS if m not in NONDETERMINISTIC]
    assert [{m: e[m] for m in keep} for e in cell["episodes"][2:]] == [
        {m: e[m] for m in keep} for e in single["episodes"]
    ]
    assert pooled[0]["episodes"] == 4
    with pytest.raises(BenchmarkError, match="not a multiple of 2"):
        plan_benchmark(BenchmarkSpec(policies=(str(group),), episodes=3, **common))


def test_seed_group_with_mismatched_spaces_names_both_shapes(models, tmp_path):
    from visform_env.core import OBS_DIM

    group = tmp_path / "group"
    shutil.copytree(models.good.parent, group / "a")
    shutil.copytree(models.bad.parent, group / "b")
    spec = BenchmarkSpec(scenarios=("paper_single",), policies=(str(group),), sweeps=())
    with pytest.raises(ModelError, match="seed group") as e:
        plan_benchmark(spec)
    assert f"({OBS_DIM},)" in str(e.value) and "(3,)" in str(e.value)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ModelError, match="holds no model.zip"):
        plan_benchmark(BenchmarkSpec(policies=(str(empty),), sweeps=()))
