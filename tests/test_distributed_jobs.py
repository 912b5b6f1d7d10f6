"""``ray job submit`` as docs/ray.md's "As Ray jobs" recipe has it: a head started here with
its dashboard (which serves jobs; the ``cluster`` extra, ``ray[default]``), then a benchmark
and a sweep submitted to it with the current directory (a relative scenario file) as the job's
``working_dir``, each job's driver on the head with ``--address auto``.

Skipped without ``ray[default]`` (aiohttp: the dashboard). The outputs are where a job's
``--out`` lands: in the job's working directory on the head.
"""

from __future__ import annotations

import csv
import os
import secrets
import shutil
import sys
from pathlib import Path

import pytest
from test_distributed_nodes import _end, _free_port, _run

pytest.importorskip("aiohttp", reason="ray job submit needs ray[default] (the cluster extra)")
pytestmark = [pytest.mark.ray]

ROOT = Path(__file__).resolve().parent.parent


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_ray_job_submit_runs_a_benchmark_and_a_sweep(tmp_path):
    from visform_env.scenario import scenario_path

    tag = f"/tmp/vfjob{os.getpid()}"  # short: Ray's socket paths must fit 107 bytes
    port, dash, agent = _free_port(), _free_port(), _free_port()
    bin_dir = str(Path(sys.executable).parent)
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "VIRTUAL_ENV")}
    # Ray 2.61 clusters authenticate with a token; this one's own, not the account's file
    env.update(PYTHONPATH=str(ROOT), PATH=f"{bin_dir}:{env.get('PATH', '')}",
               RAY_AUTH_TOKEN=secrets.token_hex(32), RAY_worker_niceness="0")  # fmt: skip
    ray = str(Path(bin_dir) / "ray")
    work = tmp_path / "job"
    work.mkdir()
    (work / "mine.toml").write_text(
        scenario_path("paper_single").read_text().replace('name = "paper_single"', 'name = "mine"')
    )
    submit = [ray, "job", "submit", "--address", f"http://127.0.0.1:{dash}", "--working-dir",
              ".", "--", "python", "-m", "visform"]  # fmt: skip
    try:
        _run([ray, "start", "--head", f"--port={port}", "--num-cpus=2",
              "--node-ip-address=127.0.0.1", f"--temp-dir={tag}", "--include-dashboard=true",
              "--dashboard-host=127.0.0.1", f"--dashboard-port={dash}",
              f"--dashboard-agent-listen-port={agent}", "--disable-usage-stats"], work, env,
             300)  # fmt: skip
        _run([*submit, "benchmark", "--backend", "ray", "--address", "auto", "--scenarios",
              "mine.toml", "--policies", "nominal", "--policies", "cbf", "--episodes", "1",
              "--sweeps", "none", "--set", "episode.duration=2", "--out", "bench",
              "--no-progress"], work, env, 600)  # fmt: skip
        _run([*submit, "sweep", "--backend", "ray", "--address", "auto", "--scenario",
              "mine.toml", "--grid", "learning_rate=1e-3,3e-4", "--seeds", "0", "--timesteps",
              "256", "--set", "episode.duration=2", "--hp", "copies=4", "--hp", "n_steps=64",
              "--hp", "batch_size=64", "--hp", "n_epochs=1", "--hp", "eval_episodes=1",
              "--reports", "1", "--out", "sweep", "--no-progress"], work, env, 600)  # fmt: skip
        # each job ran in its own copy of the working directory, on the head
        bench = [p for p in Path(tag).rglob("bench/results.csv") if "working_dir_files" in str(p)]
        sweep = [p for p in Path(tag).rglob("sweep/sweep.csv") if "working_dir_files" in str(p)]
        assert len(bench) == 1 and len(sweep) == 1, (bench, sweep)
        rows = _csv(bench[0])
        assert [(r["scenario"], r["policy"]) for r in rows] == [("mine", "nominal"),
                                                                ("mine", "cbf")]  # fmt: skip
        trials = _csv(sweep[0])
        assert sorted(float(r["learning_rate"]) for r in trials) == [3e-4, 1e-3]
        assert all(r["status"] == "finished" and int(r["num_timesteps"]) == 256 for r in trials)
    finally:
        _end(tag)
        shutil.rmtree(tag, ignore_errors=True)
