"""The command line without tracebacks or surprises: user mistakes end in one ``error:`` line
and exit 2, bugs in exit 1 (``--debug`` shows them), ``--out`` checked before any work, and
the conventions every command shares (default scenario, out folders, progress, version)."""

from __future__ import annotations

import json
import os
import re
import shutil
from collections import namedtuple
from pathlib import Path

import pytest
from typer.testing import CliRunner

import visform.cli as cli
from visform._version import __version__
from visform.cli import DEFAULT_SCENARIO, app
from visform.train.ppo import TrainConfig

runner = CliRunner()
SHORT = ["--set", "episode.duration=1"]


def invoke(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def _one_error_line(res, *parts: str) -> None:
    """Exit 2, no traceback, one ``error:`` line naming ``parts``."""
    assert res.exit_code == 2, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    assert "Traceback" not in res.output
    errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, res.stderr
    for part in parts:
        assert part in errors[0], (part, errors[0])


# ----------------------------------------------------------------------------- user mistakes


@pytest.mark.parametrize(
    ("args", "parts"),
    [
        (["--set", "shield.solver=gurobi"], ["gurobi"]),
        (["--set", "leader.trajectory=line"], ["does not see its leader"]),
        (["--set", "leader.speed=0.5\nepisode.duration=1"], ["--set", "line break"]),
        (["--set", "episode.max_cycles=1000000000"], ["episode.max_cycles", "at most 1000000"]),
        (["--set", "robot.v_min=-1e300"], ["robot.v_min", "at least -100"]),
    ],
    ids=["unknown-solver", "trajectory-not-valid", "newline-in-set", "max-cycles", "v-min"],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, parts):
    res = invoke("run", "--scenario", "paper_triangle", "--out", tmp_path / "x", *SHORT, *args)
    _one_error_line(res, *parts)


@pytest.mark.parametrize("seed", ["-1", "abc", "1.5", str(2**32)])
def test_bad_seed_is_a_usage_error(tmp_path, seed):
    res = invoke("run", "--seed", seed, "--out", tmp_path / "x", *SHORT)
    assert res.exit_code == 2 and "--seed" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "x").exists()


def test_out_naming_a_file_fails_before_any_work(tmp_path, monkeypatch):
    import visform.baselines.rollout

    monkeypatch.setattr(
        visform.baselines.rollout, "rollout", lambda *a, **k: pytest.fail("work ran")
    )
    f = tmp_path / "file"
    f.write_text("keep me")
    _one_error_line(invoke("run", "--out", f, *SHORT), "is a file", str(f))
    _one_error_line(invoke("evaluate", "--policy", "cbf", "--out", f, *SHORT), "is a file")
    _one_error_line(invoke("run", "--out", f / "sub", *SHORT), "is a file")
    (tmp_path / "d.gif").mkdir()
    _one_error_line(invoke("render", "--out", tmp_path / "d.gif", *SHORT), "is a folder")
    assert f.read_text() == "keep me"


def test_unwritable_out_fails_before_any_work(tmp_path, monkeypatch):
    import visform.baselines.rollout

    monkeypatch.setattr(
        visform.baselines.rollout, "rollout", lambda *a, **k: pytest.fail("work ran")
    )
    # os.access, not chmod: the tests may run as root, for whom every folder is writable
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: Path(p) != tmp_path and real(p, mode))
    _one_error_line(invoke("run", "--out", tmp_path / "a" / "b", *SHORT), "not writable")
    assert not (tmp_path / "a").exists()


def test_full_disk_fails_before_any_work(tmp_path, monkeypatch):
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 2**20, 2**20))
    res = invoke("benchmark", "--policies", "cbf", "--out", tmp_path / "b", "--jobs", "1")
    _one_error_line(res, "1.0 MB free", f"{cli.MIN_FREE_MB} MB")
    assert not (tmp_path / "b").exists()


def test_an_oserror_during_the_work_is_one_line(tmp_path, monkeypatch):
    import visform_env.io

    def full(*a, **k):
        raise OSError(28, "No space left on device", str(tmp_path / "x" / "metrics.json"))

    monkeypatch.setattr(visform_env.io, "write_json", full)
    res = invoke("run", "--out", tmp_path / "x", "--no-progress", *SHORT)
    _one_error_line(res, "No space left on device", "metrics.json")


# ----------------------------------------------------------------------------- bugs, --debug


def test_a_bug_is_exit_1_in_one_line_and_debug_shows_the_traceback(tmp_path, monkeypatch):
    import visform.baselines.rollout

    def bug(*a, **k):
        raise TypeError("an internal mistake")

    monkeypatch.setattr(visform.baselines.rollout, "rollout", bug)
    res = invoke("run", "--out", tmp_path / "x", "--no-progress", *SHORT)
    assert res.exit_code == 1 and isinstance(res.exception, SystemExit)
    assert "internal error (TypeError: an internal mistake)" in res.stderr
    assert "--debug" in res.stderr and "Traceback" not in res.output
    res = invoke("--debug", "run", "--out", tmp_path / "x", "--no-progress", *SHORT)
    assert isinstance(res.exception, TypeError)  # raised through: the runner holds it
    # --debug also shows the traceback of a user mistake
    monkeypatch.undo()
    res = invoke("--debug", "run", "--set", "shield.solver=gurobi", "--out", tmp_path / "y")
    assert isinstance(res.exception, ValueError) and "gurobi" in str(res.exception)


def test_version():
    res = invoke("--version")
    assert res.exit_code == 0 and res.stdout.strip() == f"visform {__version__}"
    assert re.fullmatch(r"\d+\.\d+\.\d+.*", __version__)


# ----------------------------------------------------------------------------- conventions


def _params(command: str) -> dict:
    import typer.main

    group = typer.main.get_command(app)
    return {p.name: p for p in group.commands[command].params}


COMMANDS = ("run", "render", "train", "evaluate", "benchmark", "reproduce", "bench")


def test_one_default_scenario_and_one_out_folder_convention():
    assert TrainConfig.scenario == DEFAULT_SCENARIO
    for command in COMMANDS:
        params = _params(command)
        if "scenario" in params:
            assert params["scenario"].default == DEFAULT_SCENARIO, command
        out = Path(params["out"].default)
        assert out.parts[:2] == ("results", command), (command, out)


@pytest.mark.parametrize(
    "command", ["run", "render", "train", "evaluate", "benchmark", "reproduce"]
)
def test_every_long_command_has_progress_flags(command):
    opt = _params(command)["progress"]
    assert opt.opts == ["--progress"] and opt.secondary_opts == ["--no-progress"]


@pytest.mark.slow
def test_no_progress_prints_no_bar(tmp_path):
    res = invoke("run", "--out", tmp_path, "--no-progress", *SHORT)
    assert res.exit_code == 0, res.output
    assert "step/s" not in res.stderr and "it/s" not in res.stderr


def test_timesteps_default_is_stated():
    res = invoke("train", "--help")
    assert res.exit_code == 0
    text = re.sub(r"[\s│]+", " ", res.stdout)
    assert f"default {TrainConfig.timesteps:,}" in text


def _saved_run(folder: Path) -> Path:
    folder.mkdir()
    cfg = TrainConfig(timesteps=1000, seed=3)
    (folder / "config.json").write_text(json.dumps({"train": cfg.to_dict()}))
    return folder


@pytest.mark.training
@pytest.mark.parametrize(
    ("args", "named"),
    [
        (
            ["--scenario", "paper_triangle"],
            "--scenario 'paper_triangle' (the run has 'paper_single')",
        ),
        (["--seed", "4"], "--seed 4 (the run has 3)"),
        (["--no-shield"], "--shield False"),
        (["--set", "leader.speed=0.5"], "--set leader.speed=0.5"),
        (["--hp", "gamma=0.9"], "--hp gamma=0.9 (the run has gamma=0.99)"),
        (["--out", "elsewhere"], "--out 'elsewhere'"),
    ],
)
def test_resume_refuses_options_that_contradict_the_saved_run(tmp_path, args, named):
    run = _saved_run(tmp_path / "run")
    res = invoke("train", "--resume", run, *args)
    _one_error_line(res, "contradict", named)


@pytest.mark.training
def test_resume_accepts_options_that_agree(tmp_path, monkeypatch):
    import visform.train.ppo

    run = _saved_run(tmp_path / "run")
    seen = {}

    def fake_train_run(cfg, folder, resume, progress_bar, **kw):
        seen.update(cfg=cfg, folder=folder, resume=resume)
        raise KeyboardInterrupt("stopped by the test")

    monkeypatch.setattr(visform.train.ppo, "train_run", fake_train_run)
    res = invoke("train", "--resume", run, "--seed", "3", "--scenario", "paper_single")
    assert res.exit_code == 130 and "stopped by the test" in res.stderr
    assert seen["resume"] and seen["cfg"].seed == 3 and seen["folder"] == run
    res = invoke("train", "--resume", run, "--timesteps", "2000", "--no-progress")
    assert seen["cfg"].timesteps == 2000


def test_train_without_timesteps_says_how_many(tmp_path, monkeypatch):
    import visform.train.ppo

    def fake_train_run(cfg, folder, resume, progress_bar, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(visform.train.ppo, "train_run", fake_train_run)
    res = invoke("train", "--out", tmp_path / "t", "--no-progress")
    assert f"training the default {TrainConfig.timesteps:,} steps" in res.stderr
    res = invoke("train", "--out", tmp_path / "t", "--timesteps", "100", "--no-progress")
    assert "default" not in res.stderr


@pytest.mark.parametrize("hp", ["gamma=abc", "seed=abc", "max_grad_norm=-1", "normalize_obs=3"])
def test_bad_hp_is_one_line(tmp_path, hp):
    res = invoke("train", "--hp", hp, "--out", tmp_path / "t")
    _one_error_line(res, f"train.{hp.split('=')[0]}", "expected")
    assert not (tmp_path / "t").exists()


def test_evaluate_warns_when_its_episodes_cannot_differ(tmp_path):
    res = invoke("evaluate", "--policy", "cbf", "--episodes", "3", "--out", tmp_path / "a", *SHORT)
    assert res.exit_code == 0, res.output
    assert "all 3 episodes are identical" in res.stderr and "initial.random=true" in res.stderr
    m = json.loads((tmp_path / "a" / "metrics.json").read_text())
    agg = m["aggregate"]["final_formation_error"]
    assert agg["ci_low"] == agg["ci_high"]  # what the warning is about
    res = invoke(
        "evaluate", "--policy", "cbf", "--episodes", "3", "--out", tmp_path / "b", *SHORT,
        "--set", "initial.random=true",
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "identical" not in res.stderr
