"""The ``visform`` command line (typer): scenarios, run, render and their error messages."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from visform.baselines.rollout import HEADLINE_METRICS
from visform.cli import app
from visform_env.scenario import list_scenarios

runner = CliRunner()

METRIC_KEYS = set(HEADLINE_METRICS)
RUN_FILES = [
    "metrics.json",
    "timeseries.csv",
    "trajectory.png",
    "barrier.png",
    "formation_error.png",
]
SHORT = ["--set", "episode.duration=2"]


def invoke(*args: str):
    return runner.invoke(app, list(args))


def _strict_json(path):
    def reject(name):
        raise ValueError(name)

    return json.loads(path.read_text(), parse_constant=reject)


@pytest.fixture(scope="module")
def cbf_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cbf")
    res = invoke("run", "--scenario", "paper_single", "--policy", "cbf", "--out", str(out))
    assert res.exit_code == 0, res.output
    return out, res


def test_scenarios_lists_every_bundled_scenario():
    res = invoke("scenarios")
    assert res.exit_code == 0, res.output
    lines = res.stdout.strip().splitlines()
    names = list(list_scenarios())
    assert len(lines) == len(names) >= 6
    for name, line in zip(names, lines, strict=True):
        assert line.split()[0] == name
    assert "paper_single" in names and "paper_triangle" in names


@pytest.mark.slow
def test_run_writes_metrics_timeseries_and_plots(cbf_run):
    out, res = cbf_run
    for name in RUN_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for name in RUN_FILES[2:]:
        with Image.open(out / name) as im:
            assert im.format == "PNG"
    m = _strict_json(out / "metrics.json")
    assert METRIC_KEYS <= set(m)
    assert m["steps"] == 400 and m["scenario"] == "paper_single" and m["policy"] == "cbf"
    assert m["shield"] is True and m["seed"] == 0
    # the paper's claim, measured: the shield keeps h >= 0 with every QP feasible
    assert m["min_barrier"] >= 0 and m["violation_fraction"] == 0
    assert m["infeasible_steps"] == 0 and m["shield_interventions"] > 0
    assert (out / "config.json").is_file()
    assert _strict_json(out / "config.json")["name"] == "paper_single"
    # the console summary prints the same numbers
    for key in METRIC_KEYS:
        assert key in res.stdout
    assert f"steps                    {m['steps']}" in res.stdout
    lines = (out / "timeseries.csv").read_text().splitlines()
    assert len(lines) == 1 + 401
    assert lines[0].startswith("t,R1_x,R1_y,R1_theta,R2_x")


@pytest.mark.slow
def test_nominal_with_shield_equals_cbf(cbf_run, tmp_path):
    cbf_out, _ = cbf_run
    res = invoke(
        "run",
        "--scenario",
        "paper_single",
        "--policy",
        "nominal",
        "--shield",
        "--out",
        str(tmp_path),
    )
    assert res.exit_code == 0, res.output
    a, b = _strict_json(cbf_out / "metrics.json"), _strict_json(tmp_path / "metrics.json")
    assert b["policy"] == "nominal+shield" and b["shield"] is True
    for key in set(a) - {"policy", "wall_time_per_step"}:
        assert a[key] == b[key], key
    assert (cbf_out / "timeseries.csv").read_bytes() == (tmp_path / "timeseries.csv").read_bytes()


@pytest.mark.slow
def test_nominal_without_shield_differs(tmp_path):
    res = invoke("run", "--policy", "nominal", "--out", str(tmp_path), *SHORT)
    assert res.exit_code == 0, res.output
    m = _strict_json(tmp_path / "metrics.json")
    assert m["shield"] is False and m["policy"] == "nominal" and m["shield_interventions"] == 0


@pytest.mark.slow
def test_set_changes_the_run(tmp_path):
    base, slow = tmp_path / "base", tmp_path / "slow"
    assert invoke("run", "--out", str(base), *SHORT).exit_code == 0
    res = invoke("run", "--out", str(slow), *SHORT, "--set", "leader.speed=0.5")
    assert res.exit_code == 0, res.output
    assert _strict_json(slow / "config.json")["leader"]["speed"] == 0.5
    assert _strict_json(base / "config.json")["leader"]["speed"] == 0.9
    assert _strict_json(slow / "metrics.json")["steps"] == 40
    a = np.loadtxt(base / "timeseries.csv", delimiter=",", skiprows=1)
    b = np.loadtxt(slow / "timeseries.csv", delimiter=",", skiprows=1)
    assert a.shape == b.shape == (41, a.shape[1])
    # the leader (R1_x, R1_y) moves differently
    assert not np.allclose(a[:, 1:3], b[:, 1:3])


@pytest.mark.parametrize(
    ("item", "names"),
    [
        ("leader.nope=1", ["leader.nope", "unknown field"]),
        ("leader.speed=-1", ["leader.speed"]),
        ("leader.speed=fast", ["leader.speed"]),
        ("barrier.k=3", ["barrier.k"]),
        ("shield.cbf_rate=0", ["shield.cbf_rate"]),
        ("shield.gamma=2", ["shield.gamma", "renamed to shield.cbf_rate"]),
        ("nosuch.field=1", ["nosuch", "unknown section"]),
        ("leaderspeed", ["section.field=value"]),
    ],
)
def test_bad_set_exits_nonzero_naming_the_field(tmp_path, item, names):
    res = invoke("run", "--out", str(tmp_path / "x"), "--set", item)
    assert res.exit_code == 2
    assert res.exception is None or isinstance(res.exception, SystemExit)
    for name in names:
        assert name in res.stderr
    assert not (tmp_path / "x").exists()  # failed before any work


def test_unknown_scenario_lists_the_bundled_ones(tmp_path):
    res = invoke("run", "--scenario", "paper_octagon", "--out", str(tmp_path))
    assert res.exit_code == 2
    assert "paper_octagon" in res.stderr
    for name in list_scenarios():
        assert name in res.stderr


def test_unknown_policy_lists_valid_names(tmp_path):
    res = invoke("run", "--policy", "magic", "--out", str(tmp_path / "x"))
    assert res.exit_code == 2
    assert "unknown policy 'magic'" in res.stderr
    for name in ("nominal", "cbf", "random", "zero", "model.zip"):
        assert name in res.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_render_writes_a_gif(tmp_path):
    out = tmp_path / "x.gif"
    res = invoke("render", "--scenario", "paper_single", "--out", str(out), "--steps", "10")
    assert res.exit_code == 0, res.output
    with Image.open(out) as im:
        assert im.format == "GIF"
        assert im.n_frames == 6  # the first frame and every 2nd of 10 steps
        w, h = im.size
        assert w > 100 and h > 100
    assert f"wrote {out}" in res.stdout


@pytest.mark.slow
def test_render_covers_the_whole_episode_by_default(tmp_path):
    out = tmp_path / "whole.gif"
    res = invoke("render", "--scenario", "paper_single", "--out", str(out), "--every", "40")
    assert res.exit_code == 0, res.output
    with Image.open(out) as im:
        assert im.n_frames == 11  # the first frame and every 40th of 400 steps (20 s)
    assert "over 20 s" in res.stdout


def test_render_with_the_shield(tmp_path):
    out = tmp_path / "cbf.gif"
    res = invoke(
        "render",
        "--scenario",
        "paper_triangle",
        "--policy",
        "cbf",
        "--out",
        str(out),
        "--steps",
        "4",
        "--every",
        "1",
    )
    assert res.exit_code == 0, res.output
    with Image.open(out) as im:
        assert im.n_frames == 5


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--out", "x.png"], ".gif"),
        (["--every", "0"], "--every"),
        (["--steps", "-1"], "--steps"),
        (["--policy", "magic"], "unknown policy"),
    ],
)
def test_render_bad_arguments(tmp_path, args, message):
    args = [a if a != "x.png" else str(tmp_path / "x.png") for a in args]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "y.gif")]
    res = invoke("render", "--scenario", "paper_single", *args)
    assert res.exit_code == 2
    assert message in res.stderr
    assert list(tmp_path.iterdir()) == []


def test_no_arguments_shows_help():
    res = invoke()
    assert "Usage" in res.output
    assert "run" in res.output and "reproduce" in res.output


@pytest.mark.slow
def test_the_readme_gif_is_what_its_command_renders(tmp_path):
    """The README's hero animation is regenerated by the command printed beside it, byte for
    byte (so running that command leaves git status clean). After a change to the dynamics,
    the shield or the renderer, run that command and commit docs/paper_triangle.gif."""
    import re
    import shlex
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text(encoding="utf-8")
    command = re.search(r"`(visform render [^`]*--out (docs/paper_triangle\.gif))`", readme)
    assert command, "the README shows the GIF's command next to it"
    assert f"]({command.group(2)})" in readme
    args = shlex.split(command.group(1))[1:]
    args[args.index("--out") + 1] = str(tmp_path / "episode.gif")
    res = invoke(*args, "--no-progress")
    assert res.exit_code == 0, res.output
    fresh = (tmp_path / "episode.gif").read_bytes()
    assert fresh == (root / command.group(2)).read_bytes(), (
        f"docs/paper_triangle.gif is stale: run `{command.group(1)}` and commit it"
    )
