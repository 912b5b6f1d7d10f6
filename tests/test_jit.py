"""``visform_env.jit``: the threading layer a fresh process gets, and that it is thread-safe."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# a parallel kernel large enough to run in several chunks (jit.PARALLEL_MIN)
STEP = """
import numpy as np
from visform_env.batched import BatchedFormationEnv
env = BatchedFormationEnv("paper_triangle", 1024)
env.reset(seed=0)
env.step(np.zeros((1024, 2, 2)))
"""


def _python(code: str, **env: str) -> subprocess.CompletedProcess:
    environ = {**os.environ, "PYTHONPATH": str(ROOT), **env}
    environ.pop("NUMBA_THREADING_LAYER", None)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, env=environ, timeout=600, cwd=ROOT)  # fmt: skip


def test_a_fresh_process_runs_kernels_on_tbb_threads():
    from importlib.metadata import PackageNotFoundError, distribution

    try:
        distribution("tbb")
    except PackageNotFoundError:
        pytest.skip("the tbb wheel is not installed (it is declared for x86_64 only)")
    r = _python(STEP + "import numba, visform_env.jit as j\nprint(numba.threading_layer(), "
                "j.TBB_LIBRARY)\n")  # fmt: skip
    assert r.returncode == 0, r.stderr
    layer, lib = r.stdout.split()[-2:]
    assert layer == "tbb", r.stdout
    assert Path(lib).name.startswith("libtbb")


def test_a_fresh_process_never_picks_openmp():
    r = _python(STEP + "import numba\nprint(numba.threading_layer())\n")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[-1] in ("tbb", "workqueue")


def test_two_threads_may_step_batched_envs_at_once():
    """Under workqueue this aborts the process ("Nested parallel kernel launch detected");
    the default layer must not."""
    r = _python("""
        import threading
        import numpy as np
        from visform_env.batched import BatchedFormationEnv
        envs = [BatchedFormationEnv("paper_triangle", 1024) for _ in range(2)]
        for e in envs:
            e.reset(seed=0)
        def work(e):
            for _ in range(10):
                e.step(np.zeros((1024, 2, 2)))
        ts = [threading.Thread(target=work, args=(e,)) for e in envs]
        [t.start() for t in ts]
        [t.join() for t in ts]
        print("ok")
    """)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]
