"""The benchmark's processes and files under faults: no orphans after a SIGKILL, one run per
out folder, corrupt cached cells recomputed with a notice."""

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

import train.benchmark.run as bm_run
from train.benchmark import BenchmarkError, BenchmarkSpec, read_results, run_benchmark
from train.benchmark.run import out_lock

ROOT = Path(__file__).resolve().parents[1]

SMALL = BenchmarkSpec(
    scenarios=("paper_single",),
    policies=("nominal", "cbf"),
    episodes=2,
    sweeps=("pixel_noise=0,1",),
    sweep_scenario="paper_single",
    sets=("episode.duration=2",),
)


@pytest.fixture(scope="module")
def full(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("procs") / "full"
    run_benchmark(SMALL, out, jobs=1, resume=False, progress=False, plots=False)
    return out


def _deterministic(rows):
    from train.benchmark import NONDETERMINISTIC

    return [{k: v for k, v in r.items() if not k.startswith(NONDETERMINISTIC)} for r in rows]


# ----------------------------------------------------------------------------- the lock


def test_a_second_run_on_a_busy_out_folder_fails_clearly(tmp_path, monkeypatch):
    out = tmp_path / "busy"
    monkeypatch.setattr(bm_run, "run_job", lambda job: pytest.fail("no cell should run"))
    with out_lock(out):
        for resume in (False, True):
            with pytest.raises(BenchmarkError, match=r"in use by another benchmark \(pid \d+\)"):
                run_benchmark(SMALL, out, jobs=1, resume=resume, progress=False)
    assert not (out / "cells").exists()


def test_the_lock_is_released_by_a_killed_holder(tmp_path, full):
    """A stale lock file (its holder SIGKILLed) does not block the next run."""
    out = tmp_path / "stale"
    shutil.copytree(full, out)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path; from train.benchmark.run import "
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
    del stripped["sha256"]
    cells[2].write_text(json.dumps(stripped))

    calls = []
    real = bm_run.run_job
    monkeypatch.setattr(bm_run, "run_job", lambda job: calls.append(job) or real(job))
    notes: list[str] = []
    rows = run_benchmark(
        SMALL, out, jobs=1, resume=True, progress=False, plots=False, log=notes.append
    )
    corrupt = [n for n in notes if "corrupt" in n]
    assert len(corrupt) == 3, notes
    assert any(cells[0].name in n and "checksum mismatch" in n for n in corrupt)
    assert any(cells[1].name in n and "unreadable" in n for n in corrupt)
    assert any(cells[2].name in n and "no checksum" in n for n in corrupt)
    assert 1 <= len(calls) <= 3  # only the rollouts behind the three cells
    assert len(rows) == 6
    assert _deterministic(read_results(out / "results.csv")) == _deterministic(
        read_results(full / "results.csv")
    )
    for p in cells[:3]:  # rewritten whole, with a checksum that holds
        rec = json.loads(p.read_text())
        assert rec["sha256"] == bm_run._digest(rec)
    # a clean resume reports nothing and runs nothing
    notes.clear()
    monkeypatch.setattr(bm_run, "run_job", lambda job: pytest.fail("no cell should run"))
    run_benchmark(SMALL, out, jobs=1, resume=True, progress=False, plots=False, log=notes.append)
    assert not [n for n in notes if "corrupt" in n]


# ----------------------------------------------------------------------------- orphans


def _children(pid: int) -> set[int]:
    kids = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with open(task / "children") as fh:
            kids |= {int(p) for p in fh.read().split()}
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"  # a zombie has ended; only its reaping is pending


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
            kids |= _children(proc.pid)
            for k in list(kids):
                kids |= _children(k) if _alive(k) else set()
            assert proc.poll() is None, "the benchmark ended before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.05)
        kids |= _children(proc.pid)
        assert len(kids) >= 2, kids  # two workers (and the resource tracker)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        t0 = time.monotonic()
        while any(_alive(k) for k in kids) and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        left = [k for k in kids if _alive(k)]
        print(f"children gone {time.monotonic() - t0:.2f} s after the SIGKILL")
        assert not left, f"orphans still alive 10 s after the SIGKILL: {left}"
        assert len(list(out.glob("cells/*.json"))) < 20  # it was killed mid-run
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
