"""``visform.train.ppo`` (PPO behind the shield: files, checkpoints, resume, Ctrl-C, the
learner's buffer, the configuration), ``train.policy`` (loading models, bad input) and the
``train``, ``evaluate`` and ``run`` commands on a trained model.

Budgets are tiny: paper_single (one follower) with 2 s episodes, 4 copies, 64-step rollouts, so
a rollout is 256 steps and a run of 1024-2048 steps takes a second or two."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import pickle
import shutil
import subprocess
import sys
import time
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

import gymnasium as gym  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

import visform.train.hparams as hparams  # noqa: E402
import visform.train.ppo as ppo  # noqa: E402
from visform.cli import app  # noqa: E402
from visform.safety.shield import BatchedSafetyShield  # noqa: E402
from visform.train.policy import LearnedPolicy, ModelError, load_learned_policy, load_model  # noqa: E402
from visform.train.ppo import CHECKPOINT, TrainConfig, train, train_config_from  # noqa: E402
from visform_env.batched import BatchedFormationEnv  # noqa: E402
from visform_env.core import OBS_DIM  # noqa: E402
from visform_env.scenario import load_scenario  # noqa: E402

runner = CliRunner()

SHORT = ("initial.random=true", "episode.duration=2.0")
# a finite lost_timeout keeps inf out of config.json: with the default (inf) --resume is refused
# outright (see test_resume_of_a_run_with_an_infinite_field), which would hide everything else
# the resume tests check. 100 s never fires in a 2 s episode.
FINITE = SHORT + ("episode.lost_timeout=100.0",)
RUN_FILES = ("model.zip", "vecnormalize.json", "config.json", "eval.csv", "summary.json")
CKPT_FILES = ("model.zip", "vecnormalize.json", "env.json", "env.npz", "state.json", "state.npz",
              "manifest.json")  # fmt: skip
ROLLOUT = 4 * 64  # copies x n_steps x followers (paper_single: one follower)


def tiny(**kw) -> TrainConfig:
    base = {
        "sets": FINITE,
        "timesteps": 4 * ROLLOUT,
        "copies": 4,
        "n_steps": 64,
        "batch_size": 64,
        "n_epochs": 1,
        "eval_every": 2 * ROLLOUT,
        "eval_episodes": 1,
        "checkpoint_every": 2 * ROLLOUT,
    }
    base.update(kw)
    return TrainConfig(**base)


def invoke(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def _params(model) -> dict:
    """A learner's (or a loaded policy's) weights."""
    policy = getattr(model, "policy", model)
    return {k: v.detach().clone() for k, v in policy.state_dict().items()}


def _max_diff(a: dict, b: dict) -> dict[str, float]:
    assert a.keys() == b.keys()
    return {k: float((a[k] - b[k]).abs().max()) for k in a}


def _snapshot(model) -> dict:
    """What a checkpoint must restore: parameters, optimiser, normalisation, RNGs, counters."""
    vn = model.get_env()
    return {
        "params": _params(model),
        "optimizer": copy.deepcopy(model.policy.optimizer.state_dict()),
        "obs_mean": vn.obs_rms.mean.copy(),
        "obs_var": vn.obs_rms.var.copy(),
        "ret_var": vn.ret_rms.var.copy(),
        "torch_rng": torch.get_rng_state().clone(),
        "numpy_rng": np.random.get_state()[1].copy(),
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(model._n_updates),
    }


def _assert_same_snapshot(a: dict, b: dict) -> None:
    assert a["num_timesteps"] == b["num_timesteps"]
    assert a["n_updates"] == b["n_updates"]
    assert max(_max_diff(a["params"], b["params"]).values()) == 0.0
    for x, y in zip(
        a["optimizer"]["state"].values(), b["optimizer"]["state"].values(), strict=True
    ):
        for key in x:
            assert torch.equal(torch.as_tensor(x[key]), torch.as_tensor(y[key])), key
    for key in ("obs_mean", "obs_var", "ret_var", "numpy_rng"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert torch.equal(a["torch_rng"], b["torch_rng"])


# ----------------------------------------------------------------------------- one run each


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A tiny run with the shield and one without (``train(cfg, out)``)."""
    out = {}
    for name, shield in (("shield", True), ("plain", False)):
        folder = tmp_path_factory.mktemp(f"run_{name}")
        cfg = tiny(shield=shield)
        model, summary = train(cfg, folder, progress_bar=False)
        out[name] = (cfg, folder, model, summary)
    return out


@pytest.mark.training
@pytest.mark.parametrize("name", ["shield", "plain"])
def test_a_run_writes_every_file(runs, name):
    cfg, folder, model, summary = runs[name]
    for f in RUN_FILES:
        assert (folder / f).is_file(), f
    for f in CKPT_FILES:
        assert (folder / CHECKPOINT / f).is_file(), f
    assert not list(folder.rglob("*.tmp")), "atomic writes leave no temporary files"
    manifest = json.loads((folder / CHECKPOINT / "manifest.json").read_text())
    assert manifest["num_timesteps"] == cfg.timesteps == model.num_timesteps
    saved = json.loads((folder / "config.json").read_text())
    assert saved["train"]["shield"] is cfg.shield
    assert saved["train"]["timesteps"] == cfg.timesteps
    assert saved["scenario"]["episode"]["duration"] == 2.0
    assert summary == json.loads((folder / "summary.json").read_text())
    assert summary["num_timesteps"] == cfg.timesteps
    assert summary["steps_per_second"] > 0 and summary["wall_time_s"] > 0
    for key in ("final_formation_error", "min_barrier", "violation_fraction", "return"):
        assert math.isfinite(summary["final_eval"][key]), key
    # eval.csv: a header, one row per evaluation during training (at 512) and the final one
    lines = (folder / "eval.csv").read_text().splitlines()
    assert lines[0].split(",")[0] == "num_timesteps"
    steps = [int(line.split(",")[0]) for line in lines[1:]]
    assert steps == [2 * ROLLOUT, cfg.timesteps]
    assert all(len(line.split(",")) == len(lines[0].split(",")) for line in lines)


@pytest.mark.training
def test_shield_in_the_loop_means_no_training_violations(runs):
    _, _, _, summary = runs["shield"]
    assert summary["train_violations"] == 0
    assert summary["train_violation_rate"] == 0.0
    assert summary["final_eval"]["violation_fraction"] == 0.0
    assert summary["final_eval"]["intervention_rate"] > 0.0  # the shield did work


@pytest.mark.training
def test_without_shield_nothing_is_filtered(runs):
    _, folder, _, summary = runs["plain"]
    assert summary["final_eval"]["intervention_rate"] == 0.0
    assert json.loads((folder / "config.json").read_text())["train"]["shield"] is False


@pytest.mark.training
def test_saved_model_and_stats_are_the_trained_ones(runs):
    cfg, folder, model, _ = runs["shield"]
    loaded, obs_rms, clip_obs, train_config = load_model(folder / "model.zip")
    assert max(_max_diff(_params(model), _params(loaded)).values()) == 0.0
    vn = model.get_env()
    np.testing.assert_array_equal(obs_rms[0], vn.obs_rms.mean)
    np.testing.assert_array_equal(obs_rms[1], vn.obs_rms.var)
    assert clip_obs == vn.clip_obs
    assert train_config["train"] == json.loads(json.dumps(cfg.to_dict()))
    # the folder itself works as the path too
    assert load_model(folder)[0].observation_space.shape == (OBS_DIM,)


@pytest.mark.training
def test_learned_policy_normalises_with_the_training_statistics(runs):
    _, folder, model, _ = runs["shield"]
    vn = model.get_env()  # the statistics it was trained with (vecnormalize.json holds them)
    env = BatchedFormationEnv(load_scenario("paper_single", SHORT), 3)
    pol = load_learned_policy(folder / "model.zip")(env)
    assert isinstance(pol, LearnedPolicy)
    obs, _ = env.reset(seed=0)
    flat = obs.reshape(-1, OBS_DIM)
    np.testing.assert_allclose(pol.normalize(flat), vn.normalize_obs(flat), rtol=1e-6)
    assert not np.allclose(pol.normalize(flat), flat)  # the statistics are not the identity
    act = pol.act_batch(obs)
    want, _ = model.predict(vn.normalize_obs(flat), deterministic=True)
    np.testing.assert_allclose(act.reshape(-1, 2), np.clip(want, -1, 1), atol=1e-6)
    assert act.shape == (3, 1, 2) and act.dtype == np.float32


# ----------------------------------------------------------------------------- resume


N, HALF = 8 * ROLLOUT, 4 * ROLLOUT  # 2048 and 1024: a checkpoint lands at HALF


def resume_cfg(**kw) -> TrainConfig:
    return tiny(**{"timesteps": N, "n_epochs": 2, "eval_every": HALF, "checkpoint_every": HALF,
                   **kw})  # fmt: skip


class _Spy:
    """Wraps ``save_checkpoint``/``restore_checkpoint``: snapshots at a step, or a Ctrl-C right
    after the checkpoint at that step is written."""

    def __init__(self, mp: pytest.MonkeyPatch, at: int, interrupt: bool = False):
        self.at, self.interrupt = at, interrupt
        self.saved: dict | None = None
        self.loaded: dict | None = None
        save, load = ppo.save_checkpoint, ppo.restore_checkpoint

        def spy_save(model, folder, *identity):
            save(model, folder, *identity)
            if model.num_timesteps == self.at and self.saved is None:
                self.saved = _snapshot(model)
                if interrupt:
                    raise KeyboardInterrupt

        def spy_load(folder, *args):
            model, verified = load(folder, *args)
            self.loaded = _snapshot(model)
            return model, verified

        mp.setattr(ppo, "save_checkpoint", spy_save)
        mp.setattr(ppo, "restore_checkpoint", spy_load)


@pytest.fixture(scope="module")
def resumed(tmp_path_factory):
    """Uninterrupted runs to N, a run Ctrl-C'd at N/2 and resumed through the CLI, and a run
    of N/2 resumed to N (constant learning rate)."""
    res = {}
    with pytest.MonkeyPatch.context() as mp:
        cfg = resume_cfg()
        spy = _Spy(mp, HALF)
        res["whole"] = train(cfg, tmp_path_factory.mktemp("whole"), progress_bar=False)[0]
        res["whole_at_half"] = spy.saved
    with pytest.MonkeyPatch.context() as mp:
        spy = _Spy(mp, HALF, interrupt=True)
        folder = tmp_path_factory.mktemp("interrupted")
        with pytest.raises(KeyboardInterrupt) as exc:
            train(cfg, folder, progress_bar=False)
        res["interrupt_message"] = str(exc.value)
        res["interrupted_files"] = sorted(p.name for p in folder.iterdir())
        res["interrupted_manifest"] = json.loads(
            (folder / CHECKPOINT / "manifest.json").read_text()
        )
        res["cli"] = invoke("train", "--resume", folder, "--no-progress")
        res["resumed_at_start"] = spy.loaded
        res["interrupted_folder"] = folder
        res["resumed"] = load_model(folder / "model.zip")[0] if res["cli"].exit_code == 0 else None
    const = resume_cfg(lr_schedule="constant")
    res["whole_const"] = train(const, tmp_path_factory.mktemp("const"), progress_bar=False)[0]
    folder = tmp_path_factory.mktemp("halves")
    train(dataclasses.replace(const, timesteps=HALF), folder, progress_bar=False)
    res["halves"] = train(const, folder, resume=True, progress_bar=False)[0]
    return res


@pytest.mark.training
def test_ctrl_c_keeps_a_checkpoint_and_says_how_to_resume(resumed):
    msg = resumed["interrupt_message"]
    folder = resumed["interrupted_folder"]
    assert "visform train --resume" in msg and str(folder) in msg
    assert f"step {HALF}" in msg
    assert resumed["interrupted_manifest"]["num_timesteps"] == HALF
    assert "summary.json" not in resumed["interrupted_files"]


@pytest.mark.training
def test_resume_continues_from_the_checkpoint(resumed):
    res = resumed["cli"]
    assert res.exit_code == 0, res.output
    summary = json.loads((resumed["interrupted_folder"] / "summary.json").read_text())
    assert summary["num_timesteps"] == N
    # everything the checkpoint holds comes back exactly: parameters, Adam's moments,
    # normalisation statistics, the global RNGs, the counters
    _assert_same_snapshot(resumed["resumed_at_start"], resumed["whole_at_half"])
    steps = [int(x.split(",")[0]) for x in
             (resumed["interrupted_folder"] / "eval.csv").read_text().splitlines()[1:]]  # fmt: skip
    assert steps[-1] == N


@pytest.mark.training
def test_resume_after_ctrl_c_equals_the_uninterrupted_run(resumed):
    assert resumed["resumed"] is not None
    diff = _max_diff(_params(resumed["whole"]), _params(resumed["resumed"]))
    assert max(diff.values()) <= 1e-6, diff


@pytest.mark.training
def test_half_then_resume_equals_the_whole_run(resumed):
    """Constant learning rate: a linear schedule runs to zero at the configured total, so a
    run configured for N/2 and extended to N follows another schedule by design."""
    diff = _max_diff(_params(resumed["whole_const"]), _params(resumed["halves"]))
    assert max(diff.values()) <= 1e-6, diff


@pytest.mark.training
def test_the_checkpoint_hook_sees_each_checkpoint_while_it_is_that_steps(tmp_path):
    """``on_checkpoint`` (what a Ray Tune trial copies its reports from) runs in the trainer's
    thread after each periodic checkpoint and that step's evaluation, before training goes
    on: the folder on disk is that step's, its evaluation row already written."""
    seen = []

    def hook(step: int) -> None:
        manifest = json.loads((tmp_path / "run" / CHECKPOINT / "manifest.json").read_text())
        evals = tmp_path / "run" / "eval.csv"
        rows = evals.read_text().splitlines()[1:] if evals.is_file() else []
        seen.append((step, manifest["num_timesteps"], [int(r.split(",")[0]) for r in rows]))

    cfg = tiny()  # checkpoints at 0 and 512 (the final one at 1024 is not periodic)
    train(cfg, tmp_path / "run", progress_bar=False, on_checkpoint=hook)
    assert seen == [(0, 0, []), (2 * ROLLOUT, 2 * ROLLOUT, [2 * ROLLOUT])]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A run to N and its final checkpoint loaded back."""
    cfg = resume_cfg(eval_every=0)
    folder = tmp_path_factory.mktemp("finished")
    model, _ = train(cfg, folder, progress_bar=False)
    return model, ppo.load_checkpoint(folder / CHECKPOINT, cfg), cfg


@pytest.mark.training
def test_checkpoint_restores_the_last_observation(finished):
    model, loaded, _ = finished
    assert loaded._last_obs is not None
    np.testing.assert_array_equal(loaded._last_obs, model._last_obs)
    np.testing.assert_array_equal(loaded._last_episode_starts, model._last_episode_starts)


@pytest.mark.training
def test_checkpoint_restores_the_reward_normalisation_state(finished):
    model, loaded, _ = finished
    assert np.any(model.get_env().returns != 0)  # mid-episode (512 steps, 40-step episodes)
    np.testing.assert_array_equal(loaded.get_env().returns, model.get_env().returns)


@pytest.mark.training
def test_checkpoint_restores_parameters_env_counters_and_stats(finished):
    model, loaded, _ = finished
    assert loaded.num_timesteps == model.num_timesteps
    assert max(_max_diff(_params(model), _params(loaded)).values()) == 0.0
    a, b = model.get_env(), loaded.get_env()
    np.testing.assert_array_equal(a.obs_rms.mean, b.obs_rms.mean)
    np.testing.assert_array_equal(a.ret_rms.var, b.ret_rms.var)
    assert a.venv.violations == b.venv.violations and a.venv.steps == b.venv.steps
    np.testing.assert_array_equal(a.venv.env.state.poses, b.venv.env.state.poses)


@pytest.mark.training
def test_resume_of_a_run_with_an_infinite_field(tmp_path):
    cfg = tiny(sets=SHORT, timesteps=ROLLOUT, eval_every=0, checkpoint_every=ROLLOUT)
    train(cfg, tmp_path / "run", progress_bar=False)
    model, summary = train(
        dataclasses.replace(cfg, timesteps=2 * ROLLOUT), tmp_path / "run", resume=True,
        progress_bar=False,
    )  # fmt: skip
    assert summary["num_timesteps"] == 2 * ROLLOUT


# ----------------------------------------------------------------------------- refusals


@pytest.mark.training
@pytest.mark.parametrize(
    "change, field",
    [
        ({"scenario": "paper_triangle"}, "train.scenario"),
        ({"seed": 1}, "train.seed: was 0, now 1"),
        ({"n_steps": 32}, "train.n_steps"),
        ({"sets": FINITE + ("leader.speed=0.5",)}, "scenario.leader.speed"),
    ],
)
def test_resume_refuses_another_configuration(runs, change, field):
    cfg, folder, _, _ = runs["shield"]
    before = (folder / "config.json").read_text()
    with pytest.raises(ValueError, match="different configuration") as exc:
        train(dataclasses.replace(cfg, **change), folder, resume=True, progress_bar=False)
    assert field in str(exc.value)
    assert (folder / "config.json").read_text() == before  # refused before touching anything


@pytest.mark.training
def test_resume_names_only_the_differing_fields(runs):
    cfg, folder, _, _ = runs["shield"]
    with pytest.raises(ValueError) as exc:
        train(dataclasses.replace(cfg, seed=3), folder, resume=True, progress_bar=False)
    differences = str(exc.value).split("different configuration: ", 1)[1].split("; ")
    assert differences == ["train.seed: was 0, now 3"]


@pytest.mark.training
def test_resume_refuses_a_folder_that_is_not_a_run(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no config.json"):
        train(tiny(), tmp_path / "empty", resume=True, progress_bar=False)
    with pytest.raises(ValueError, match="no config.json"):
        train_config_from(tmp_path / "empty" / "config.json")
    res = invoke("train", "--resume", tmp_path / "empty", "--no-progress")
    assert res.exit_code == 2
    assert "no config.json" in res.stderr and "Traceback" not in res.output


@pytest.mark.training
def test_resume_refuses_a_run_without_a_complete_checkpoint(runs, tmp_path):
    _, folder, _, _ = runs["shield"]
    (tmp_path / "run").mkdir()
    shutil.copy(folder / "config.json", tmp_path / "run" / "config.json")
    with pytest.raises(ValueError, match="manifest.json"):
        train(runs["shield"][0], tmp_path / "run", resume=True, progress_bar=False)


@pytest.mark.training
def test_a_new_run_refuses_a_folder_with_a_run(runs):
    cfg, folder, _, _ = runs["shield"]
    before = (folder / "summary.json").read_text()
    with pytest.raises(ValueError, match="already holds a training run"):
        train(cfg, folder, progress_bar=False)
    assert (folder / "summary.json").read_text() == before


@pytest.mark.training
def test_ctrl_c_without_checkpoints_is_still_a_keyboard_interrupt(tmp_path, monkeypatch):
    def learn(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(PPO, "learn", learn)
    with pytest.raises(KeyboardInterrupt, match="checkpoint"):
        train(tiny(checkpoint_every=0), tmp_path / "run", progress_bar=False)


@pytest.mark.training
def test_ctrl_c_in_the_cli_exits_130_with_the_resume_hint(tmp_path, monkeypatch):
    save = ppo.save_checkpoint

    def save_then_interrupt(model, folder, *identity):
        save(model, folder, *identity)
        raise KeyboardInterrupt

    monkeypatch.setattr(ppo, "save_checkpoint", save_then_interrupt)
    out = tmp_path / "run"
    res = invoke("train", "--timesteps", 1024, "--hp", "copies=4", "--hp", "n_steps=64",
                 "--hp", "batch_size=64", "--set", "episode.duration=2.0",
                 "--no-progress", "--out", out)  # fmt: skip
    assert res.exit_code == 130, res.output
    assert "--resume" in res.stderr and "step 0" in res.stderr
    assert (out / CHECKPOINT / "manifest.json").is_file()


# ----------------------------------------------------------------------------- the buffer


class _Recorder(BaseCallback):
    """After the other callbacks: what the step proposed, applied and stored; at the end of
    each rollout the buffer and the log-probs of its actions under the (unchanged) policy."""

    def __init__(self):
        super().__init__()
        self.rollouts: list[dict] = []
        self._steps: list[tuple] = []

    def _on_rollout_start(self) -> None:
        self._steps = []

    def _on_step(self) -> bool:
        loc = self.locals
        applied = np.stack([i["applied_action"] for i in loc["infos"]])
        self._steps.append((loc["clipped_actions"].copy(), applied, loc["actions"].copy()))
        return True

    def _on_rollout_end(self) -> None:
        buf = self.model.rollout_buffer
        with torch.no_grad():
            _, logp, _ = self.model.policy.evaluate_actions(
                torch.as_tensor(buf.observations.reshape(-1, OBS_DIM)),
                torch.as_tensor(buf.actions.reshape(-1, 2)),
            )
        self.rollouts.append(
            {
                "actions": buf.actions.copy(),
                "log_probs": buf.log_probs.copy(),
                "recomputed": logp.numpy().reshape(buf.log_probs.shape),
                "proposed": np.stack([s[0] for s in self._steps]),
                "applied": np.stack([s[1] for s in self._steps]),
                "step_actions": np.stack([s[2] for s in self._steps]),
            }
        )


def _record(tmp_path, monkeypatch, **kw) -> list[dict]:
    rec = _Recorder()
    make = ppo._callbacks
    monkeypatch.setattr(ppo, "_callbacks", lambda *a, **k: [*make(*a, **k), rec])
    cfg = tiny(timesteps=2 * ROLLOUT, eval_every=0, checkpoint_every=0, **kw)
    train(cfg, tmp_path / "run", progress_bar=False)
    assert len(rec.rollouts) == 2
    return rec.rollouts


@pytest.mark.training
def test_the_buffer_keeps_the_sampled_action(tmp_path, monkeypatch):
    """The learner's buffer holds what it sampled, not the shield's output: nothing writes
    into SB3's rollout."""
    for r in _record(tmp_path, monkeypatch, shield=True):
        np.testing.assert_array_equal(r["actions"], r["step_actions"].reshape(r["actions"].shape))
        np.testing.assert_allclose(r["log_probs"], r["recomputed"], atol=1e-5)
        flat = r["actions"].reshape(-1, 2)
        assert np.abs(flat - r["applied"].reshape(-1, 2)).max() > 1e-3


def test_the_applied_mode_is_refused_saying_why():
    with pytest.raises(ValueError, match=r"train\.learn_from: expected 'proposed' \(the 'applied' "
                       r"mode.*was removed.*collapsed.*got 'applied'"):
        TrainConfig(learn_from="applied")


# ----------------------------------------------------------------------------- configuration


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"learn_from": "both"}, "train.learn_from"),
        ({"lr_schedule": "cosine"}, "train.lr_schedule"),
        ({"timesteps": 0}, "train.timesteps"),
        ({"copies": 2.0}, "train.copies"),
        ({"n_steps": -1}, "train.n_steps"),
        ({"batch_size": 0}, "train.batch_size"),
        ({"n_epochs": 0}, "train.n_epochs"),
        ({"eval_episodes": 0}, "train.eval_episodes"),
        ({"torch_threads": 0}, "train.torch_threads"),
        ({"eval_every": -1}, "train.eval_every"),
        ({"checkpoint_every": 1.5}, "train.checkpoint_every"),
        ({"shield_penalty": -0.1}, "train.shield_penalty"),
        ({"shield_penalty": float("nan")}, "train.shield_penalty"),
        ({"gamma": 0.0}, "train.gamma"),
        ({"gamma": 1.5}, "train.gamma"),
        ({"algorithm": "td3"}, "train.algorithm"),
        ({"residual_scale": 1.5}, "train.residual_scale"),
        ({"residual_scale": -0.1}, "train.residual_scale"),
        ({"late_window": 0.0}, "train.late_window"),
        ({"tau": 0.0}, "train.tau"),
    ],
)
def test_train_config_validation_names_the_field(kw, field):
    with pytest.raises(ValueError, match="expected") as exc:
        TrainConfig(**kw)
    assert str(exc.value).startswith(field)
    assert repr(next(iter(kw.values()))) in str(exc.value)


def test_bad_gae_lambda_is_named():
    with pytest.raises(ValueError, match=r"train\.gae_lambda.*1\.5"):
        TrainConfig(gae_lambda=1.5)


@pytest.mark.parametrize(
    "kw",
    [
        {"learning_rate": 0.0},
        {"learning_rate": float("nan")},
        {"clip_range": 0.0},
        {"net_arch": (0,)},
        {"batch_size": 1},
    ],
    ids=["lr0", "lr_nan", "clip0", "net_arch0", "batch1"],
)
def test_unvalidated_hyper_parameters(kw):
    name = next(iter(kw))
    with pytest.raises(ValueError, match=f"train.{name}"):
        TrainConfig(**kw)


def test_train_config_from_hp_and_fields():
    cfg = train_config_from(None, hp=["n_steps=64", "net_arch=[32, 32]", "learn_from=proposed"])
    assert cfg.n_steps == 64 and cfg.net_arch == (32, 32) and cfg.learn_from == "proposed"
    assert cfg.batch_size == TrainConfig().batch_size
    cfg = train_config_from(None, base=tiny(), seed=5, timesteps=None, sets=["leader.speed=0.5"])
    assert cfg.seed == 5 and cfg.timesteps == tiny().timesteps  # None fields are ignored
    assert cfg.sets == FINITE + ("leader.speed=0.5",)
    with pytest.raises(ValueError, match="train.n_steps"):
        train_config_from(None, hp=["n_steps=0"])  # the dataclass validates the value


def test_train_config_from_refuses_unknown_hp_names():
    with pytest.raises(ValueError, match="--hp 'nsteps=64': unknown field") as exc:
        train_config_from(None, hp=["nsteps=64"])
    assert "n_steps" in str(exc.value)  # the valid names are listed
    with pytest.raises(ValueError, match="expected section.field=value"):
        train_config_from(None, hp=["n_steps"])


@pytest.mark.training
def test_train_config_round_trips_through_config_json(runs):
    cfg, folder, _, _ = runs["shield"]
    assert train_config_from(folder / "config.json") == cfg
    assert train_config_from(folder / "config.json", timesteps=5000).timesteps == 5000


def test_linear_schedule_runs_to_zero():
    from visform.train.algorithms import learning_rate

    sched = learning_rate(TrainConfig(learning_rate=1e-3))
    assert sched(1.0) == 1e-3 and sched(0.5) == 5e-4 and sched(0.0) == 0.0
    assert pickle.loads(pickle.dumps(sched))(0.25) == 2.5e-4
    assert learning_rate(TrainConfig(lr_schedule="constant", learning_rate=1e-3)) == 1e-3


# ----------------------------------------------------------------------------- the CLI


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run"
    res = invoke(
        "train", "--scenario", "paper_single", "--timesteps", 2048,
        "--hp", "copies=4", "--hp", "n_steps=64", "--hp", "batch_size=64", "--hp", "n_epochs=1",
        "--hp", "eval_every=0", "--hp", "eval_episodes=1", "--hp", "checkpoint_every=1024",
        "--set", "episode.duration=2.0", "--no-progress", "--out", out,
    )  # fmt: skip
    return out, res


@pytest.mark.training
def test_cli_train(cli_run):
    out, res = cli_run
    assert res.exit_code == 0, res.output
    assert "trained 2048 steps" in res.stdout and "model.zip" in res.stdout
    for f in ("model.zip", "vecnormalize.json", "config.json", "summary.json"):
        assert (out / f).is_file(), f
    train_cfg = json.loads((out / "config.json").read_text())["train"]
    assert train_cfg["copies"] == 4 and train_cfg["n_steps"] == 64 and train_cfg["shield"]
    assert train_cfg["sets"] == ["initial.random=true", "episode.duration=2.0"]
    assert json.loads((out / "summary.json").read_text())["train_violations"] == 0


@pytest.mark.training
def test_cli_train_refuses_unknown_hp(tmp_path):
    res = invoke("train", "--hp", "nsteps=64", "--no-progress", "--out", tmp_path / "x")
    assert res.exit_code == 2
    assert "unknown field" in res.stderr and "Traceback" not in res.output
    assert not (tmp_path / "x").exists()


@pytest.mark.training
def test_cli_evaluate_writes_aggregate_metrics(cli_run, tmp_path):
    out, _ = cli_run
    res = invoke("evaluate", "--policy", out / "model.zip", "--shield", "--scenario",
                 "paper_single", "--episodes", 2, "--out", tmp_path)  # fmt: skip
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["shield"] is True and m["seeds"] == [10_000, 10_001] and len(m["episodes"]) == 2
    assert m["scenario"] == "paper_single" and "+shield" in m["policy"]
    for key in ("final_formation_error", "rms_formation_error", "min_barrier",
                "violation_fraction", "return", "intervention_rate"):  # fmt: skip
        a = m["aggregate"][key]
        assert a["n"] == 2
        assert math.isfinite(a["mean"]) and a["ci_low"] <= a["mean"] <= a["ci_high"], key
        assert a["mean"] == pytest.approx(np.mean([e[key] for e in m["episodes"]]))
    assert m["aggregate"]["violation_fraction"]["mean"] == 0.0


@pytest.mark.training
def test_cli_run_with_a_learned_policy(cli_run, tmp_path):
    out, _ = cli_run
    res = invoke("run", "--policy", out / "model.zip", "--shield", "--set",
                 "episode.duration=2.0", "--out", tmp_path)  # fmt: skip
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["shield"] is True and m["steps"] == 40
    assert m["violation_fraction"] == 0.0
    assert (tmp_path / "timeseries.csv").is_file()


# ----------------------------------------------------------------------------- bad models


class _BoxEnv(gym.Env):
    def __init__(self, obs_dim: int, act_dim: int):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(self.observation_space.shape, np.float32), {}

    def step(self, action):
        return np.zeros(self.observation_space.shape, np.float32), 0.0, False, False, {}


def _bad_model(kind: str, folder: Path, good: Path) -> Path:
    path = folder / kind / "model.zip"
    path.parent.mkdir(parents=True)
    if kind == "missing":
        pass
    elif kind == "random_bytes":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "zip_not_sb3":
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("hello.txt", "not a model")
    elif kind == "bad_data":
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("data", "{not json")
    elif kind == "truncated":
        blob = good.read_bytes()
        path.write_bytes(blob[: len(blob) // 2])
    elif kind == "pendulum_obs":  # Pendulum-v1's spaces: obs Box(3,), action Box(1,)
        PPO("MlpPolicy", _BoxEnv(3, 1), n_steps=64, batch_size=64, device="cpu").save(path)
    elif kind == "wrong_action":
        PPO("MlpPolicy", _BoxEnv(OBS_DIM, 3), n_steps=64, batch_size=64, device="cpu").save(path)
    elif kind == "bad_stats":
        shutil.copy(good, path)
        (path.parent / "vecnormalize.json").write_bytes(b"garbage")
    return path


BAD = {
    "missing": "model file not found",
    "random_bytes": "not an SB3 model",
    "zip_not_sb3": "cannot load",
    "bad_data": "cannot load",
    "truncated": "not an SB3 model|cannot load",  # depending on where the cut falls
    "pendulum_obs": "observation space",
    "wrong_action": "action space",
    "bad_stats": "normalisation statistics",
}


@pytest.mark.training
@pytest.mark.parametrize("kind", list(BAD))
def test_bad_model_files_raise_model_error(kind, tmp_path, cli_run):
    path = _bad_model(kind, tmp_path, cli_run[0] / "model.zip")
    with pytest.raises(ModelError, match=BAD[kind]) as exc:
        load_model(path)
    assert str(path) in str(exc.value) or str(path.parent) in str(exc.value)
    with pytest.raises(ModelError):
        load_learned_policy(path)


@pytest.mark.training
@pytest.mark.parametrize("kind", ["missing", "random_bytes", "zip_not_sb3", "pendulum_obs"])
@pytest.mark.parametrize("command", ["run", "evaluate"])
def test_bad_model_through_the_cli_is_a_message_not_a_traceback(kind, command, tmp_path,
                                                                 cli_run):  # fmt: skip
    path = _bad_model(kind, tmp_path, cli_run[0] / "model.zip")
    res = invoke(command, "--policy", path, "--out", tmp_path / "out")
    assert res.exit_code not in (0, 1), res.output  # 1 would be an uncaught exception
    assert isinstance(res.exception, SystemExit)
    assert "error:" in res.stderr and BAD[kind] in res.stderr
    assert "Traceback" not in res.output
    assert not (tmp_path / "out" / "metrics.json").exists()


@pytest.mark.training
def test_a_model_without_its_statistics_warns(tmp_path, cli_run):
    from visform.train.policy import MissingStatsWarning
    from visform_env.io import write_manifest

    folder = tmp_path / "run"
    folder.mkdir()
    for name in ("model.zip", "config.json"):
        shutil.copy(cli_run[0] / name, folder / name)
    write_manifest(folder, ["model.zip", "config.json"])
    with pytest.warns(MissingStatsWarning, match="no vecnormalize.json.*unnormalised"):
        _, obs_rms, _, _ = load_model(folder / "model.zip")
    assert obs_rms is None
    data = json.loads((folder / "config.json").read_text())
    data["train"]["normalize_obs"] = False  # trained without: nothing is missing
    (folder / "config.json").write_text(json.dumps(data))
    write_manifest(folder, ["model.zip", "config.json"])
    with warnings.catch_warnings():
        warnings.simplefilter("error", MissingStatsWarning)
        load_model(folder / "model.zip")


def test_a_folder_without_a_model(tmp_path):
    with pytest.raises(ModelError, match="model file not found"):
        load_model(tmp_path)


# ----------------------------------------------------------------------------- shipped models

MODELS = Path(__file__).resolve().parent.parent / "train" / "models"


def _shipped(name: str) -> Path:
    path = MODELS / name / "model.zip"
    if not path.is_file():
        pytest.skip(f"{path} is not there (yet)")
    return path


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper_single", "paper_triangle"])
def test_shipped_model_loads_and_acts(name):
    path = _shipped(name)
    model, obs_rms, clip_obs, _ = load_model(path)
    env = BatchedSafetyShield(BatchedFormationEnv(name, 2, autoreset=False))
    pol = load_learned_policy(path)(env)
    obs, _ = env.reset(seed=0)
    for _ in range(20):
        act = pol.act_batch(obs)
        assert act.shape == (2, env.n_followers, 2) and act.dtype == np.float32
        assert np.isfinite(act).all() and np.all(np.abs(act) <= 1.0)
        obs, *_ = env.step(act)
    if (path.parent / "vecnormalize.json").is_file():
        assert obs_rms is not None
        mean, var = obs_rms
        flat = obs.reshape(-1, OBS_DIM)
        want = np.clip((flat - mean) / np.sqrt(var + pol.epsilon), -clip_obs, clip_obs)
        np.testing.assert_allclose(pol.normalize(flat), want, rtol=1e-6)
        raw, _ = model.predict(want, deterministic=True)
        np.testing.assert_allclose(pol.act_batch(obs).reshape(-1, 2), np.clip(raw, -1, 1),
                                   atol=1e-6)  # fmt: skip


@pytest.mark.parametrize("scenario", ["paper_single", "wedge10"])
def test_shipped_generalist_is_residual_and_serves_any_formation(scenario):
    from visform.train.residual import ResidualPolicy

    path = _shipped("generalist")
    env = BatchedSafetyShield(BatchedFormationEnv(scenario, 2, autoreset=False))
    pol = load_learned_policy(path)(env)
    assert isinstance(pol, ResidualPolicy)  # config.json: train.policy = "residual"
    obs, _ = env.reset(seed=0)
    pol.reset()
    for _ in range(5):
        act = pol.act_batch(obs)
        assert act.shape == (2, env.n_followers, 2) and np.all(np.abs(act) <= 1.0)
        obs, *_ = env.step(act)


@pytest.mark.slow
def test_shipped_model_evaluates_through_the_cli(tmp_path):
    path = _shipped("paper_single")
    res = invoke("evaluate", "--policy", path, "--shield", "--episodes", 2, "--out", tmp_path)
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["shield"] is True and len(m["episodes"]) == 2
    assert math.isfinite(m["aggregate"]["final_formation_error"]["mean"])


def test_hp_docs_cover_every_train_config_field():
    docs = hparams.hp_docs()
    assert list(docs) == [f.name for f in dataclasses.fields(TrainConfig)]
    assert all(isinstance(d, str) and d.strip() for d in docs.values())
    assert "discount" in docs["gamma"]


@pytest.mark.training
def test_a_second_run_into_a_folder_in_use_is_refused_at_once(tmp_path):
    """Two ``visform train`` into one --out: the second is refused before any work, naming
    the first's pid (the lock is the OS's: released when its holder exits or dies)."""
    import fcntl

    out = tmp_path / "run"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, sys, time; fh = open(sys.argv[1], 'a+'); "
        "fcntl.flock(fh, fcntl.LOCK_EX); fh.write('4242\\n'); fh.flush(); time.sleep(60)"),
        str(out / ".lock")])  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while not (out / ".lock").exists() or not (out / ".lock").read_text():
            assert time.monotonic() < deadline
            time.sleep(0.05)
        with pytest.raises(ValueError, match=r"in use by another training run \(pid 4242\)"):
            train(tiny(timesteps=ROLLOUT), out, progress_bar=False)
        assert not (out / "config.json").exists()
    finally:
        holder.kill()
        holder.wait()
    with open(out / ".lock") as fh:  # released with its holder
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
