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


def test_one_chunk_runs_the_serial_twin_with_the_parallel_numbers():
    import numpy as np

    from visform_env import core
    from visform_env.jit import ChunkedKernel

    kernel = core._advance_kernel
    assert isinstance(kernel, ChunkedKernel)
    rng = np.random.default_rng(0)
    B, followers, lower, upper = 64, np.array([1, 2]), np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    poses, action = rng.normal(size=(B, 3, 3)), rng.uniform(-1.2, 1.2, size=(B, 2, 2))

    def advance(nchunks):
        out = poses.copy(), np.zeros((B, 3, 2)), np.zeros((B, 2, 2))
        kernel(out[0], action, followers, lower, upper, 0.1, out[1], out[2], nchunks)
        return out

    for one, split in zip(advance(1), advance(4), strict=True):
        np.testing.assert_array_equal(one, split)
    calls, serial = [], kernel.serial
    kernel.serial = lambda *a: calls.append(a[-1]) or serial(*a)
    try:
        advance(1)
        advance(4)
    finally:
        kernel.serial = serial
    assert calls == [1]  # only the one-chunk call ran the serial twin


def test_a_cold_cache_announces_the_compile_once_on_stderr(tmp_path):
    code = """
        import numpy as np
        from visform_env.camera import project
        from visform_env.config import load_scenario
        project(np.ones((3, 2)), load_scenario("paper_triangle").camera.intrinsics())
        print("ok")
    """
    cold = _python(code, NUMBA_CACHE_DIR=str(tmp_path))
    assert cold.returncode == 0, cold.stderr[-2000:]
    assert cold.stderr.count("compiling kernels (first run only, about") == 1, cold.stderr
    warm = _python(code, NUMBA_CACHE_DIR=str(tmp_path))
    assert warm.returncode == 0 and "compiling kernels" not in warm.stderr, warm.stderr
