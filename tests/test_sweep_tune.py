"""``visform sweep`` on Ray Tune (``visform.train.sweep.tune``) and what reaches its workers.

Fast (no Ray started): the Tune options, the random search, trial keys that hash the scenario's
contents, the scenario laid out on a worker from the driver's bytes, the storage URI, the code
version workers compare, the signing key from ``VISFORM_KEY``. Slow (``ray``): an ASHA sweep
over 8 trials killed mid-run (SIGKILL to the driver and every process under it) and resumed
with ``--resume``: the trials finished before the kill are kept, not rerun; an interrupted one
continues from the newest complete checkpoint its storage folder held at the kill (which Tune's
saved experiment state may not list yet).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import alive, descendants
from test_distributed import TINY  # a trainer run of a few seconds

from visform.train.distributed import CodeMismatch, check_code, code_version, source_digest
from visform.train.ppo import TrainConfig
from visform.train.sweep.run import SweepError, SweepSpec, plan_sweep, run_sweep
from visform.train.sweep.tune import TuneOptions, TuneSweepError, eval_every, storage_of
from visform_env.io import KEY_TEXT_ENV, SigningKeyError, signing_key

ROOT = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------- options


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"scheduler": "hyperband"}, "scheduler: expected one of fifo, asha, pbt"),
        ({"scheduler": "pbt", "reports": 1}, "pbt: needs reports >= 2"),
        ({"metric": "reward"}, "metric: expected one of final_formation_error"),
        ({"mode": "up"}, "mode: expected min or max"),
        ({"reports": 0}, "reports: expected an integer >= 1"),
        ({"max_concurrent": 0}, "max_concurrent: expected an integer >= 1"),
        ({"scheduler": "asha", "reports": 1}, "asha: needs reports >= 2"),
    ],
)
def test_bad_tune_options_are_named(kwargs, match):
    with pytest.raises(TuneSweepError, match=match):
        TuneOptions(**kwargs)


def test_tune_options_need_the_ray_backend(tmp_path):
    spec = SweepSpec(("learning_rate=1e-3",), base=TINY)
    with pytest.raises(SweepError, match="Tune options.*need --backend ray"):
        run_sweep(spec, tmp_path / "o", backend="local", tune=TuneOptions(scheduler="asha"))


@pytest.mark.parametrize("axis", ["gamma=0.9,0.99", "net_arch=[64],[32]", "noise.pixel_std=0,1"])
def test_pbt_refuses_an_axis_it_cannot_perturb(tmp_path, axis):
    spec = SweepSpec(("learning_rate=1e-3,3e-4", axis), base=TINY)
    name = axis.partition("=")[0]
    with pytest.raises(TuneSweepError, match=rf"--grid {name} is not a hyper-parameter PBT"):
        run_sweep(spec, tmp_path / "o", backend="ray", tune=TuneOptions(scheduler="pbt"))
    assert not (tmp_path / "o").exists()  # before any work


def _optimizer_lr(model_zip: Path) -> float:
    """The learning rate SB3's Adam last stepped with, from a saved model (its own file)."""
    import io
    import zipfile

    import torch

    with zipfile.ZipFile(model_zip) as z:
        state = torch.load(io.BytesIO(z.read("policy.optimizer.pth")), weights_only=True)
    return state["param_groups"][0]["lr"]


def test_a_pbt_restore_changes_exactly_the_mutable_hyperparameters(tmp_path):
    """The trainer's side of a PBT exploit: a checkpoint trained under one learning rate
    continues under another (the learner steps with the new one), and a change of anything
    outside ``MUTABLE`` is refused, naming the field."""
    from visform.train.ppo import MUTABLE, train

    cfg = TrainConfig(**{**TINY.to_dict(), "sets": TINY.sets, "timesteps": 256,
                         "checkpoint_every": 256, "lr_schedule": "constant"})  # fmt: skip
    run = tmp_path / "run"
    train(cfg, run, progress_bar=False)
    assert _optimizer_lr(run / "model.zip") == cfg.learning_rate
    more = {**cfg.to_dict(), "sets": cfg.sets, "timesteps": 512, "learning_rate": 1e-3,
            "ent_coef": 0.01}  # fmt: skip
    with pytest.raises(ValueError, match=r"train.ent_coef: was 0.0, now 0.01; train.learning"):
        train(TrainConfig(**more), run, resume=True, progress_bar=False)  # not a PBT restore
    bad = TrainConfig(**{**more, "gamma": 0.9})
    with pytest.raises(ValueError, match=r"train.gamma: was 0.99, now 0.9 \(a PBT restore may "
                       r"change only learning_rate, clip_range, ent_coef"):  # fmt: skip
        train(bad, run, resume=True, progress_bar=False, mutable=True)
    model, summary = train(TrainConfig(**more), run, resume=True, progress_bar=False,
                           mutable=True)  # fmt: skip
    assert summary["num_timesteps"] == 512 and model.ent_coef == 0.01
    assert _optimizer_lr(run / "model.zip") == 1e-3  # trained on with the new value
    assert json.loads((run / "config.json").read_text())["train"]["learning_rate"] == 1e-3
    assert set(MUTABLE["ppo"]) >= {"learning_rate", "clip_range", "ent_coef"}


def test_eval_every_gives_the_reports():
    assert eval_every(1024, 4) == 256
    assert eval_every(1000, 3) == 334  # rounded up: never more reports than asked


def test_storage_folder_and_uri(tmp_path):
    path, fs = storage_of(TuneOptions(), tmp_path)
    assert path == str((tmp_path / "tune").resolve()) and fs is None
    path, fs = storage_of(TuneOptions(storage=f"file://{tmp_path}/store"), tmp_path)
    assert path == f"{tmp_path}/store" and type(fs).__name__ == "LocalFileSystem"
    with pytest.raises(TuneSweepError, match="--storage 'nosuch://x'"):
        storage_of(TuneOptions(storage="nosuch://x"), tmp_path)


# ----------------------------------------------------------------------------- plans


def test_random_search_is_seeded_and_validated(tmp_path):
    spec = SweepSpec(
        ("learning_rate=loguniform(1e-5,1e-3)", "n_epochs=1,2", "noise.pixel_std=uniform(0,2)"),
        seeds=(0, 1), base=TINY, samples=3, search_seed=7,
    )  # fmt: skip
    a, b = plan_sweep(spec, tmp_path), plan_sweep(spec, tmp_path)
    assert [t.key for t in a.trials] == [t.key for t in b.trials]
    assert len(a.trials) == 6  # 3 draws x 2 seeds
    for t in a.trials:
        p = dict(t.params)
        assert 1e-5 <= p["learning_rate"] <= 1e-3 and p["n_epochs"] in (1, 2)
        assert 0 <= p["noise.pixel_std"] <= 2
        assert f"noise.pixel_std={p['noise.pixel_std']!r}" in t.config.sets
    other = plan_sweep(SweepSpec(spec.grid, seeds=(0, 1), base=TINY, samples=3, search_seed=8),
                       tmp_path)  # fmt: skip
    assert [t.key for t in other.trials] != [t.key for t in a.trials]
    with pytest.raises(SweepError, match="distribution needs random search"):
        plan_sweep(SweepSpec(("learning_rate=loguniform(1e-5,1e-3)",), base=TINY), tmp_path)
    with pytest.raises(SweepError, match="expected 0 < LOW < HIGH"):
        plan_sweep(SweepSpec(("learning_rate=loguniform(0,1)",), base=TINY, samples=2), tmp_path)
    with pytest.raises(SweepError, match="noise.pixel_std"):  # a bad draw's scenario value
        plan_sweep(SweepSpec(("noise.pixel_std=uniform(-3,-1)",), base=TINY, samples=1),
                   tmp_path)  # fmt: skip


def _scenario(folder: Path, text: str) -> Path:
    from visform_env.scenario import scenario_path

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "mine.toml"
    path.write_text(scenario_path("paper_single").read_text() + text)
    return path


def test_trial_key_hashes_the_scenario_contents(tmp_path, monkeypatch):
    first = _scenario(tmp_path / "a", "")
    same = _scenario(tmp_path / "b", "")

    def key(path, cwd):
        monkeypatch.chdir(cwd)
        base = TrainConfig(**{**TINY.to_dict(), "scenario": str(path), "sets": TINY.sets})
        return plan_sweep(SweepSpec(("learning_rate=1e-3",), base=base), tmp_path).trials[0].key

    k = key(first, tmp_path)
    assert key(same, tmp_path) == k  # another path, the same bytes
    assert key(Path("mine.toml"), tmp_path / "a") == k  # relative, from another directory
    first.write_text(first.read_text() + "\n# an edit\n")
    assert key(first, tmp_path) != k  # edited: a new trial, never the old one's record


def test_a_worker_lays_out_the_drivers_scenario_bytes(tmp_path, monkeypatch):
    path = _scenario(tmp_path / "driver", "")
    base = TrainConfig(**{**TINY.to_dict(), "scenario": str(path), "sets": TINY.sets})
    trial = plan_sweep(SweepSpec(("learning_rate=1e-3",), base=base), tmp_path).trials[0]
    path.unlink()  # the worker has no such path
    cfg = trial.worker_config(tmp_path / "worker")
    assert Path(cfg.scenario) == tmp_path / "worker" / "scenario" / "mine.toml"
    assert Path(cfg.scenario).read_bytes() == trial.scenario_bytes
    assert cfg.scenario_config().to_dict() == base.__class__(
        **{**base.to_dict(), "scenario": cfg.scenario, "sets": base.sets}
    ).scenario_config().to_dict()


# ----------------------------------------------------------------------------- code, key


def test_code_version_is_the_package_version_and_a_source_digest():
    from importlib.metadata import version

    assert code_version() == f"{version('visform')}+{source_digest()}"
    assert len(source_digest()) == 16
    check_code(code_version())  # the same code passes
    with pytest.raises(CodeMismatch, match=r"runs visform .*\+.* but the driver runs 0\.0\.0\+x"):
        check_code("0.0.0+x")


def test_signing_key_from_the_environment(monkeypatch):
    own = signing_key()
    monkeypatch.setenv(KEY_TEXT_ENV, "k" * 64)
    assert signing_key() == b"k" * 64 != own
    monkeypatch.setenv(KEY_TEXT_ENV, "short")
    with pytest.raises(SigningKeyError, match="VISFORM_KEY is too short"):
        signing_key()


# ----------------------------------------------------------------------------- kill, resume

#: 4 learning rates x 2 seeds = 8 trials of 2048 steps, 4 reports each (a checkpoint every
#: 512 steps: two rollouts of 64 steps x 4 copies of paper_single's one follower); at 1024
#: steps a quiet machine ran whole trials between two looks of the test
SWEEP_ARGS = [
    "--grid", "learning_rate=1e-3,3e-4,1e-4,3e-5", "--seeds", "0,1", "--timesteps", "2048",
    "--set", "initial.random=true", "--set", "episode.duration=2.0",
    "--hp", "copies=4", "--hp", "n_steps=64", "--hp", "batch_size=64", "--hp", "n_epochs=1",
    "--hp", "eval_episodes=1", "--backend", "ray", "-j", "2", "--scheduler", "asha",
    "--reports", "4", "--no-progress",
]  # fmt: skip


def _trial_results(exp: Path) -> dict[str, list[dict]]:
    out = {}
    for d in exp.glob("trial-*"):
        f = d / "result.json"
        lines = f.read_text().splitlines() if f.is_file() else []
        out[d.name.removeprefix("trial-")] = [json.loads(x) for x in lines if x.strip()]
    return out


def _statuses(exp: Path) -> dict[str, str]:
    """Each trial's status in Tune's newest saved experiment state (what a restore reads)."""
    states = sorted(exp.glob("experiment_state-*.json"))
    if not states:
        return {}
    try:
        data = json.loads(states[-1].read_text())
    except (OSError, json.JSONDecodeError):  # being written: the next poll reads it
        return {}
    out = {}
    for item in data["trial_data"]:
        trial = json.loads(item[0]) if isinstance(item[0], str) else item[0]
        out[trial["config"]["key"]] = trial["status"]
    return out


def _stored(trial_dir: Path) -> int:
    """The newest step of a complete trainer checkpoint among the checkpoint folders Tune
    persisted for a trial (0: none), read here independently of the code under test."""
    from visform.train.checkpoints import latest_checkpoint

    best = 0
    for reported in trial_dir.glob("checkpoint_*/reported.json"):
        try:
            step = json.loads(reported.read_text())["num_timesteps"]
            _, manifest = latest_checkpoint(reported.parent, trust=True)
        except (OSError, ValueError, KeyError):  # being written, or cut by the kill
            continue
        if manifest["num_timesteps"] == step:
            best = max(best, step)
    return best


@pytest.mark.ray
def test_asha_sweep_killed_and_resumed(tmp_path):
    out = tmp_path / "sweep"
    # Ray runs its workers at nice 15 by default: on a loaded machine they would barely run
    # and Tune snapshots its experiment state (what a restore reads, and what tells this test a
    # trial is running) at most every few seconds on its own: on a quiet machine whole trials
    # fit between two snapshots, so no kill point is ever seen; every second here
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RAY_worker_niceness": "0",
           "TUNE_GLOBAL_CHECKPOINT_S": "1"}  # fmt: skip
    cmd = [sys.executable, "-m", "visform", "sweep", "--out", str(out), *SWEEP_ARGS]
    for attempt in range(3):  # the sweep may end before a kill point is seen: start again
        shutil.rmtree(out, ignore_errors=True)
        proc = subprocess.Popen(cmd, cwd=tmp_path, env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
        kids: set[int] = set()
        deadline = time.monotonic() + 600
        seen = False
        try:
            while True:  # kill once a trial has finished and another has checkpointed, unfinished
                if proc.poll() is not None:  # ended before a kill point was seen
                    assert proc.returncode == 0, proc.stderr.read().decode()[-3000:]
                    break
                assert time.monotonic() < deadline, "no finished trial within 600 s"
                kids |= descendants(proc.pid)
                exps = list((out / "tune").glob("visform-sweep-*"))
                res = _trial_results(exps[0]) if exps else {}
                status = _statuses(exps[0]) if exps else {}
                # finished as the state a restore reads has it (so not rerun)
                finished = {k for k, r in res.items() if r and r[-1].get("finished")
                            and status.get(k) == "TERMINATED"}  # fmt: skip
                # running there (not stopped by ASHA) with a checkpoint in its storage folder
                midway = {
                    k for k, r in res.items() if finished and r and not r[-1].get("finished")
                    and status.get(k) == "RUNNING" and _stored(exps[0] / f"trial-{k}") > 0
                }  # fmt: skip
                if finished and midway:
                    seen = True
                    break
                time.sleep(0.1)
        finally:
            kids |= descendants(proc.pid)
            proc.kill()  # SIGKILL to the driver alone, as a preempted head would see it
            proc.wait()
            proc.stderr.close()
        if not seen:
            print(f"\nattempt {attempt + 1}: the sweep ended before a kill point was seen")
            continue
        end = time.monotonic() + 20
        while any(alive(p) for p in kids) and time.monotonic() < end:
            time.sleep(0.2)
        survivors = [p for p in kids if alive(p)]
        print(f"\n{len(survivors)} of {len(kids)} processes under the killed driver alive 20 s on")
        for pid in survivors:  # Ray's own, started by the driver's ray.init: ended here
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        before = _trial_results(exps[0])
        # The driver may hear of a trial's final result between the last look above and the
        # kill (seen in CI: a trial looked at as midway had its final result in result.json and
        # was TERMINATED in the state the restore read, so it rightly ran no more). Such a
        # trial is neither kept for sure nor interrupted for sure: left out of both checks.
        late = {k for k in midway if before[k] and before[k][-1].get("finished")}
        finished, midway = finished - late, midway - late
        if finished and midway:
            break
        seen = False
        print(f"\nattempt {attempt + 1}: every trial looked at as midway finished before the kill")
    assert seen, "three sweeps ended before a finished trial ran beside a checkpointed one"
    # what each interrupted trial's storage holds once nothing of the first session runs:
    # Tune's saved state may list an older checkpoint, or none (seen in CI: a trial
    # restarted at step 0 with a checkpoint at 1024 in its folder)
    newest = {k: _stored(exps[0] / f"trial-{k}") for k in midway}
    assert not list((out / "trials").glob("*.json"))  # the records come after the experiment

    res = subprocess.run([*cmd, "--resume"], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=900)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert "resuming Tune experiment" in res.stderr
    after = _trial_results(exps[0])
    assert sorted(after) == sorted(before) and len(after) == 8
    for key in finished:  # kept: not one more result
        assert after[key] == before[key], key
    records = {p.stem: json.loads(p.read_text()) for p in (out / "trials").glob("*.json")}
    assert sorted(records) == sorted(after)
    for key in midway:  # continued from the newest checkpoint it had, not from step 0
        resumed = after[key][len(before[key]):]
        assert resumed, key
        start = resumed[0]["restored_at"]
        print(f"{key}: continued from step {start}; Tune's saved state listed step "
              f"{resumed[0]['tune_checkpoint_at']}")
        assert start == newest[key] > 0, (key, newest[key], resumed)
        assert all(r["restored_at"] == start for r in resumed)
        # a trial whose final checkpoint was persisted but not heard of reports it again
        assert resumed[0]["num_timesteps"] > start or resumed[0]["finished"]
        assert records[key]["restored_at"] == start
    statuses = {r["status"] for r in records.values()}
    assert "finished" in statuses and statuses <= {"finished", "stopped"}
    for key, rec in records.items():
        if rec["status"] == "finished":
            assert rec["num_timesteps"] >= 1024
            assert (out / "trials" / key / "model.zip").is_file()
    rows = (out / "sweep.csv").read_text().splitlines()
    assert len(rows) == 9 and rows[0].endswith(",status")
    # a fully recorded sweep resumes without Ray (and says nothing of Tune)
    again = subprocess.run([*cmd, "--resume"], cwd=tmp_path, env=env, capture_output=True,
                           text=True, timeout=300)  # fmt: skip
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resuming: 8 of 8 trials already finished" in again.stderr
    assert "Ray" not in again.stderr and "Tune" not in again.stderr


#: 4 trials (a random search over the learning rate, constant schedule) of 1024 steps, a report
#: (and PBT's chance to exploit) every 256 steps (one rollout: 64 steps x 4 copies)
PBT_ARGS = [
    "--grid", "learning_rate=loguniform(1e-4,1e-2)", "--samples", "4", "--seeds", "0",
    "--timesteps", "1024", "--set", "initial.random=true", "--set", "episode.duration=2.0",
    "--hp", "copies=4", "--hp", "n_steps=64", "--hp", "batch_size=64", "--hp", "n_epochs=1",
    "--hp", "eval_episodes=1", "--hp", "lr_schedule=constant", "--backend", "ray", "-j", "2",
    "--scheduler", "pbt", "--reports", "4", "--no-progress",
]  # fmt: skip


@pytest.mark.ray
def test_pbt_sweep_exploits_and_trains_on_the_mutated_value(tmp_path):
    """A PBT sweep: some trial continues another's checkpoint (its lineage) at a step that one
    reported, under a perturbed learning rate, and its final model stepped with the value its
    record names."""
    out = tmp_path / "sweep"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RAY_worker_niceness": "0"}
    cmd = [sys.executable, "-m", "visform", "sweep", "--out", str(out), *PBT_ARGS]
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=900)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    exp = next((out / "tune").glob("visform-sweep-*"))
    results = _trial_results(exp)
    records = {p.stem: json.loads(p.read_text()) for p in (out / "trials").glob("*.json")}
    assert len(records) == 4 and all(r["status"] == "finished" for r in records.values())
    exploits = [(key, r) for key, rows in results.items() for r in rows
                if r["lineage"] != key and r["restored_at"] > 0]  # fmt: skip
    print(f"\n{len(exploits)} reports after an exploit; lineages "
          f"{ {k: r['lineage'] for k, r in records.items()} }")
    assert exploits, "no trial exploited another's checkpoint"
    for key, r in exploits:
        # the values the clone reported at the step continued from (a checkpoint of its)
        trained = {x["hp"]["learning_rate"] for x in results[r["lineage"]]
                   if x["num_timesteps"] == r["restored_at"]}
        assert trained, (key, r)
        assert r["num_timesteps"] > r["restored_at"]
        assert r["hp"]["learning_rate"] not in trained  # perturbed
        assert r["hp"] == {"learning_rate": r["config"]["learning_rate"]}
    for key, rec in records.items():  # trained on with the value its record names
        assert _optimizer_lr(out / "trials" / key / "model.zip") == pytest.approx(
            rec["hp"]["learning_rate"], rel=1e-12)
        assert rec["hp"] == results[key][-1]["hp"] and rec["lineage"] == results[key][-1]["lineage"]


@pytest.mark.ray
def test_a_sweep_on_s3_storage(tmp_path):
    """``--storage s3://...`` end to end against a local S3 server (moto's): Tune's state and
    the trial's checkpoints are objects in the bucket, and the driver copies the finished run
    folder back from there."""
    pytest.importorskip("moto", reason="an S3 server to test against (moto[server], dev extra)")
    import pyarrow.fs
    from test_distributed_nodes import _free_port

    port = _free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RAY_worker_niceness": "0",
           "AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test",
           "AWS_DEFAULT_REGION": "us-east-1"}  # fmt: skip
    server = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p",
                               str(port)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        fs = pyarrow.fs.S3FileSystem(access_key="test", secret_key="test", region="us-east-1",
                                     scheme="http", endpoint_override=f"127.0.0.1:{port}",
                                     allow_bucket_creation=True)
        end = time.monotonic() + 60
        while True:  # the server answers once it is up
            try:
                fs.create_dir("bucket")
                break
            except OSError:
                assert time.monotonic() < end, "moto's S3 server did not start"
                time.sleep(0.5)
        uri = (f"s3://bucket/sweeps?endpoint_override=127.0.0.1:{port}&scheme=http"
               "&region=us-east-1")  # fmt: skip
        out = tmp_path / "sweep"
        cmd = [sys.executable, "-m", "visform", "sweep", "--out", str(out), "--grid",
               "learning_rate=1e-3", "--seeds", "0", "--timesteps", "256", "--set",
               "episode.duration=2.0", "--hp", "copies=4", "--hp", "n_steps=64", "--hp",
               "batch_size=64", "--hp", "n_epochs=1", "--hp", "eval_episodes=1", "--reports",
               "1", "--backend", "ray", "-j", "1", "--storage", uri, "--no-progress"]  # fmt: skip
        res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                             timeout=600)  # fmt: skip
        assert res.returncode == 0, res.stderr[-3000:]
        objects = [i.path for i in fs.get_file_info(pyarrow.fs.FileSelector("bucket/sweeps",
                                                                            recursive=True))]
    finally:
        server.kill()
        server.wait()
    assert any("/experiment_state-" in o for o in objects), objects
    assert any("/trial-" in o and "/checkpoint_" in o and o.endswith("model.zip")
               for o in objects), objects  # fmt: skip
    assert not (out / "tune").exists()  # nothing of Tune's on the driver's disk
    (key,) = [p.stem for p in (out / "trials").glob("*.json")]
    assert (out / "trials" / key / "model.zip").is_file()  # copied back from the bucket
    rows = (out / "sweep.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].endswith(",finished")


def test_shipped_code_is_the_same_code(tmp_path):
    """``--ship-code``'s ``py_modules`` (visform laid out as installed) give a worker importing
    them the driver's code version, so it passes ``check_code``."""
    from visform.train.distributed import code_modules

    mods = code_modules(tmp_path / "ship")
    assert [Path(m).name for m in mods] == ["visform", "visform_env"]
    assert (tmp_path / "ship" / "visform" / "safety" / "filter.py").is_file()
    assert not list((tmp_path / "ship").rglob("__pycache__"))
    probe = ("import visform.train.distributed as d, visform; "
             "print(d.code_version(), visform.__file__)")  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "ship")}
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env,
                         capture_output=True, text=True, check=True).stdout.split()  # fmt: skip
    assert out[1].startswith(str(tmp_path / "ship"))  # the shipped copy, not this checkout
    assert out[0] == code_version()
