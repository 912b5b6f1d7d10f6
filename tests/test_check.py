"""``visform check`` / ``visform.check_scenario``: every check runs, failures are named, the
CLI exits 2 on failure."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import visform
from visform import check as check_mod
from visform.check import FAILED, OK, SKIPPED, ScenarioCheckError, check_scenario
from visform.cli import app

CHECKS = [
    "load",
    "pettingzoo parallel_api_test",
    "pettingzoo api_test",
    "gymnasium check_env",
    "determinism",
    "shielded rollout",
]
SCENARIOS = Path(visform.__file__).resolve().parents[1] / "visform_env" / "scenarios"
BROKEN = '[formation]\nshape = "triangle"\n\n[leader]\nspeed = "fast"\n'


@pytest.mark.slow
def test_a_bundled_scenario_passes_every_check():
    report = check_scenario("paper_single", seeds=(0, 1), api_cycles=30)
    assert [r.name for r in report.results] == CHECKS
    status = {r.name: r.status for r in report.results}
    # the Gymnasium form exists only once the single-agent env is in: skipped with the reason
    assert status.pop("gymnasium check_env") in (OK, SKIPPED)
    assert set(status.values()) == {OK}, report.format()
    assert report.ok and report.failures == []
    text = report.format()
    assert text.endswith("all checks passed")
    assert "seed 0, 400 steps identical" in text
    assert visform.check_scenario is check_scenario


def test_cli_check_on_a_toml_copy_of_a_bundled_scenario(tmp_path):
    path = tmp_path / "mine.toml"
    shutil.copy(SCENARIOS / "paper_triangle.toml", path)
    res = CliRunner().invoke(app, ["check", str(path), "--seeds", "1"])
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines()[0] == f"visform check {path}"
    assert "gymnasium check_env: 2 followers" in res.output  # skipped, and says why
    assert res.output.rstrip().endswith("all checks passed")
    assert "Passed API test" not in res.output  # PettingZoo's own prints stay out


def test_a_broken_toml_fails_by_field_and_exits_2(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text(BROKEN)
    res = CliRunner().invoke(app, ["check", str(path)])
    assert res.exit_code == 2
    assert f"FAILED   load: ConfigError: {path}: leader.speed: expected a number, got 'fast'" in (
        res.output
    )
    assert res.output.count("skipped") == len(CHECKS) - 1
    assert res.output.rstrip().endswith("1 check failed")
    with pytest.raises(ScenarioCheckError, match="leader.speed") as err:
        check_scenario(path)
    assert isinstance(err.value, AssertionError)  # pytest shows it as a failed assertion
    assert [r.status for r in err.value.report.results] == [FAILED] + [SKIPPED] * 5


def test_a_nondeterministic_episode_is_caught(monkeypatch):
    real = check_mod.episode_trace
    calls = []

    def drifting(cfg, seed, steps):
        trace = real(cfg, seed, steps)
        calls.append(1)
        if len(calls) == 2:  # the second run's third step differs in one reward
            _, rewards, *_ = trace[4]
            agent = next(iter(rewards))
            rewards[agent] = rewards[agent] + 1e-9
        return trace

    monkeypatch.setattr(check_mod, "episode_trace", drifting)
    report = check_scenario("paper_single", seeds=(0,), api_cycles=10, raise_on_failure=False)
    det = next(r for r in report.results if r.name == "determinism")
    assert det.status == FAILED
    assert det.detail.startswith("AssertionError: seed 0 twice, different episodes: step 3 differs")
    assert not report.ok and report.failures == [det]


def test_a_violation_after_a_feasible_qp_and_a_nan_are_caught(monkeypatch):
    import visform.baselines.rollout as rollout_mod

    real = rollout_mod.rollout

    def corrupted(cfg, factory, seeds, shield=False):
        rec = real(cfg, factory, seeds, shield=shield)
        rec.status[9] = 0  # feasible QP at step 9 ...
        rec.barrier[10, 0, 0, 0] = -0.25  # ... and the true h below zero after it
        rec.reward[3, 0, 0] = np.nan
        return rec

    monkeypatch.setattr(rollout_mod, "rollout", corrupted)
    report = check_scenario("paper_single", seeds=(0,), api_cycles=10, raise_on_failure=False)
    shield = next(r for r in report.results if r.name == "shielded rollout")
    assert shield.status == FAILED
    for policy in ("cbf", "random+shield"):
        assert f"{policy}, seed 0: non-finite reward" in shield.detail
        assert (
            f"{policy}, seed 0: true h = -0.25 < 0 at t = 0.50 s (follower 1, leader slot 0) "
            "after a feasible QP"
        ) in shield.detail


@pytest.mark.parametrize(
    ("kwargs", "match"), [({"seeds": ()}, "seeds"), ({"api_cycles": 0}, "api_cycles")]
)
def test_bad_arguments_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        check_scenario("paper_single", **kwargs)
