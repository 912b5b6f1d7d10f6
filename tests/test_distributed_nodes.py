"""Two Ray nodes that share nothing with the driver but the machine: the test that would have
caught every path the distributed backend once assumed (docs/ray.md, "On a cluster").

The head node runs from this checkout's environment with no CPUs (so no task runs there); the
worker node is started by ``ray start`` from a second virtual environment (another install
path: visform installed as a wheel, not this checkout), with its own working directory and
home folder (so its own signing key). The driver, in a third working directory, runs a
benchmark with a relative scenario file, a shipped model and a model it trained itself; its
results.csv must be the local backend's, every column but the wall times.

It needs the second environment: ``VISFORM_SECOND_VENV=/tmp/v2`` naming a venv with visform's
dependencies (``python -m venv /tmp/v2 && /tmp/v2/bin/pip install torch==2.13.0 &&
/tmp/v2/bin/pip install -c constraints.txt '.[train,distributed]'``); the test installs this
checkout's visform into it first (``pip install --no-deps``), so both nodes run the same code.
Without the variable it is skipped. Slow: the worker node compiles the kernels for its install
path on its first run (minutes on a loaded machine).
"""

from __future__ import annotations

import csv
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from visform.train.benchmark import NONDETERMINISTIC

ROOT = Path(__file__).resolve().parent.parent
VENV = os.environ.get("VISFORM_SECOND_VENV")
pytestmark = [
    pytest.mark.ray,
    pytest.mark.skipif(not VENV, reason="VISFORM_SECOND_VENV (a second venv) is not set"),
]
#: what every process of the test must not inherit from this one
_DROP = ("PYTHONPATH", "VISFORM_KEY_FILE", "VISFORM_KEY", "RAY_ADDRESS", "VIRTUAL_ENV",
         "NUMBA_CACHE_DIR")  # set in this process by visform_env.jit: each home its own


def _env(home: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in _DROP and not k.startswith("XDG_")}
    home.mkdir(parents=True, exist_ok=True)
    return {**env, "HOME": str(home), "RAY_worker_niceness": "0", **extra}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ours(tag: str) -> list[int]:
    """Processes whose command line names ``tag`` (the cluster's own temp folder)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if tag.encode() in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                continue
    return pids


def _end(tag: str) -> None:
    """SIGKILL every process of the cluster whose temp folder is ``tag`` (its own, by id)."""
    for pid in _ours(tag):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return [{k: v for k, v in r.items() if not k.startswith(NONDETERMINISTIC)}
                for r in csv.DictReader(fh)]  # fmt: skip


def _run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: float) -> str:
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{cmd}\n{res.stdout[-2000:]}\n{res.stderr[-4000:]}"
    return res.stderr


def test_benchmark_on_two_nodes_with_different_paths_homes_and_installs(tmp_path):
    v2 = Path(VENV)
    t0 = time.monotonic()
    _run([str(v2 / "bin" / "pip"), "install", "-q", "--no-deps", "--no-build-isolation",
          str(ROOT)], ROOT, _env(tmp_path / "pip"), 600)  # fmt: skip
    # the same code on both sides, by the digest the workers compare
    probe = "from visform.train.distributed import code_version; print(code_version())"
    here = subprocess.run(
        [sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    ).stdout  # fmt: skip
    there = subprocess.run(
        [str(v2 / "bin" / "python"), "-c", probe], cwd=tmp_path, capture_output=True,
        text=True, env=_env(tmp_path / "h"),
    ).stdout  # fmt: skip
    assert here.strip() and here == there, (here, there)

    tag = f"/tmp/vf2n{os.getpid()}"  # short: Ray's socket paths must fit 107 bytes
    port = _free_port()
    head_cwd, worker_cwd, driver = (tmp_path / n for n in ("head", "worker", "driver"))
    for d in (head_cwd, worker_cwd, driver):
        d.mkdir()
    head_env = _env(tmp_path / "home_head", PYTHONPATH=str(ROOT))
    worker_env = _env(tmp_path / "home_worker")
    driver_env = _env(tmp_path / "home_driver", PYTHONPATH=str(ROOT))
    ray_here = str(Path(sys.executable).parent / "ray")
    address = f"127.0.0.1:{port}"
    # Ray 2.61 clusters use token authentication: one token, copied to every node's home
    _run([ray_here, "get-auth-token", "--generate"], head_cwd, head_env, 120)
    token = (tmp_path / "home_head" / ".ray" / "auth_token").read_bytes()
    for home in ("home_worker", "home_driver"):
        (tmp_path / home / ".ray").mkdir(parents=True)
        (tmp_path / home / ".ray" / "auth_token").write_bytes(token)
    try:
        _run([ray_here, "start", "--head", f"--port={port}", "--num-cpus=0",
              "--node-ip-address=127.0.0.1", f"--temp-dir={tag}", "--include-dashboard=false",
              "--disable-usage-stats"], head_cwd, head_env, 300)  # fmt: skip
        _run([str(v2 / "bin" / "ray"), "start", f"--address={address}", "--num-cpus=2",
              "--node-ip-address=127.0.0.1", "--disable-usage-stats"], worker_cwd,
             worker_env, 300)  # fmt: skip
        t_cluster = time.monotonic()

        # the driver's own files: a scenario by relative path and a model trained here
        from visform_env.scenario import scenario_path

        (driver / "mine.toml").write_text(
            scenario_path("paper_single").read_text().replace(
                'name = "paper_single"', 'name = "mine"')
        )  # fmt: skip
        vf = [sys.executable, "-m", "visform"]
        _run([*vf, "train", "--scenario", "mine.toml", "--timesteps", "256", "--out", "run",
              "--set", "episode.duration=2", "--hp", "copies=4", "--hp", "n_steps=64",
              "--hp", "batch_size=64", "--hp", "n_epochs=1", "--hp", "eval_episodes=1",
              "--no-progress"], driver, driver_env, 600)  # fmt: skip
        bench = [*vf, "benchmark", "--scenarios", "mine.toml", "--policies", "nominal",
                 "--policies", "ppo_single+shield", "--policies", "run/model.zip+shield",
                 "--episodes", "2", "--sweeps", "none", "--set", "episode.duration=2",
                 "--no-progress"]  # fmt: skip
        _run([*bench, "--out", "local", "-j", "1"], driver, driver_env, 600)
        t_local = time.monotonic()
        _run([*bench, "--out", "ray", "--backend", "ray", "--address", address], driver,
             driver_env, 1200)  # fmt: skip
        t_ray = time.monotonic()
    finally:
        _end(tag)
    local, ray = _rows(driver / "local" / "results.csv"), _rows(driver / "ray" / "results.csv")
    assert len(local) == 3 and [r["policy"] for r in local] == [
        "nominal", "ppo_single+shield", "run/model.zip+shield"]  # fmt: skip
    assert ray == local
    # every cell ran on the worker node (the head has no CPU), under its own home: its kernels
    # were compiled there
    assert list((tmp_path / "home_worker" / ".cache" / "visform" / "numba").iterdir())
    print(f"\ninstall {t_cluster - t0:.1f} s (pip + two ray start), local benchmark "
          f"{t_local - t_cluster:.1f} s incl. training, ray benchmark {t_ray - t_local:.1f} s")
