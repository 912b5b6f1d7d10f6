"""``visform.train.registry``: the one policy-name grammar of ``run``, ``render``, ``evaluate`` and
``benchmark`` (scripted names from ``visform.baselines.registry`` plus the learned policies)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytest.importorskip("stable_baselines3")

import visform_env  # noqa: E402
from visform.baselines.nominal import NominalController  # noqa: E402
from visform.cli import app  # noqa: E402
from visform.train.policy import LearnedPolicy, ModelError  # noqa: E402
from visform.train.registry import (  # noqa: E402
    SHIPPED_MODELS,
    PolicyChoice,
    parse_policy,
    policy_names,
    resolve_policy,
    shipped_model,
)


def test_unknown_policy_lists_valid_names():
    with pytest.raises(ValueError, match="unknown policy 'magic'") as exc:
        resolve_policy("magic")
    for name in ("nominal", "cbf", "random", "zero", "model.zip"):
        assert name in str(exc.value)
    for name in ("ppo_single", "ppo_triangle"):
        assert name in str(exc.value)


def test_missing_model_file_is_a_clear_error_without_sb3(tmp_path, monkeypatch):
    # as if the [train] extra were not installed: `import stable_baselines3` fails
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    with pytest.raises(ValueError, match="not found"):
        resolve_policy(str(tmp_path / "nope" / "model.zip"))


def test_scripted_names_parse_as_in_baselines():
    assert parse_policy("cbf") == PolicyChoice("cbf", "scripted", "cbf", True)
    assert parse_policy("nominal") == PolicyChoice("nominal", "scripted", "nominal", False)
    assert parse_policy(" random+shield ") == PolicyChoice(
        "random+shield", "scripted", "random", True
    )
    with pytest.raises(ValueError, match="cbf already runs behind the shield"):
        parse_policy("cbf+shield")
    with pytest.raises(ValueError, match="expected a name"):
        parse_policy(" ")
    factory, shielded, label = resolve_policy("nominal", shield=True)
    assert (shielded, label) == (True, "nominal+shield")
    assert type(factory(visform_env.parallel_env("paper_single"))) is NominalController


@pytest.mark.slow
def test_bundled_model_names():
    assert set(SHIPPED_MODELS) <= set(policy_names())
    choice = parse_policy("ppo_single+shield")
    assert choice.kind == "model" and choice.shield
    assert choice.base == str(shipped_model("ppo_single")) and choice.trained_on == "paper_single"
    assert len(choice.digest) == 64
    factory, shielded, label = resolve_policy("ppo_single")
    assert (shielded, label) == (False, "ppo_single")
    pol = factory(visform_env.parallel_env("paper_single"))
    assert isinstance(pol, LearnedPolicy)
    assert resolve_policy("ppo_triangle", shield=True)[1:] == (True, "ppo_triangle+shield")


def test_model_path_label_and_bad_files(tmp_path):
    path = shipped_model("ppo_single")
    _, shielded, label = resolve_policy(f"{path}+shield")
    assert (shielded, label) == (True, f"{path.parent.name}+shield")
    junk = tmp_path / "junk" / "model.zip"
    junk.parent.mkdir()
    junk.write_text("not a model")
    with pytest.raises(ModelError, match="not an SB3 model"):
        resolve_policy(str(junk))


@pytest.mark.slow
def test_scripted_grammar_does_not_import_train():
    code = (
        "import sys, visform.baselines.registry, visform.baselines.reproduce; "
        "print([m for m in sys.modules if m == 'visform.train' or m.startswith('visform.train.')])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.slow
@pytest.mark.parametrize(("name", "shielded"), [("ppo_single", False), ("ppo_single+shield", True)])
def test_cli_evaluate_a_bundled_model(tmp_path, name, shielded):
    from typer.testing import CliRunner

    out = tmp_path / "eval"
    args = ["evaluate", "--policy", name, "--episodes", "2", "--set", "episode.duration=1"]
    res = CliRunner().invoke(app, [*args, "--out", str(out)])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["policy"] == name and m["shield"] is shielded and m["seeds"] == [10_000, 10_001]
    assert m["aggregate"]["final_formation_error"]["n"] == 2


def test_loading_a_model_sets_torch_threads(monkeypatch):
    # every evaluation path loads through load_model; torch's default (every core) made a
    # learned policy's evaluation ~50x slower than cbf on a loaded machine (issue 29)
    import torch

    before = torch.get_num_threads()
    try:
        for env, want in ((None, 1), ("2", 2), ("junk", 1), ("0", 1)):
            if env is None:
                monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
            else:
                monkeypatch.setenv("OMP_NUM_THREADS", env)
            torch.set_num_threads(3)
            resolve_policy("ppo_single")
            assert torch.get_num_threads() == want, env
    finally:
        torch.set_num_threads(before)


def test_cli_evaluate_runs_a_learned_policy_on_one_thread(tmp_path, monkeypatch):
    import torch
    from typer.testing import CliRunner

    before = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    try:
        torch.set_num_threads(2)
        args = ["evaluate", "--policy", "ppo_single", "--episodes", "1", "--no-progress"]
        args += ["--set", "episode.duration=0.5", "--out", str(tmp_path / "e")]
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 0, res.output
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_cli_unknown_policy_lists_the_learned_names(tmp_path):
    from typer.testing import CliRunner

    res = CliRunner().invoke(app, ["evaluate", "--policy", "magic"])
    assert res.exit_code == 2
    assert "unknown policy 'magic'" in res.output and "ppo_single" in res.output


def test_seed_group_orders_by_training_seed_and_is_benchmark_only(tmp_path):
    """A folder of run folders parses as one group, its models in training-seed order (read
    from each config.json); only the benchmark runs it."""
    import shutil

    from visform.baselines.registry import PolicyNameError

    src = shipped_model("ppo_single").parent
    for sub, seed in (("x", 3), ("y", 1)):
        shutil.copytree(src, tmp_path / "g" / "trials" / sub)
        cfg = tmp_path / "g" / "trials" / sub / "config.json"
        data = json.loads(cfg.read_text())
        data["train"]["seed"] = seed
        cfg.write_text(json.dumps(data))
    choice = parse_policy(f"{tmp_path / 'g'}+shield")
    assert choice.kind == "group" and choice.shield
    assert [p.split("/")[-2] for p, _ in choice.members] == ["y", "x"]
    assert choice.trained_on == "paper_single"
    with pytest.raises(PolicyNameError, match="seed group of 2 models"):
        resolve_policy(str(tmp_path / "g"))


def test_a_rewritten_config_is_read_anew_and_a_damaged_one_named(tmp_path):
    """``visform.train.policy.run_config`` reads a run's config.json once per version of the file: a
    re-trained run's new config (another seed) reorders its group within one process; a
    damaged one is a ``ModelError`` naming the file, in the registry's words and the
    loader's."""
    import shutil

    from visform.train.policy import load_model

    src = shipped_model("ppo_single").parent
    for sub, seed in (("a", 1), ("b", 2)):
        shutil.copytree(src, tmp_path / "g" / sub)
        cfg = tmp_path / "g" / sub / "config.json"
        cfg.write_text(json.dumps({**json.loads(cfg.read_text()), "train": {"seed": seed}}))
    order = lambda: [p.split("/")[-2] for p, _ in parse_policy(str(tmp_path / "g")).members]  # noqa: E731
    assert order() == ["a", "b"]
    (tmp_path / "g" / "a" / "config.json").write_text(json.dumps({"train": {"seed": 30}}))
    assert order() == ["b", "a"]
    bad = tmp_path / "g" / "b" / "config.json"
    bad.write_text("{not json")
    with pytest.raises(ModelError, match=r"config.json' is not a training config: Expecting"):
        parse_policy(str(tmp_path / "g" / "b"))
    with pytest.raises(ModelError, match=r"config.json' is not valid JSON: Expecting"):
        load_model(tmp_path / "g" / "b", trust=True)
