"""Shared fixtures."""

from __future__ import annotations

import os
import types
import warnings

import pytest

#: The fuzz and property tests' size, times this factor: ``VISFORM_FUZZ_SCALE=50 python -m
#: pytest tests/test_reliability.py tests/test_qp.py`` is the long run the README reports; the
#: suite runs at 1.
FUZZ_SCALE = int(os.environ.get("VISFORM_FUZZ_SCALE", "1"))


@pytest.hookimpl(tryfirst=True)  # before ``-m`` deselects: it must see the added marks
def pytest_collection_modifyitems(config, items):
    """A test that trains or starts Ray is slow too, so ``pytest -m "not slow"`` (the fast tier,
    CONTRIBUTING.md) leaves it out without every such test carrying two marks."""
    for item in items:
        if item.get_closest_marker("training") or item.get_closest_marker("ray"):
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session", autouse=True)
def _signing_key(tmp_path_factory):
    """Manifests signed in the tests use a key of their own, not the account's
    (``visform_env.io.key_path``); subprocesses inherit it."""
    old = os.environ.get("VISFORM_KEY_FILE")
    os.environ["VISFORM_KEY_FILE"] = str(tmp_path_factory.mktemp("key") / "manifest.key")
    yield
    if old is None:
        os.environ.pop("VISFORM_KEY_FILE", None)
    else:
        os.environ["VISFORM_KEY_FILE"] = old


@pytest.fixture(scope="session")
def pz_test() -> types.SimpleNamespace:
    """PettingZoo's conformance tests.

    ``pettingzoo.test.api_test`` imports ``pettingzoo.classic.connect_four_v3`` at module level,
    which emits PettingZoo's own "old environment creation API" DeprecationWarning; with
    ``filterwarnings = error`` that import would fail. The warning is about PettingZoo's
    bundled example envs, not ours, so it is silenced for this import only.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from pettingzoo.test import (
            api_test,
            max_cycles_test,
            parallel_api_test,
            parallel_seed_test,
        )
    return types.SimpleNamespace(
        api_test=api_test,
        max_cycles_test=max_cycles_test,
        parallel_api_test=parallel_api_test,
        parallel_seed_test=parallel_seed_test,
    )


def alive(pid: int) -> bool:
    """Whether process ``pid`` runs (Linux ``/proc``; a zombie has ended, only its reaping is
    pending)."""
    from pathlib import Path

    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def descendants(pid: int) -> set[int]:
    """Every process below ``pid``, children of children included (Linux ``/proc``; a process
    that ends while it is read is skipped)."""
    from pathlib import Path

    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = {int(k) for k in (task / "children").read_text().split()}
            except OSError:
                continue
            todo += list(kids - out)
            out |= kids
    return out


def sigkill_and_survivors(proc, kids: set[int], wait_s: float = 10.0) -> list[int]:
    """SIGKILL ``proc``, then the ``kids`` still alive ``wait_s`` s later (none, if they die
    with their parent)."""
    import signal
    import time

    proc.send_signal(signal.SIGKILL)
    proc.wait()
    t0 = time.monotonic()
    while any(alive(k) for k in kids) and time.monotonic() - t0 < wait_s:
        time.sleep(0.05)
    print(f"children gone {time.monotonic() - t0:.2f} s after the SIGKILL")
    return [k for k in kids if alive(k)]
