"""Faults and hostile input (issue 12): checkpoints killed at every file boundary or damaged
afterwards, pickles that would run code, input the safety filter cannot use, a damaged
compile cache. Seeded and short: tiny training runs (paper_single, 4 copies, 256 steps a
rollout, 768 steps in all), a throw-away numba cache in a subprocess."""

from __future__ import annotations

import base64
import json
import os
import pickle
import shutil
import subprocess
import sys
import textwrap
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import FUZZ_SCALE

from visform.safety.filter import SafetyFilter
from visform.safety.qp import QPStatus
from visform_env.core import OBS_DIM, SLOT_FEATURES, FormationCore
from visform_env.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent

# ============================================================================ checkpoints

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

import visform.train.ppo as ppo  # noqa: E402
from visform.train.policy import ModelError, load_model  # noqa: E402
from visform.train.ppo import CHECKPOINT, PREVIOUS, CheckpointWarning, TrainConfig, train  # noqa: E402
from visform_env.io import MANIFEST, ManifestError, write_manifest  # noqa: E402

ROLLOUT = 4 * 64
N = 3 * ROLLOUT  # checkpoints at 0, 256, 512 and the final one at 768
K = 2 * ROLLOUT  # the checkpoint the faults hit: the one that rotates a complete one away
CKPT_NAMES = ("model.zip", "vecnormalize.json", "env.json", "env.npz", "state.json", "state.npz",
              "eval.csv", MANIFEST)  # fmt: skip
TIMING = ("wall_time_s", "steps_per_second")


def tiny(**kw) -> TrainConfig:
    base = {
        "sets": ("initial.random=true", "episode.duration=2.0", "episode.lost_timeout=100.0"),
        "shield": False,
        "timesteps": N,
        "copies": 4,
        "n_steps": 64,
        "batch_size": 64,
        "n_epochs": 1,
        "eval_every": ROLLOUT,
        "eval_episodes": 1,
        "checkpoint_every": ROLLOUT,
        "lr_schedule": "constant",
    }
    base.update(kw)
    return TrainConfig(**base)


def _state(model) -> dict:
    """What resuming must restore exactly."""
    vn = model.get_env()
    return {
        "step": int(model.num_timesteps),
        "params": {k: v.detach().clone() for k, v in model.policy.state_dict().items()},
        "adam": [
            {k: torch.as_tensor(v).clone() for k, v in s.items()}
            for s in model.policy.optimizer.state_dict()["state"].values()
        ],
        "obs_mean": vn.obs_rms.mean.copy(),
        "returns": vn.returns.copy(),
        "poses": vn.venv.env.state.poses.copy(),
        "last_obs": model._last_obs.copy(),
        "torch_rng": torch.get_rng_state().clone(),
        "numpy_rng": np.random.get_state()[1].copy(),
    }


def _assert_same_state(a: dict, b: dict) -> None:
    assert a["step"] == b["step"]
    for k in a["params"]:
        assert torch.equal(a["params"][k], b["params"][k]), k
    for x, y in zip(a["adam"], b["adam"], strict=True):
        for k in x:
            assert torch.equal(x[k], y[k]), k
    for k in ("obs_mean", "returns", "poses", "last_obs", "numpy_rng"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert torch.equal(a["torch_rng"], b["torch_rng"])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run (with the state at each checkpoint) and, from a second identical
    run, the run folder as it stood at every file boundary of the checkpoint at step K and of
    the run's end (the final checkpoint, then the policy files, their manifest, eval.csv,
    summary.json and the curve): before each directory operation and each file write, in the
    middle of each file write (its temporary file left behind, as a kill leaves it) and after
    the last. A copy of the folder at such a moment is what a kill then would leave."""
    import visform.train.checkpoints as checkpoints
    import visform.train.curves as curves

    mp = pytest.MonkeyPatch()
    states: dict[int, dict] = {}
    save = ppo.save_checkpoint

    def recording_save(model, folder, *rest):  # (algorithm, identity), as the trainer passes
        save(model, folder, *rest)
        states.setdefault(int(model.num_timesteps), _state(model))

    mp.setattr(ppo, "save_checkpoint", recording_save)
    whole = tmp_path_factory.mktemp("whole")
    try:  # a failing run must not leave the stand-in in place for every later test
        model, summary = train(tiny(), whole, progress_bar=False)
    finally:
        mp.undo()

    snaps: dict[str, list[tuple[str, Path]]] = {"checkpoint": [], "end": []}
    root = tmp_path_factory.mktemp("snapshots")
    run = tmp_path_factory.mktemp("faulted")
    phase: list[str] = []

    def snap(label: str, target: Path | None = None) -> None:
        dest = root / f"{sum(map(len, snaps.values())):02d}"
        shutil.copytree(run, dest)
        if target is not None:  # killed during the write: the temporary file stays behind
            part = dest / target.relative_to(run)
            (part.parent / f".{part.name}.killed.tmp").write_bytes(b"\x80\x04partial")
        snaps[phase[0]].append((label, dest))

    def hook(fn, key):
        def wrapped(*args, **kwargs):
            found = key(*args, **kwargs) if phase else None
            if found:
                label, target = found
                snap(f"before {label}")
                if target is not None:
                    snap(f"during {label}", target)
            return fn(*args, **kwargs)

        return wrapped

    ours = (CHECKPOINT, PREVIOUS)

    def dir_op(verb):
        def key(p, *a, **k):
            p = Path(p)
            if p.name in ours and not (verb == "mkdir" and k.get("exist_ok")):
                return f"{verb} {p.name}", None
            return None

        return key

    def write(pos):
        def key(*a, **k):
            p = Path(a[pos])
            return f"write {p.name}", p

        return key

    manifest_key = lambda f, *a, **k: (f"write {MANIFEST}", Path(f) / MANIFEST)  # noqa: E731
    mp.setattr(checkpoints, "atomic_write", hook(checkpoints.atomic_write, write(0)))
    for module in (ppo, checkpoints):  # the run's manifest, the checkpoint's
        mp.setattr(module, "write_manifest", hook(module.write_manifest, manifest_key))
    mp.setattr(ppo, "write_text", hook(ppo.write_text, write(0)))
    mp.setattr(ppo, "write_json", hook(ppo.write_json, write(0)))
    mp.setattr(curves, "save_figure", hook(curves.save_figure, write(1)))
    mp.setattr(shutil, "rmtree", hook(shutil.rmtree, dir_op("remove")))
    mp.setattr(Path, "rename", hook(Path.rename, dir_op("rename")))
    mp.setattr(Path, "mkdir", hook(Path.mkdir, dir_op("mkdir")))

    def faulted_save(model, folder, *rest):
        n = int(model.num_timesteps)
        if n == K:
            phase.append("checkpoint")
        save(model, folder, *rest)
        if n == K:
            snap("after the manifest")
            phase.clear()
        if n == N:  # the end of the run: what follows the final checkpoint
            phase.append("end")

    mp.setattr(ppo, "save_checkpoint", faulted_save)
    try:
        train(tiny(), run, progress_bar=False)
        snap("finished")
    finally:
        mp.undo()
    return {"folder": whole, "model": model, "summary": summary, "states": states,
            "snapshots": snaps["checkpoint"], "end": snaps["end"]}  # fmt: skip


def _resume_state(folder: Path) -> tuple[int, dict, list[str]]:
    """Choose and load the checkpoint a resume would: (step, state, warnings)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CheckpointWarning)
        chosen, manifest = ppo.latest_checkpoint(folder)
        model = ppo.load_checkpoint(chosen, tiny())
    msgs = [str(w.message) for w in caught if issubclass(w.category, CheckpointWarning)]
    return int(manifest["num_timesteps"]), _state(model), msgs


def _eval_steps(folder: Path) -> list[int]:
    path = folder / "eval.csv"
    if not path.is_file():
        return []
    return [int(line.split(",")[0]) for line in path.read_text().splitlines()[1:]]


@pytest.mark.training
def test_a_kill_at_every_file_boundary_resumes_from_the_newest_complete_checkpoint(reference):
    snaps, states = reference["snapshots"], reference["states"]
    labels = [label for label, _ in snaps]
    # the write of checkpoint K: remove checkpoint.prev, move checkpoint there, a fresh folder,
    # five state files, eval.csv, the manifest; each write also killed half-way
    assert labels[:3] == [f"before remove {PREVIOUS}", f"before rename {CHECKPOINT}",
                          f"before mkdir {CHECKPOINT}"]  # fmt: skip
    writes = [name for name in CKPT_NAMES]
    assert [lb for lb in labels if lb.startswith("before write")] == [
        f"before write {n}" for n in writes
    ]
    assert len(snaps) == 3 + 2 * len(writes) + 1 == 20
    for label, folder in snaps:
        step, state, msgs = _resume_state(folder)
        # only once its manifest is written is the new checkpoint the one to resume from
        want = K if label == "after the manifest" else K - ROLLOUT
        assert step == want, label
        _assert_same_state(state, states[want])
        # until checkpoint K-256 is moved aside it is the newest; from then until K's manifest,
        # resume falls back to it, and says so, naming what it refused
        fell_back = label not in labels[:2] and label != "after the manifest"
        assert len(msgs) == int(fell_back), label
        if fell_back:
            assert str(folder / CHECKPOINT) in msgs[0] and "previous" in msgs[0]


# every damage to every file, but a stale eval.csv: the checkpoint before (at K - ROLLOUT) was
# written before the first evaluation and holds no eval.csv to go stale from
DAMAGES = [(n, d) for d in ("truncate", "remove", "stale") for n in CKPT_NAMES
           if (n, d) != ("eval.csv", "stale")]  # fmt: skip


@pytest.mark.training
@pytest.mark.parametrize("name, damage", DAMAGES)
def test_a_damaged_checkpoint_file_is_refused_by_name_and_the_previous_one_used(
    reference, tmp_path, name, damage
):
    folder = tmp_path / "run"
    shutil.copytree(reference["snapshots"][-1][1], folder)  # complete checkpoints at K and K-256
    target = folder / CHECKPOINT / name
    if damage == "truncate":
        target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
    elif damage == "remove":
        target.unlink()
    else:  # the file of the checkpoint before: a kill between two files of an older layout
        shutil.copy(folder / PREVIOUS / name, target)
    step, state, msgs = _resume_state(folder)
    assert step == K - ROLLOUT
    _assert_same_state(state, reference["states"][K - ROLLOUT])
    assert len(msgs) == 1 and str(target) in msgs[0]
    # with the previous checkpoint damaged as well, resume refuses, naming both
    (folder / PREVIOUS / "state.npz").write_bytes(b"")
    with pytest.raises(ValueError, match="no complete checkpoint") as exc:
        ppo.latest_checkpoint(folder)
    assert str(folder / PREVIOUS / "state.npz") in str(exc.value)


def _resume_to_the_end(src: Path, dest: Path) -> tuple:
    shutil.copytree(src, dest)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CheckpointWarning)
        return train(tiny(), dest, resume=True, progress_bar=False)


@pytest.mark.training
@pytest.mark.parametrize("at", ["before rename checkpoint", "during write model.zip",
                                "after the manifest"])  # fmt: skip
def test_after_a_kill_and_resume_the_run_equals_the_uninterrupted_one(reference, tmp_path, at):
    src = dict(reference["snapshots"])[at]
    model, summary = _resume_to_the_end(src, tmp_path / "run")
    ref = reference["folder"]
    for k, v in reference["model"].policy.state_dict().items():
        assert torch.equal(v, model.policy.state_dict()[k]), k
    # the evaluations: the same steps, none lost, none twice, the same numbers
    assert _eval_steps(ref) == [ROLLOUT, 2 * ROLLOUT, N]
    assert (tmp_path / "run" / "eval.csv").read_text() == (ref / "eval.csv").read_text()
    curve = (tmp_path / "run" / "training_curve.png").read_bytes()
    assert curve == (ref / "training_curve.png").read_bytes()
    want = {k: v for k, v in reference["summary"].items() if k not in TIMING}
    assert {k: v for k, v in summary.items() if k not in TIMING} == want
    assert summary["steps_per_second"] > 0 and summary["wall_time_s"] > 0
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert on_disk["num_timesteps"] == N and on_disk["final_eval"] == want["final_eval"]


@pytest.mark.training
def test_a_kill_at_every_file_boundary_of_the_run_end_is_finished_by_resume(reference, tmp_path):
    """Killed after the final checkpoint, while the policy files, their manifest, the last
    evaluation, the summary and the curve are written: resume writes what is missing, and
    the folder is then the uninterrupted run's."""
    ref = reference["folder"]
    labels = [label for label, _ in reference["end"]]
    written = ["model.zip", "vecnormalize.json", MANIFEST, "eval.csv", "summary.json",
               "training_curve.png"]  # fmt: skip
    assert labels == [f"{w} write {n}" for n in written for w in ("before", "during")] + [
        "finished"
    ]
    for label, src in reference["end"]:
        folder = tmp_path / label.replace(" ", "_")
        model, summary = _resume_to_the_end(src, folder)
        assert int(model.num_timesteps) == N, label
        assert (folder / "eval.csv").read_text() == (ref / "eval.csv").read_text(), label
        want = {k: v for k, v in reference["summary"].items() if k not in TIMING}
        assert {k: v for k, v in summary.items() if k not in TIMING} == want, label
        assert summary["steps_per_second"] > 0, label
        on_disk = json.loads((folder / "summary.json").read_text())
        assert {k: v for k, v in on_disk.items() if k not in TIMING} == want, label
        png = (folder / "training_curve.png").read_bytes()
        assert png == (ref / "training_curve.png").read_bytes(), label
        loaded = load_model(folder)[0]  # the policy files match their (signed) manifest
        for k, v in reference["model"].policy.state_dict().items():
            assert torch.equal(v, loaded.state_dict()[k]), (label, k)


@pytest.mark.training
def test_resuming_a_finished_run_changes_nothing(reference, tmp_path):
    folder = tmp_path / "run"
    shutil.copytree(reference["folder"], folder)
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    model, summary = train(tiny(), folder, resume=True, progress_bar=False)
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} == before
    assert summary == reference["summary"] and summary["steps_per_second"] > 0
    assert int(model.num_timesteps) == N


@pytest.mark.training
def test_a_run_killed_before_its_first_checkpoint_is_restartable(reference, tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    shutil.copy(reference["folder"] / "config.json", folder / "config.json")
    with pytest.raises(ValueError, match="before its first checkpoint.*without --resume"):
        train(tiny(), folder, resume=True, progress_bar=False)
    _, summary = train(tiny(), folder, progress_bar=False)  # the same command, again
    assert (folder / "eval.csv").read_text() == (reference["folder"] / "eval.csv").read_text()
    assert summary["final_eval"] == reference["summary"]["final_eval"]


@pytest.mark.training
@pytest.mark.parametrize("name", ["model.zip", "vecnormalize.json", "config.json"])
def test_truncated_run_files_give_one_error_naming_the_file(reference, tmp_path, name):
    folder = tmp_path / "run"
    shutil.copytree(reference["folder"], folder)
    path = folder / name
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    if name == "config.json":
        with pytest.raises(ValueError, match="damaged") as exc:
            train(tiny(), folder, resume=True, progress_bar=False)
        with pytest.raises(ValueError, match="damaged"):
            ppo.train_config_from(path)
    else:
        with pytest.raises(ModelError) as exc:
            load_model(folder / "model.zip")
    assert str(path) in str(exc.value)
    assert "Unpickling" not in str(exc.value) and "AssertionError" not in str(exc.value)


# ============================================================================ trust
# An attacker who can write into a model or run folder but does not hold the signing key:
# nothing they write is ever executed (nothing is unpickled), and what they swap in is refused.


class _Payload:
    """Unpickling this writes a marker file: what a hostile pickle could do instead."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"with open({self.marker!r}, 'w') as fh: fh.write('ran')",))


POLICY = ("model.zip", "vecnormalize.json", "config.json")


def _zip_with(src: Path, dest: Path, **entries: bytes) -> None:
    """``src``'s archive with ``entries`` replaced (a JSON ``data`` or a weights file)."""
    with zipfile.ZipFile(src) as z:
        items = {n: z.read(n) for n in z.namelist()}
    items.update(entries)
    with zipfile.ZipFile(dest, "w") as z:
        for n, b in items.items():
            z.writestr(n, b)


def _hostile_folder(reference, tmp_path: Path, where: str) -> tuple[Path, Path]:
    """A copy of a trained model's folder with a pickle payload in the cloudpickled
    learning-rate schedule of ``model.zip``'s data, as its weights file ``policy.pth``, or as
    an older layout's ``vecnormalize.pkl``; with a manifest that matches the files (anyone can
    write one) but is not signed on this account."""
    folder, marker = tmp_path / "elsewhere", tmp_path / "marker"
    folder.mkdir()
    for n in POLICY:
        shutil.copy(reference["folder"] / n, folder / n)
    blob = pickle.dumps(_Payload(marker))
    names = list(POLICY)
    if where == "lr_schedule":
        with zipfile.ZipFile(reference["folder"] / "model.zip") as z:
            data = json.loads(z.read("data"))
        data["lr_schedule"][":serialized:"] = base64.b64encode(blob).decode()
        _zip_with(reference["folder"] / "model.zip", folder / "model.zip",
                  data=json.dumps(data).encode())  # fmt: skip
    elif where == "policy.pth":
        _zip_with(reference["folder"] / "model.zip", folder / "model.zip",
                  **{"policy.pth": blob})  # fmt: skip
    else:  # an older folder: pickled statistics
        (folder / "vecnormalize.json").unlink()
        (folder / "vecnormalize.pkl").write_bytes(blob)
        names = ["model.zip", "vecnormalize.pkl", "config.json"]
    write_manifest(folder, names, sign=False)
    return folder, marker


@pytest.mark.training
@pytest.mark.parametrize("where", ["lr_schedule", "policy.pth", "vecnormalize.pkl"])
def test_a_pickle_payload_in_a_model_is_never_run_even_with_the_flag(reference, tmp_path, where):
    from typer.testing import CliRunner

    from visform.cli import app

    folder, marker = _hostile_folder(reference, tmp_path, where)
    refusal = "convert-model" if where == "vecnormalize.pkl" else "--trust-model"
    with pytest.raises(ModelError, match=refusal):
        load_model(folder / "model.zip")
    runner = CliRunner()
    model = str(folder / "model.zip")
    for args in (["run", "--policy", model, "--set", "episode.duration=1"],
                 ["evaluate", "--policy", model, "--episodes", "1"],
                 ["benchmark", "--policies", model, "--scenarios", "paper_single",
                  "--episodes", "1", "--sweeps", "none", "--jobs", "1"]):  # fmt: skip
        for flag in ([], ["--trust-model"]):
            with warnings.catch_warnings():  # the flag's warning (said once, not an error)
                warnings.simplefilter("ignore", UserWarning)
                res = runner.invoke(app, [*args, *flag, "--out", str(tmp_path / args[0])])
            if where == "lr_schedule" and flag:  # the payload is in an entry never opened
                assert res.exit_code == 0, res.output
            else:
                assert res.exit_code == 2, res.output
                assert "Traceback" not in res.output
    # the flag accepts the provenance; it does not open a pickle
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        try:
            load_model(folder / "model.zip", trust=True)
        except ModelError as e:  # weights_only refuses the payload; the old layout is refused
            assert where != "lr_schedule", e
    if where == "vecnormalize.pkl":  # nor does converting it: the unpickler knows no exec
        from visform.train.convert import convert_model

        with pytest.raises(ModelError, match="refuses builtins.exec"):
            convert_model(folder, tmp_path / "converted")
        assert not (tmp_path / "converted").exists()
    assert not marker.exists(), "the payload ran"


@pytest.mark.training
def _identity(manifest: dict) -> dict:
    """What a checkpoint's manifest records besides its files (to write it again)."""
    return {k: v for k, v in manifest.items() if k not in ("files", "format", "signature")}


@pytest.mark.training
def test_resume_refuses_a_checkpoint_signed_elsewhere(reference, tmp_path):
    folder, marker = tmp_path / "run", tmp_path / "marker"
    shutil.copytree(reference["folder"], folder)
    for name in (CHECKPOINT, PREVIOUS):
        ckpt = folder / name
        (ckpt / "state.npz").write_bytes(pickle.dumps(_Payload(marker)))
        m = json.loads((ckpt / MANIFEST).read_text())
        write_manifest(ckpt, list(m["files"]), sign=False, **_identity(m))
    (folder / "summary.json").unlink()  # so that resume has something to do
    with pytest.raises(ValueError, match="not written by visform on this account"):
        train(tiny(), folder, resume=True, progress_bar=False)
    with pytest.raises(ManifestError):
        ppo.load_checkpoint(folder / CHECKPOINT, tiny())
    # accepted as a copied run, the payload is still data nobody unpickles
    with pytest.raises(ValueError, match="state.npz"):
        ppo.load_checkpoint(folder / CHECKPOINT, tiny(), trust=True)
    assert not marker.exists()


def _foreign_key(monkeypatch, tmp_path):
    """Sign as another account would: another key file."""
    monkeypatch.setenv("VISFORM_KEY_FILE", str(tmp_path / "other.key"))


@pytest.mark.training
def test_a_model_from_elsewhere_runs_with_the_flag_and_a_warning(reference, tmp_path,
                                                                  monkeypatch):  # fmt: skip
    from typer.testing import CliRunner

    from visform.cli import app

    folder = tmp_path / "colleague"
    shutil.copytree(reference["folder"], folder)
    key = os.environ["VISFORM_KEY_FILE"]
    _foreign_key(monkeypatch, tmp_path)
    write_manifest(folder, list(POLICY))
    monkeypatch.setenv("VISFORM_KEY_FILE", key)
    runner = CliRunner()
    args = ["run", "--policy", str(folder), "--set", "episode.duration=1", "--out"]
    refused = runner.invoke(app, [*args, str(tmp_path / "a")])
    assert refused.exit_code == 2 and "not written by visform on this account" in refused.stderr
    with pytest.warns(UserWarning, match="unverified model"):
        trusted = runner.invoke(app, [*args, str(tmp_path / "b"), "--trust-model"])
    assert trusted.exit_code == 0, trusted.output
    assert (tmp_path / "b" / "metrics.json").is_file()


@pytest.mark.training
def test_resume_of_a_copied_run_needs_the_flag(reference, tmp_path, monkeypatch):
    folder = tmp_path / "run"
    shutil.copytree(reference["snapshots"][-1][1], folder)  # killed after the checkpoint at K
    key = os.environ["VISFORM_KEY_FILE"]
    _foreign_key(monkeypatch, tmp_path)
    for name in (CHECKPOINT, PREVIOUS):
        m = json.loads((folder / name / MANIFEST).read_text())
        write_manifest(folder / name, list(m["files"]), **_identity(m))
    monkeypatch.setenv("VISFORM_KEY_FILE", key)
    with pytest.raises(ValueError, match="resume with --trust-model"):
        train(tiny(), folder, resume=True, progress_bar=False)
    model, summary = train(tiny(), folder, resume=True, progress_bar=False, trust=True)
    assert summary["final_eval"] == reference["summary"]["final_eval"]
    for k, v in reference["model"].policy.state_dict().items():
        assert torch.equal(v, model.policy.state_dict()[k]), k


def test_the_signing_key_is_private_made_once_and_an_edited_manifest_fails(tmp_path,
                                                                          monkeypatch):  # fmt: skip
    import hashlib

    from visform_env.io import UntrustedError, read_manifest

    key = tmp_path / "k" / "manifest.key"
    monkeypatch.setenv("VISFORM_KEY_FILE", str(key))
    folder = tmp_path / "f"
    folder.mkdir()
    (folder / "a.bin").write_bytes(b"good")
    write_manifest(folder, ["a.bin"], num_timesteps=3)
    assert key.stat().st_mode & 0o777 == 0o600
    first = key.read_bytes()
    assert read_manifest(folder)["num_timesteps"] == 3
    assert key.read_bytes() == first
    # replacing a file and editing its hash into the manifest: the signature no longer fits
    (folder / "a.bin").write_bytes(b"evil")
    m = json.loads((folder / MANIFEST).read_text())
    m["files"]["a.bin"]["sha256"] = hashlib.sha256(b"evil").hexdigest()
    (folder / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(UntrustedError, match="not written by visform on this account"):
        read_manifest(folder)
    assert read_manifest(folder, trust=True)["files"]["a.bin"]["bytes"] == 4


@pytest.mark.parametrize("name", ["paper_single", "paper_triangle", "generalist"])
def test_shipped_models_are_pinned_by_hash_and_load_without_a_flag(name):
    from visform.train.policy import SHIPPED
    from visform_env.io import read_manifest

    folder = ROOT / "train" / "models" / name
    data = read_manifest(folder, POLICY, trust=True)
    assert set(data["files"]) == set(POLICY) and "signature" not in data
    assert {n: f["sha256"] for n, f in data["files"].items()} == SHIPPED[name]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # verified by its hashes: no flag, no warning
        load_model(folder / "model.zip")


@pytest.mark.parametrize("name", ["paper_single", "paper_triangle", "generalist"])
def test_shipped_models_act_bit_identically_to_their_pickled_originals(name):
    """The actions (and the unclipped means) of the pickle-free loader on seeded observations
    equal those the pickled originals gave through ``PPO.load`` and ``pickle.load`` (recorded
    by the loader of main a23ccaa in ``tests/data/shipped_actions.npz``). The generalist was
    retrained since (issue 29) and never pickled: its entries are this loader's actions on the
    same observations when it was shipped, a pin against any later change in loading."""
    from visform.train.policy import LearnedPolicy

    ref = np.load(ROOT / "tests" / "data" / "shipped_actions.npz")
    policy, (mean, var), clip, _ = load_model(ROOT / "train" / "models" / name)
    obs = ref[f"{name}_obs"]
    x = np.clip((obs - mean) / np.sqrt(var + 1e-8), -clip, clip)
    actions, _ = policy.predict(x, deterministic=True)
    np.testing.assert_array_equal(actions, ref[f"{name}_actions"])
    with torch.no_grad():
        means = policy.get_distribution(torch.as_tensor(x.astype(np.float32))).distribution.mean
    np.testing.assert_array_equal(means.numpy(), ref[f"{name}_means"])
    assert len(obs) == 256 and np.abs(ref[f"{name}_actions"]).max() > 0
    cfg = load_scenario(name if name != "generalist" else "paper_triangle")
    lp = LearnedPolicy(cfg, ["R2"], model=policy, obs_rms=(mean, var), clip_obs=clip)
    np.testing.assert_array_equal(lp.act_batch(obs[:, None])[:, 0], np.clip(actions, -1, 1))


def test_a_shipped_model_is_its_hashes_not_its_location(tmp_path, monkeypatch):
    import visform.train.policy as policy

    src = ROOT / "train" / "models" / "paper_single"
    copy = tmp_path / "anywhere" / "paper_single"
    shutil.copytree(src, copy)
    load_model(copy)  # the same bytes elsewhere: still the shipped model
    link = tmp_path / "link"
    link.symlink_to(src, target_is_directory=True)
    load_model(link)  # a link to the folder: resolved, its files verified
    stats = copy / "vecnormalize.json"
    data = json.loads(stats.read_text())
    data["obs_rms"]["mean"][0] += 1.0
    stats.write_text(json.dumps(data))
    write_manifest(copy, list(POLICY), sign=False)  # a matching unsigned manifest: not enough
    with pytest.raises(ModelError, match="not written by visform on this account"):
        load_model(copy)
    # a folder put where the shipped models are is not one of them either
    monkeypatch.setattr(policy, "SHIPPED", {"paper_single": dict(policy.SHIPPED["paper_single"])})
    planted = ROOT / "train" / "models" / f".planted-{os.getpid()}"
    shutil.copytree(copy, planted)
    try:
        with pytest.raises(ModelError, match="not written by visform on this account"):
            load_model(planted)
    finally:
        shutil.rmtree(planted)
    # a file that is itself a link is refused (what it points to could change later)
    linked = tmp_path / "linked"
    shutil.copytree(src, linked)
    (linked / "model.zip").unlink()
    (linked / "model.zip").symlink_to(src / "model.zip")
    with pytest.raises(ModelError, match="symbolic link"):
        load_model(linked)


@pytest.mark.training
def test_convert_model_keeps_the_actions_and_signs_the_copy(reference, tmp_path):
    """An older folder (a VecNormalize pickle beside the archive) converted: the statistics
    are the pickled ones exactly, the converted model's actions are PPO.load's."""
    from stable_baselines3 import PPO
    from typer.testing import CliRunner

    from visform.cli import app

    old = tmp_path / "old"
    old.mkdir()
    for n in ("model.zip", "config.json"):
        shutil.copy(reference["folder"] / n, old / n)
    vn = reference["model"].get_env()
    venv, vn.venv = vn.venv, None
    try:
        (old / "vecnormalize.pkl").write_bytes(pickle.dumps(vn))
    finally:
        vn.venv = venv
    write_manifest(old, ["model.zip", "vecnormalize.pkl", "config.json"])
    with pytest.raises(ModelError, match="convert-model"):
        load_model(old)
    res = CliRunner().invoke(app, ["convert-model", str(old), str(tmp_path / "new")])
    assert res.exit_code == 0, res.output
    policy, (mean, var), clip, _ = load_model(tmp_path / "new")  # signed here: no flag
    np.testing.assert_array_equal(mean, vn.obs_rms.mean)
    np.testing.assert_array_equal(var, vn.obs_rms.var)
    obs = np.random.default_rng(3).standard_normal((64, OBS_DIM)).astype(np.float32)
    want, _ = PPO.load(old / "model.zip", device="cpu").predict(obs, deterministic=True)
    got, _ = policy.predict(obs, deterministic=True)
    np.testing.assert_array_equal(got, want)
    again = CliRunner().invoke(app, ["convert-model", str(old), str(tmp_path / "new")])
    assert again.exit_code == 2 and "already exists" in again.stderr


# ---------------------------------------------------------------- read once, use those bytes


@pytest.mark.training
def test_a_file_swapped_after_verification_is_never_the_one_used(reference, tmp_path,
                                                                monkeypatch):  # fmt: skip
    """A swapper that replaces the files right after they are verified: the model loaded is
    the verified one (its weights, its statistics), not what lies on disk afterwards."""
    import visform.train.policy as policy

    folder = tmp_path / "run"
    shutil.copytree(reference["folder"], folder)
    other = ROOT / "train" / "models" / "paper_single"
    real = policy.verify_folder

    def verify_then_swap(*args, **kwargs):
        verified = real(*args, **kwargs)
        for n in ("model.zip", "vecnormalize.json"):
            shutil.copy(other / n, folder / n)
        return verified

    monkeypatch.setattr(policy, "verify_folder", verify_then_swap)
    loaded, (mean, _), _, _ = load_model(folder)
    for k, v in reference["model"].policy.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    np.testing.assert_array_equal(mean, reference["model"].get_env().obs_rms.mean)
    assert (folder / "model.zip").read_bytes() == (other / "model.zip").read_bytes()


@pytest.mark.training
def test_a_checkpoint_swapped_after_verification_is_never_the_one_restored(reference, tmp_path,
                                                                          monkeypatch):  # fmt: skip
    import visform.train.checkpoints as checkpoints

    folder = tmp_path / "run"
    shutil.copytree(reference["snapshots"][-1][1], folder)  # checkpoints at K and K - ROLLOUT
    real = checkpoints.verify_folder

    def verify_then_swap(path, *args, **kwargs):
        verified = real(path, *args, **kwargs)
        if Path(path).name == CHECKPOINT:
            for n in CKPT_NAMES[:-2]:
                shutil.copy(folder / PREVIOUS / n, folder / CHECKPOINT / n)
        return verified

    monkeypatch.setattr(checkpoints, "verify_folder", verify_then_swap)
    model = ppo.load_checkpoint(folder / CHECKPOINT, tiny())
    _assert_same_state(_state(model), reference["states"][K])
    # through a resume: the evaluations restored are the verified ones, not a forged eval.csv
    folder = tmp_path / "resumed"
    shutil.copytree(reference["snapshots"][-1][1], folder)

    calls = []

    def verify_then_forge(path, *args, **kwargs):
        verified = real(path, *args, **kwargs)
        forged = Path(path) / "eval.csv"
        calls.append(path)
        if len(calls) == 2 and forged.is_file():  # choosing it, then restoring it: after that
            forged.write_text(forged.read_text().replace(",", ",4242", 3))
            calls.append(forged.read_text())
        return verified

    monkeypatch.setattr(checkpoints, "verify_folder", verify_then_forge)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CheckpointWarning)
        train(tiny(), folder, resume=True, progress_bar=False)
    assert "4242" in calls[2]  # the forgery was there when the run continued
    assert (folder / "eval.csv").read_text() == (reference["folder"] / "eval.csv").read_text()


@pytest.mark.training
def test_a_checkpoint_of_another_run_is_refused_naming_both(reference, tmp_path):
    """Two runs of one configuration: the other run's (signed, complete) checkpoints swapped
    into this run's folder are refused, by run id."""
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    shutil.copytree(reference["snapshots"][-1][1], ours)
    cfg = tiny(timesteps=K)
    train(cfg, theirs, progress_bar=False)
    for name in (CHECKPOINT, PREVIOUS):
        shutil.rmtree(ours / name)
        shutil.copytree(theirs / name, ours / name)
    mine = json.loads((ours / "config.json").read_text())["run_id"]
    other = json.loads((theirs / "config.json").read_text())["run_id"]
    assert mine != other
    with pytest.raises(ValueError, match="another run") as exc:
        train(tiny(), ours, resume=True, progress_bar=False)
    assert mine in str(exc.value) and other in str(exc.value)


# ---------------------------------------------------------------- no pickle on a load path

#: Every module of the library: none reads a file through pickle (models, checkpoints,
#: statistics, benchmark cells, sweeps). The converter's unpickler is checked on its own.
LOAD_PATHS = tuple(sorted(
    p.relative_to(ROOT).as_posix()
    for pkg in ("visform_env", "safety", "baselines", "train", "visform")
    for p in (ROOT / pkg).rglob("*.py")
    if p.relative_to(ROOT).as_posix() != "train/convert.py"
))  # fmt: skip


def test_no_load_path_unpickles():
    import re

    found = []
    assert "train/policy.py" in LOAD_PATHS and "train/checkpoints.py" in LOAD_PATHS
    for rel in LOAD_PATHS:
        text = (ROOT / rel).read_text()
        for pattern in (r"pickle\.loads?\(", r"Unpickler", r"PPO\.load\(", r"import cloudpickle",
                        r"cloudpickle\.", r"allow_pickle=True",
                        r"\.load_from_zip_file\("):  # fmt: skip
            found += [f"{rel}: {pattern}" for _ in re.finditer(pattern, text)]
        for line in text.splitlines():
            if "torch.load(" in line and "weights_only=True" not in line:
                found.append(f"{rel}: torch.load without weights_only=True: {line.strip()}")
            if "np.load(" in line and "allow_pickle=False" not in line:
                found.append(f"{rel}: np.load without allow_pickle=False: {line.strip()}")
    assert found == []
    # the one unpickler left is the converter's, which resolves no callable but numpy's
    from visform.train.convert import NUMPY_NAMES

    assert {name for _, name in NUMPY_NAMES} == {"_reconstruct", "scalar", "ndarray", "dtype"}


# ============================================================================ the filter


def _filter_setup(scenario="paper_triangle", copies=3):
    cfg = load_scenario(scenario, {"noise.pixel_std": 0.5})
    core = FormationCore(cfg)
    state = core.new_state(copies)
    core.reset(state, [np.random.default_rng(i) for i in range(copies)])
    return cfg, core, state, core.observe(state).astype(np.float64)


@pytest.mark.parametrize(
    "obs_shape, act_shape, name",
    [((1, 2, OBS_DIM - 1), (1, 2, 2), "obs"), ((2, OBS_DIM), (1, 2, 2), "obs"),
     ((1, 2, OBS_DIM), (1, 2), "action"), ((1, 2, OBS_DIM), (2, 1, 2), "action")],
)  # fmt: skip
def test_wrong_shapes_are_refused_with_the_expected_shape(obs_shape, act_shape, name):
    cfg = load_scenario("paper_triangle")
    filt = SafetyFilter(cfg, (1, 2))
    want = "(1, 2, 10)" if name == "obs" else "(1, 2, 2)"
    with pytest.raises(ValueError, match=rf"{name} has shape .*expected {want}".replace("(", r"\(")
                       .replace(")", r"\)")):  # fmt: skip
        filt.filter(np.zeros(obs_shape), np.zeros(act_shape))


def test_the_decoder_refuses_rows_of_another_length():
    from visform.safety.estimation import FollowerModel, decode_observation

    model = FollowerModel.from_config(load_scenario("paper_single"))
    with pytest.raises(ValueError, match=rf"expected \(\.\.\., {OBS_DIM}\)"):
        decode_observation(np.zeros((1, 1, OBS_DIM - 1)), model)


def test_non_numeric_input_is_refused():
    filt = SafetyFilter(load_scenario("paper_single"), (1, 1))
    with pytest.raises(ValueError, match="real numbers"):
        filt.filter(np.zeros((1, 1, OBS_DIM), complex), np.zeros((1, 1, 2)))
    with pytest.raises(ValueError, match="real numbers"):
        filt.filter(np.zeros((1, 1, OBS_DIM)), np.array([[["a", "b"]]]))


def _brakes(res, where, cfg):
    brake = np.clip(0.0, cfg.robot.lower, cfg.robot.upper)
    assert np.all(res.status[where] == QPStatus.INVALID)
    u = res.u_safe[where]
    np.testing.assert_array_equal(u, np.broadcast_to(brake, u.shape))
    assert not res.rows[where].any() and np.all(res.slack[where] == 0)
    assert np.all(res.barrier_est[where] == 0) and np.all(res.barrier_pred[where] == 0)
    assert np.isfinite(res.action).all() and np.isfinite(res.u_safe).all()


@pytest.mark.parametrize("case", ["nan_omega", "nan_v", "inf_v", "pixel_1e200", "pixel_nan",
                                  "pixel_beyond_image", "flag_nan", "odometry_inf"])  # fmt: skip
def test_unusable_input_brakes_that_follower_only(case):
    cfg, core, state, obs = _filter_setup()
    action = np.random.default_rng(0).uniform(-1, 1, (3, 2, 2))
    obs_bad, act_bad = obs.copy(), action.copy()
    b, f = 1, 0
    edit = {"nan_omega": (act_bad, 1, np.nan), "nan_v": (act_bad, 0, np.nan),
            "inf_v": (act_bad, 0, np.inf), "pixel_1e200": (obs_bad, 0, 1e200),
            "pixel_nan": (obs_bad, 1, np.nan), "pixel_beyond_image": (obs_bad, 0, 1.5),
            "flag_nan": (obs_bad, 2, np.nan),
            "odometry_inf": (obs_bad, 2 * SLOT_FEATURES, -np.inf)}  # fmt: skip
    arr, idx, value = edit[case]
    arr[b, f, idx] = value
    clean = SafetyFilter(cfg, (3, 2)).filter(obs, action)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = SafetyFilter(cfg, (3, 2)).filter(obs_bad, act_bad)
    where = np.zeros((3, 2), bool)
    where[b, f] = True
    _brakes(res, where, cfg)
    for name in ("action", "u_safe", "status", "slack", "rows", "barrier_est", "barrier_pred"):
        np.testing.assert_array_equal(getattr(res, name)[~where], getattr(clean, name)[~where],
                                      err_msg=name)  # fmt: skip


def test_fuzzed_batches_never_pass_unusable_input():
    """Random garbage (NaN, inf, huge, out-of-image values) at random places of random
    batches: every touched follower brakes, every other one gets what a clean batch gives."""
    cfg, core, state, obs = _filter_setup(copies=8)
    rng = np.random.default_rng(12)
    garbage = np.array([np.nan, np.inf, -np.inf, 1e200, -1e300, 3.0, -7.5])
    touched_total = 0
    for _ in range(40 * FUZZ_SCALE):
        action = rng.uniform(-1, 1, (8, 2, 2))
        o, a = obs.copy(), action.copy()
        touched = np.zeros((8, 2), bool)
        for _ in range(rng.integers(1, 6)):
            b, f = rng.integers(8), rng.integers(2)
            if rng.random() < 0.5:  # a finite action out of range is clipped, not unusable
                a[b, f, rng.integers(2)] = rng.choice(garbage[:3])
            else:
                col = rng.choice([0, 1, 2, 4, 5, 6, 8, 9])
                o[b, f, col] = rng.choice(garbage)
            touched[b, f] = True
        res = SafetyFilter(cfg, (8, 2)).filter(o, a)
        clean = SafetyFilter(cfg, (8, 2)).filter(obs, action)
        _brakes(res, touched, cfg)
        np.testing.assert_array_equal(res.u_safe[~touched], clean.u_safe[~touched])
        np.testing.assert_array_equal(res.status[~touched], clean.status[~touched])
        touched_total += int(touched.sum())
    assert touched_total > 80 * FUZZ_SCALE
    print(f"fuzzed {40 * FUZZ_SCALE} batches, {touched_total} followers touched")


# ============================================================================ compile cache


def _cached_call(tmp_path: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"),
           "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}  # fmt: skip
    env.pop("NUMBA_DISABLE_JIT", None)
    return subprocess.run([sys.executable, "-c", "import relmod; print(relmod.twice(20.5))"],
                          env=env, capture_output=True, text=True, timeout=120)  # fmt: skip


@pytest.mark.slow
def test_a_damaged_compile_cache_entry_is_removed_and_recompiled(tmp_path):
    """Each damage in turn on a real cache entry of a function compiled by ``visform_env.jit``;
    each later process runs, says once what it removed, and leaves a good entry behind."""
    (tmp_path / "relmod.py").write_text(textwrap.dedent("""
        from visform_env.jit import njit

        @njit
        def twice(x):
            return 2.0 * x
    """))
    first = _cached_call(tmp_path)
    assert first.returncode == 0 and first.stdout.strip() == "41.0", first.stderr
    for damage in ("truncate_nbi", "truncate_nbc", "flip_nbc"):
        suffix = damage.split("_")[1]
        (path,) = (tmp_path / "cache").rglob(f"*.{suffix}")
        blob = path.read_bytes()
        if damage.startswith("truncate"):
            path.write_bytes(blob[: len(blob) // 2])
        elif damage.startswith("empty"):
            path.write_bytes(b"")
        else:
            path.write_bytes(bytes(x ^ 0xFF if i % 7 == 0 and 200 < i < len(blob) - 200 else x
                                   for i, x in enumerate(blob)))  # fmt: skip
        healed = _cached_call(tmp_path)
        assert healed.returncode == 0, (damage, healed.stderr)
        assert healed.stdout.strip() == "41.0", damage
        # the cold-cache notice is about visform's own kernels, which this fresh cache folder
        # never holds (jit.uncached): it is not a note about the damage
        notes = [line for line in healed.stderr.splitlines()
                 if line.strip() and "compiling kernels (first run only" not in line]
        assert len(notes) == 1, (damage, healed.stderr)
        assert notes[0].startswith("visform: removed a damaged numba cache file"), damage
        assert path.name in notes[0] or path.suffix == ".nbc", damage
    again = _cached_call(tmp_path)  # recompiled into the cache: quiet from now on
    assert again.returncode == 0 and again.stdout.strip() == "41.0" and again.stderr == ""
