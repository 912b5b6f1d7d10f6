"""``visform stress``'s process pool (``visform.train.stress.run``): its workers end with it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import alive, descendants, sigkill_and_survivors

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_sigkilled_stress_run_leaves_no_worker_processes(tmp_path):
    script = tmp_path / "stress.py"
    script.write_text(textwrap.dedent("""
        from visform.train.stress.run import run_stress
        if __name__ == "__main__":
            run_stress(quick=True, jobs=2)
    """))
    proc = subprocess.Popen([sys.executable, str(script)], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    kids: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while len(kids) < 2:  # two workers (and the resource tracker) spawned
            assert proc.poll() is None and time.monotonic() < deadline
            kids |= descendants(proc.pid)
            time.sleep(0.05)
        time.sleep(8.0)  # the workers import and run their initialiser
        kids |= descendants(proc.pid)
        left = sigkill_and_survivors(proc, kids)
        assert not left, f"workers still alive 10 s after the SIGKILL: {left}"
    finally:  # no orphan left behind by a failure either
        for k in kids | (descendants(proc.pid) if proc.poll() is None else set()):
            if alive(k):
                os.kill(k, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
