"""``visform_env.jit``: the threading layer a fresh process gets, and that it is thread-safe."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_a_fresh_process_never_picks_openmp():
    r = _python(STEP + "import numba\nprint(numba.threading_layer())\n")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[-1] in ("tbb", "workqueue")


@pytest.mark.slow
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


@pytest.mark.slow
def test_one_chunk_runs_the_serial_twin_with_the_parallel_numbers():
    import numpy as np

    from visform_env import core
    from visform_env.jit import ChunkedKernel

    kernel = core.advance_kernel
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


@pytest.mark.slow
def test_a_cold_cache_announces_the_compile_once_on_stderr(tmp_path):
    code = """
        import numpy as np
        from visform_env.camera import project
        from visform_env.scenario import load_scenario
        project(np.ones((3, 2)), load_scenario("paper_triangle").camera.intrinsics())
        print("ok")
    """
    cold = _python(code, NUMBA_CACHE_DIR=str(tmp_path))
    assert cold.returncode == 0, cold.stderr[-2000:]
    assert cold.stderr.count("compiling kernels (first run only, about") == 1, cold.stderr
    warm = _python(code, NUMBA_CACHE_DIR=str(tmp_path))
    assert warm.returncode == 0 and "compiling kernels" not in warm.stderr, warm.stderr


def test_another_installs_kernels_leave_the_cache_cold(tmp_path):
    """Issue 27: a fresh install next to another one (same sources, so the same cache folder)
    compiled for 27.5 s without a word. Numba files kernels by the source's own folder: only
    this install's subfolders count, and only indexes newer than their module."""
    from numba.core.caching import UserProvidedCacheLocator

    from visform_env import jit

    sources = jit.kernel_sources()
    folders = {p.parent for p in sources}
    assert len(folders) == 2 and any(p.name == "filter_kernels.py" for p in sources)
    assert all("njit" in p.read_text() for p in sources)
    cache = tmp_path / "numba"
    assert sorted(jit.uncached(cache, sources)) == sorted(folders)  # nothing at all

    def index(source: Path, fake_folder: Path | None = None) -> Path:
        where = str((fake_folder or source.parent) / source.name)
        sub = cache / UserProvidedCacheLocator.get_suitable_cache_subpath(where)
        sub.mkdir(parents=True, exist_ok=True)
        path = sub / f"{source.stem}.kernel-1.py311.nbi"
        path.write_bytes(b"")
        return path

    elsewhere = tmp_path / "other-venv" / "site-packages"
    for source in sources:  # another install's every kernel
        index(source, elsewhere / source.parent.name)
    assert sorted(jit.uncached(cache, sources)) == sorted(folders)
    core = next(p for p in sources if p.name == "core.py")
    stale = index(core)
    os.utime(stale, (core.stat().st_mtime - 10,) * 2)  # older than its source: numba drops it
    assert len(jit.uncached(cache, sources)) == 2
    index(core)  # this install's env kernels: only the safety layer's are missing
    assert jit.uncached(cache, sources) == [ROOT / "safety"]
    index(next(p for p in sources if p.name == "filter_kernels.py"))
    assert jit.uncached(cache, sources) == []


def test_the_safety_layer_is_found_where_it_is_installed(tmp_path, monkeypatch):
    """Checkout: ``safety/`` beside ``visform_env/``; wheel: ``visform/safety/``, before a
    foreign top-level ``safety`` (PyPI's) that may sit beside it."""
    from visform_env import jit

    assert jit.source_dirs() == (ROOT / "visform_env", ROOT / "safety")
    site = tmp_path / "site-packages"
    for folder in ("visform/safety", "safety"):  # ours, and PyPI's beside it
        (site / folder).mkdir(parents=True)
        (site / folder / "filter_kernels.py").write_text("")
    monkeypatch.setattr(jit, "_ROOT", site)
    assert jit.source_dirs()[1] == site / "visform" / "safety"


@pytest.mark.slow
@pytest.mark.parametrize("collision", [False, True])
def test_the_shield_gives_the_same_bits_in_one_chunk_as_split_over_threads(collision):
    """The tracker (``chunked(span=...)``: one chunk runs its span over every follower) and
    the filter kernel (its two-row and many-row variants) agree bit for bit between the
    serial path and the parallel one."""
    import dataclasses

    import numpy as np

    from visform.safety import estimation
    from visform.safety.shield import with_shield
    from visform_env.batched import BatchedFormationEnv

    assert estimation.track_kernel.span is not None
    scenario, B = ("dense10", 8) if collision else ("paper_triangle", 64)
    results = []
    for nchunks in (1, 4):
        env = with_shield(BatchedFormationEnv(scenario, B, noise={"pixel_std": 1.0,
                                                                  "dropout": 0.1}), True)
        env.filter._chunks = env.filter.tracker._chunks = nchunks
        env.reset(seed=5)
        rng = np.random.default_rng(2)
        steps = []
        for _ in range(20):
            res = env.step(rng.uniform(-1, 1, (B, env.n_followers, 2)))[-1]["shield"]
            steps.append({f.name: getattr(res, f.name) for f in dataclasses.fields(res)})
        results.append(steps)
    assert collision == bool(env.extra_rows is not None)
    for one, split in zip(*results, strict=True):
        for name, value in one.items():
            np.testing.assert_array_equal(value, split[name], err_msg=name)


@pytest.mark.slow
def test_a_single_env_behind_the_shield_compiles_no_parallel_kernel(tmp_path):
    """Below ``PARALLEL_MIN`` only serial paths run, so a first run of one env compiles no
    parallel kernel; without extra rows, not the many-row QP either."""
    r = _python("""
        import numpy as np
        import visform_env
        from visform.safety.shield import SafetyShield
        from visform.safety import estimation, filter_kernels, qp_kernel
        from visform_env import core, occlusion
        from visform_env.jit import ChunkedKernel
        env = SafetyShield(visform_env.parallel_env("paper_triangle"))
        env.reset(seed=0)
        env.step({a: np.zeros(2, np.float32) for a in env.agents})
        kernels = [k for mod in (estimation, filter_kernels, core, occlusion)
                   for k in vars(mod).values() if isinstance(k, ChunkedKernel)]
        print(sum(len(k.parallel.signatures) for k in kernels), len(kernels),
              len(filter_kernels._filter_span.signatures),
              len(qp_kernel.qp_point.signatures))
    """, NUMBA_CACHE_DIR=str(tmp_path))
    assert r.returncode == 0, r.stderr[-2000:]
    parallel, kernels, general, qp = map(int, r.stdout.split()[-4:])
    assert kernels >= 5 and parallel == 0 and general == 0 and qp == 0, r.stdout


def test_a_borrowed_array_is_the_same_memory_and_keeps_no_reference():
    """``jit.borrowed``: reads and writes go to the caller's array, strides included (a
    non-contiguous view), and calling a kernel that borrows leaves the array's Python
    reference count where it was; anything but an array is a typing error."""
    import numba
    import numpy as np

    from visform_env.jit import borrowed

    @numba.njit
    def double_first_column(a):
        view = borrowed(a)
        total = 0.0
        for i in range(view.shape[0]):
            view[i, 0] *= 2.0
            total += view[i, 1]
        return total, view.shape[0], view.strides[0]

    base = np.arange(24.0).reshape(6, 4)
    view = base[::2, 1:]  # rows 0, 2, 4; columns 1..3
    before = sys.getrefcount(view)
    for _ in range(100):
        total, rows, stride = double_first_column(view)
    assert (total, rows, stride) == (2.0 + 10.0 + 18.0, 3, view.strides[0])
    np.testing.assert_array_equal(base[::2, 1], np.array([1.0, 9.0, 17.0]) * 2.0**100)
    np.testing.assert_array_equal(base[1::2], np.arange(24.0).reshape(6, 4)[1::2])
    assert sys.getrefcount(view) == before

    @numba.njit
    def not_an_array(x):
        return borrowed(x)

    with pytest.raises(numba.errors.TypingError, match="borrowed takes an array"):
        not_an_array(1.0)


@pytest.mark.slow
def test_plain_python_mode_still_runs_the_shield():
    """``NUMBA_DISABLE_JIT=1`` (debugging) runs the kernels as Python, ``jit.borrowed``
    included: the same bits as compiled, on a few shielded steps."""
    code = """
        import numpy as np
        from visform.safety.shield import with_shield
        from visform_env.batched import BatchedFormationEnv
        env = with_shield(BatchedFormationEnv("paper_triangle", 2), True)
        env.reset(seed=0)
        rng = np.random.default_rng(1)
        for _ in range(3):
            out = env.step(rng.uniform(-1, 1, (2, 2, 2)))
        res = out[-1]["shield"]
        print(res.action.tobytes().hex(), res.barrier_pred.tobytes().hex())
    """
    plain = _python(code, NUMBA_DISABLE_JIT="1")
    assert plain.returncode == 0, plain.stderr[-2000:]
    compiled = _python(code)
    assert compiled.returncode == 0, compiled.stderr[-2000:]
    assert plain.stdout.split()[-2:] == compiled.stdout.split()[-2:]


def test_only_the_projects_own_kernels_get_the_guarded_cache(tmp_path):
    """The damaged-entry guard is the project's dispatchers' cache class: numba's own classes
    are not patched, so another numba user in the process caches as numba does (issue 28)."""
    import numba
    from numba.core import caching

    from visform_env.jit import GuardedCache, njit

    for cls, name in ((caching.Cache, "load_overload"),
                      (caching.IndexDataCacheFile, "_load_index"),
                      (caching.IndexDataCacheFile, "_load_data")):  # fmt: skip
        assert getattr(cls, name).__module__ == "numba.core.caching", (cls, name)

    def plus(x):
        return x + 1.0

    theirs = numba.njit(cache=True)(plus)
    ours, ours_parallel = njit(plus), njit(parallel=True)(plus)
    assert type(theirs._cache) is caching.FunctionCache
    assert isinstance(ours._cache, GuardedCache) and isinstance(ours_parallel._cache, GuardedCache)
    assert ours_parallel.targetoptions["parallel"] and ours.targetoptions["nogil"]
    assert ours(1.5) == theirs(1.5) == 2.5


@pytest.mark.slow
def test_a_kernel_missing_from_a_warm_cache_is_announced_too(tmp_path):
    """Issue 28: the notice appears whenever one of this install's kernels is not cached, not
    only when a whole package folder is: a second process whose cache holds the projection's
    kernels (so ``COLD_CACHE`` is False) but not the back-projection's says so before it
    compiles, naming the kernel; a third, fully warm, says nothing."""
    first = _python("""
        import numpy as np
        from visform_env.camera import project
        from visform_env.scenario import load_scenario
        project(np.ones((3, 2)), load_scenario("paper_triangle").camera.intrinsics())
    """, NUMBA_CACHE_DIR=str(tmp_path))
    assert first.returncode == 0 and "first run only" in first.stderr, first.stderr[-2000:]
    from numba.core.caching import UserProvidedCacheLocator

    from visform_env import jit

    for source in jit.kernel_sources():  # the safety layer's folder counted as cached too
        if source.name == "filter_kernels.py":
            sub = tmp_path / UserProvidedCacheLocator.get_suitable_cache_subpath(str(source))
            sub.mkdir(parents=True, exist_ok=True)
            (sub / f"{source.stem}.kernel-1.py311.nbi").write_bytes(b"")
    code = """
        import numpy as np
        import visform_env.jit as jit
        from visform_env.camera import backproject
        from visform_env.scenario import load_scenario
        assert not jit.COLD_CACHE
        backproject(np.ones((3, 2)), load_scenario("paper_triangle").camera.intrinsics())
    """
    second = _python(code, NUMBA_CACHE_DIR=str(tmp_path))
    assert second.returncode == 0, second.stderr[-2000:]
    assert second.stderr.count("compiling kernels not yet in the cache") == 1, second.stderr
    assert "_backproject_many" in second.stderr and "first run only" not in second.stderr
    third = _python(code, NUMBA_CACHE_DIR=str(tmp_path))
    assert third.returncode == 0 and "compiling" not in third.stderr, third.stderr


def test_compile_ahead_starts_nothing_on_a_warm_cache_or_when_asked_not_to(monkeypatch):
    from visform_env import jit

    monkeypatch.setattr(jit, "COLD_CACHE", False)
    assert not jit.compile_ahead("nothing", "pass")
    monkeypatch.setattr(jit, "COLD_CACHE", True)
    monkeypatch.setenv(jit.NO_AHEAD_ENV, "1")
    assert not jit.compile_ahead("nothing", "pass")
    jit.await_ahead("nothing")  # nothing started: returns at once


def test_compile_ahead_runs_in_a_second_process_that_await_waits_for(tmp_path, monkeypatch):
    """The second process gets this one's cache folder and modules, and starts no third."""
    from visform_env import jit

    monkeypatch.setattr(jit, "COLD_CACHE", True)
    monkeypatch.delenv(jit.NO_AHEAD_ENV, raising=False)
    mark = tmp_path / "done"
    code = (f"import os, pathlib, time, visform_env.jit as j; time.sleep(0.5); "
            f"pathlib.Path({str(mark)!r}).write_text(os.environ[j.NO_AHEAD_ENV] + ' ' + "
            f"str(j.CACHE_DIR) + ' ' + j.__file__)")  # fmt: skip
    assert jit.compile_ahead("probe", code)
    assert not jit.compile_ahead("probe", code)  # one process per name
    jit.await_ahead("probe")
    assert mark.read_text() == f"1 {jit.CACHE_DIR} {jit.__file__}"
    jit.await_ahead("probe")  # waited for already: a no-op


@pytest.mark.slow
def test_the_filter_compiled_ahead_is_what_a_first_shielded_step_loads(tmp_path):
    """``compile_filter`` (the second process of ``compile_filter_ahead``) compiles the filter
    kernel with the types of a real step: a later first step on that cache compiles the env's
    kernels and the tracker, never the filter's body again (single and batched shields)."""
    ahead = _python("from visform.safety.filter import compile_filter; compile_filter()",
                    NUMBA_CACHE_DIR=str(tmp_path))  # fmt: skip
    assert ahead.returncode == 0, ahead.stderr[-2000:]
    r = _python("""
        import numpy as np
        import visform_env
        import visform_env.jit as jit
        from visform.safety.shield import SafetyShield, with_shield
        from visform_env.batched import BatchedFormationEnv
        env = with_shield(BatchedFormationEnv("paper_single", 1), True)
        env.reset(seed=0)
        env.step(np.zeros((1, 1, 2)))
        single = SafetyShield(visform_env.parallel_env("paper_triangle"))
        single.reset(seed=0)
        single.step({a: np.zeros(2, np.float32) for a in single.agents})
        print(" ".join(sorted(name for name, _ in jit.COMPILES.log)))
    """, NUMBA_CACHE_DIR=str(tmp_path))
    assert r.returncode == 0, r.stderr[-2000:]
    compiled = r.stdout.split()
    assert "_track_span" in compiled and "_filter_span_few" not in compiled, compiled


def test_a_second_process_that_hangs_is_stopped_after_the_timeout(monkeypatch, tmp_path):
    from visform_env import jit

    monkeypatch.setattr(jit, "COLD_CACHE", True)
    monkeypatch.setattr(jit, "AHEAD_TIMEOUT_S", 0.2)
    monkeypatch.delenv(jit.NO_AHEAD_ENV, raising=False)
    pid = tmp_path / "pid"
    code = f"import os, pathlib, time; pathlib.Path({str(pid)!r}).write_text(str(os.getpid())); "
    assert jit.compile_ahead("hang", code + "time.sleep(60)")
    while not pid.exists() or not pid.read_text():
        time.sleep(0.05)
    jit.await_ahead("hang")  # returns after the timeout, the process stopped and reaped
    with pytest.raises(ProcessLookupError):
        os.kill(int(pid.read_text()), 0)
    assert jit.compile_ahead("hang", "pass")  # the name is free again
    jit.await_ahead("hang")
