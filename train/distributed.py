"""Ray as an execution backend: connecting (checked before any work), and running independent
work items (benchmark cells, sweep trials) as Ray tasks.

Ray is optional (the ``distributed`` extra) and imported only inside these functions, so the
rest of the project never needs it. Results come back to the driver, which alone writes files
(atomically), so a worker dying mid-item leaves nothing half-written: Ray reruns the task
(``max_retries``) and the driver writes each item once, when its one result arrives.
"""

from __future__ import annotations

import os
import socket
import sys
from collections.abc import Callable, Iterable, Sequence
from typing import Any

#: The Ray releases this project is tested with: ``low <= version < high``.
SUPPORTED_RAY = ((2, 61), (2, 62))
EXTRA = "pip install 'visform[distributed]'"
#: How often Ray reruns a task whose worker process died (a node lost, a killed process).
MAX_RETRIES = 3
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


class DistributedError(ValueError):
    """Ray missing, of an unsupported version, or no cluster at the address given."""


class WorkerLost(RuntimeError):
    """A task's worker died more often than ``max_retries`` allows (items done so far are
    kept)."""


def _version_tuple(text: str) -> tuple[int, ...]:
    parts = []
    for p in text.split(".")[:2]:
        digits = "".join(c for c in p if c.isdigit())
        parts.append(int(digits or 0))
    return tuple(parts)


def require_ray(what: str = "the ray backend"):
    """Import Ray, or raise ``DistributedError`` saying which extra to install; Ray outside
    ``SUPPORTED_RAY`` is refused by name and version."""
    try:
        import ray
    except ImportError:
        raise DistributedError(f"{what} needs Ray, which is not installed: {EXTRA}") from None
    check_ray_version(ray.__version__)
    return ray


def check_ray_version(version: str) -> None:
    low, high = SUPPORTED_RAY
    if not low <= _version_tuple(version) < high:
        raise DistributedError(
            f"Ray {version} is not supported: visform is tested with Ray "
            f">= {'.'.join(map(str, low))}, < {'.'.join(map(str, high))} ({EXTRA})"
        )


def check_address(address: str | None, timeout: float = 5.0) -> None:
    """Fail fast, naming ``address``, when no Ray head answers there (``ray.init`` would
    otherwise retry for minutes). ``None`` (a local Ray) and ``"auto"`` (the cluster this
    machine joined, found by Ray) are not probed."""
    if address is None or address == "auto":
        return
    rest = address.split("://", 1)[-1]
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise DistributedError(
            f"--address {address!r}: expected HOST:PORT (e.g. 10.0.0.1:6379, as `ray start "
            "--head` prints it), ray://HOST:PORT or auto"
        )
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as e:
        raise DistributedError(
            f"--address {address!r}: no Ray head reachable at {host}:{port} ({e}); start one "
            "with `ray start --head` there, or leave --address out for a local Ray"
        ) from None


def connect(address: str | None = None, num_cpus: int | None = None):
    """``ray.init`` once per process: the cluster at ``address``, or a local Ray with
    ``num_cpus`` worker slots (default: every core). A running session is reused."""
    ray = require_ray()
    check_address(address)
    if ray.is_initialized():
        return ray
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if address is None:  # local workers inherit this process's environment (PYTHONPATH)
        # "local", not None: ray.init() with no address joins a cluster someone else started
        # on this machine with `ray start` (seen: a test run joined another user's cluster)
        kwargs["address"], kwargs["num_cpus"] = "local", num_cpus
    else:
        kwargs["address"] = address
    ray.init(**kwargs)
    return ray


def _call(fn: Callable[[Any], Any], item: Any, threads: int) -> tuple[Any, str]:
    """The task body: ``threads`` BLAS/numba/torch threads for this task (a worker slot is
    ``threads`` CPUs), then ``fn(item)``; returns the result and the node it ran on."""
    os.environ.update({k: str(threads) for k in _THREAD_VARS})
    if "torch" in sys.modules:  # a reused worker: torch read its thread count at import
        sys.modules["torch"].set_num_threads(threads)
    import ray

    return fn(item), ray.get_runtime_context().get_node_id()


def run_tasks(
    fn: Callable[[Any], Any],
    items: Sequence[Any],
    done: Callable[[Any, Any], None],
    cpus: Callable[[Any], int] | int = 1,
    max_in_flight: int | None = None,
    max_retries: int = MAX_RETRIES,
) -> dict[int, str]:
    """Run ``fn(item)`` for every item as a Ray task on the connected cluster (``connect``
    first); ``done(item, result)`` is called on the driver, once per item, as results arrive.

    Each task reserves ``cpus(item)`` CPUs and runs with that many threads. Tasks are spread
    over the nodes (``SPREAD``). ``max_in_flight`` caps the tasks submitted at once (default:
    all). A task whose worker died is rerun up to ``max_retries`` times; an exception raised
    by ``fn`` is not retried (it would fail again) and is re-raised here with the remaining
    tasks cancelled. Returns ``{item index: node id}``."""
    ray = require_ray()
    if not ray.is_initialized():  # pragma: no cover - a programming error
        raise RuntimeError("run_tasks: call visform.train.distributed.connect() first")
    remote = ray.remote(_call)
    threads = cpus if callable(cpus) else (lambda _item, n=cpus: n)
    pending: dict[Any, int] = {}
    nodes: dict[int, str] = {}
    queue: Iterable[int] = iter(range(len(items)))
    limit = max_in_flight or len(items)

    def submit() -> None:
        for i in queue:
            n = int(threads(items[i]))
            ref = remote.options(
                num_cpus=n,
                max_retries=max_retries,
                retry_exceptions=False,
                scheduling_strategy="SPREAD",
            ).remote(fn, items[i], n)
            pending[ref] = i
            if len(pending) >= limit:
                return

    submit()
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(ready[0])
            try:
                result, node = ray.get(ready[0])
            except ray.exceptions.RayTaskError as e:
                raise e.as_instanceof_cause() from None
            except ray.exceptions.RayError as e:
                raise WorkerLost(
                    f"a Ray worker died {max_retries + 1} times running one task ({e}); "
                    "finished work is kept: rerun with --resume"
                ) from None
            nodes[i] = node
            done(items[i], result)
            submit()
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    return nodes
