"""Running the benchmark: the worker pool, the cell cache and resume.

Cells run in parallel processes (spawned, one BLAS thread each) or in-process (``jobs=1``) and
are cached one JSON file each under ``out/cells`` (keyed by a hash of what the cell computes),
so an interrupted benchmark resumes where it stopped and produces the same table.

Reliability: workers end when the benchmark process dies (a ``SIGKILL`` leaves no orphans);
one benchmark at a time per out folder (``out/.lock``, held for the whole run, released by the
OS when the holder dies); every cell file carries an HMAC of its content under this account's
signing key (``visform_env.io``), and a cell that fails the check on resume (damaged, edited,
or written elsewhere) is recomputed with a notice.

(Just over 400 lines: one job, running cells so that a kill at any moment resumes to the same
table; the pool, the cache and the lock serve that together.)
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from functools import lru_cache
from pathlib import Path
from typing import Any

from visform.train.benchmark.plan import (
    METRICS,
    BenchmarkError,
    BenchmarkSpec,
    Cell,
    Job,
    plan_benchmark,
)
from visform.train.benchmark.report import IQM_PARTS, write_outputs
from visform.train.stats import iqm_ci
from visform_env.io import (
    as_stored,
    atomic_write,
    check_stored_config,
    folder_lock,
    parse_json,
    read_file,
    record_signature,
    signed_here,
    write_json,
)
from visform_env.logs import get_logger
from visform_env.scenario import load_scenario


class WorkerError(RuntimeError):
    """A worker process died (finished cells stay cached)."""


#: How cells execute: processes on this machine, or Ray tasks (``visform.train.distributed``).
BACKENDS = ("local", "ray")
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


@contextlib.contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Spawned workers inherit the environment: one BLAS/OpenMP thread each (set before they
    import numpy/torch), so J workers use J cores rather than J x cores."""
    old = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def die_with_parent(parent: int, poll_s: float = 0.2) -> None:
    """End this worker when the benchmark process ``parent`` dies, even by ``SIGKILL`` (which
    runs no clean-up in the parent). Linux: the kernel sends ``SIGKILL`` on the parent's death
    (``PR_SET_PDEATHSIG``); everywhere: a daemon thread sees the parent change and exits."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            import ctypes
            import signal

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()


def _init_worker(parent: int | None = None) -> None:
    if parent is not None:
        die_with_parent(parent)
    os.environ.update({k: "1" for k in _THREAD_VARS})
    if "torch" in sys.modules:  # pragma: no cover - torch is imported lazily, with the model
        sys.modules["torch"].set_num_threads(1)


# every model of `visform learned`'s table (7 seed groups of 5 and the generalist, 36) stays
# loaded in a worker: its jobs run sorted by cost, so a smaller cache reloaded groups in turn
@lru_cache(maxsize=64)
def _learned_factory(path: str, digest: str, trust: bool = False) -> Callable:
    # torch's threads: load_model sets them (OMP_NUM_THREADS, which _init_worker sets to 1)
    from visform.train.policy import load_learned_policy

    # verified again here, with this account's key, from the bytes this process reads once:
    # a file swapped since the plan is refused (its signature, or the planned digest of the
    # bytes, no longer fits), never loaded
    with warnings.catch_warnings():  # the planning process warned once already
        warnings.simplefilter("ignore", UserWarning)
        return load_learned_policy(path, trust=trust, digest=digest)


def with_content(job: Job, verified: dict[str, tuple[str, str, tuple]]) -> Job:
    """``job`` for a worker that shares no files with this process: the scenario file's bytes
    and each model's files as verified here (``verified`` caches them by path: read and
    checked once per model), so a node needs neither the driver's paths nor its signing key
    (the worker checks the bytes against the digest planned, verified here under this
    account's key or ``trust``)."""
    from visform.train.policy import ModelError, policy_digest, verify_model

    source = Path(job.source)
    data = read_file(source) if source.suffix == ".toml" else None
    blobs = []
    if job.kind != "scripted":
        for path, digest in job.members or ((job.base, job.digest),):
            if path not in verified:
                with warnings.catch_warnings():  # the plan warned once already
                    warnings.simplefilter("ignore", UserWarning)
                    v = verify_model(path, job.trust)
                if policy_digest(v.files) != digest:
                    raise ModelError(f"{path!r} changed since the benchmark was planned")
                folder = Path(path).resolve().parent
                files = {**v.files, "manifest.json": read_file(folder / "manifest.json")}
                verified[path] = (digest, folder.name, tuple(sorted(files.items())))
            blobs.append(verified[path])
    return dataclasses.replace(job, source_bytes=data, blobs=tuple(blobs))


def _laid_out(job: Job) -> tuple[str, tuple[tuple[str, str], ...], str]:
    """``(scenario source, model (path, digest) pairs, base model path)`` on this worker:
    ``job``'s own, or the files it carries written once under this process's temp folder
    (keyed by their digests)."""
    import tempfile

    root = Path(tempfile.gettempdir()) / f"visform-{os.getuid() if hasattr(os, 'getuid') else 0}"
    source = job.source
    if job.source_bytes is not None:
        digest = hashlib.sha256(job.source_bytes).hexdigest()[:16]
        path = root / "scenarios" / digest / Path(job.source).name
        _write_once(path, job.source_bytes)
        source = str(path)
    if not job.blobs:
        return source, job.members, job.base
    pairs = []
    for digest, name, files in job.blobs:
        folder = root / "models" / digest[:16] / name
        for fname, data in files:
            _write_once(folder / fname, data)
        pairs.append((str(folder / "model.zip"), digest))
    return source, tuple(pairs) if job.members else (), pairs[0][0]


def _write_once(path: Path, data: bytes) -> None:
    if path.is_file() and path.read_bytes() == data:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda fh: fh.write(data), mode="wb")


def run_job(job: Job) -> dict[str, Any]:
    """One rollout of ``job.seeds``: per-episode metrics (the worker's entry point). A seed
    group's models each run an equal consecutive share of the seeds; the episodes pooled."""
    from visform.baselines.registry import resolve_policy
    from visform.baselines.rollout import episode_metrics, rollout

    source, members, base = _laid_out(job)
    # shipped bytes were verified on the driver (``with_content``) and are pinned by digest
    trust = job.trust or bool(job.blobs)
    cfg = load_scenario(source, job.sets)
    if job.field:
        cfg = load_scenario(cfg, {job.field: job.value})
    if job.kind == "scripted":
        parts = [(resolve_policy(job.base, job.shield, 0)[:2], job.seeds)]
    else:
        models = members or ((base, job.digest),)
        share = len(job.seeds) // len(models)
        parts = [
            ((_learned_factory(path, digest, trust), job.shield),
             job.seeds[i * share : (i + 1) * share])
            for i, (path, digest) in enumerate(models)
        ]
    episodes, wall = [], 0.0
    for (factory, shielded), seeds in parts:
        rec = rollout(cfg, factory, list(seeds), shield=shielded)
        wall += rec.wall_time
        for b, seed in enumerate(seeds):
            m = episode_metrics(rec, b)
            m["formation_reached"] = float(math.isfinite(m["time_to_formation"]))
            episodes.append({"seed": seed, "steps": m["steps"], **{k: m[k] for k in METRICS}})
    return {"episodes": episodes, "wall_time": wall}


def _execute(
    jobs: list[Job],
    n_jobs: int,
    done: Callable[[Job, dict[str, Any]], None],
    backend: str = "local",
    address: str | None = None,
    ship: tuple[bool, bool] = (False, False),
) -> None:
    """Run ``jobs`` (largest first) in-process (``n_jobs == 1``), in spawned processes, or as
    Ray tasks (``backend="ray"``: a local Ray of ``n_jobs`` CPUs, or the cluster at
    ``address``; ``ship``: ``connect``'s ``(ship_code, share_key)``; the tasks carry the
    scenario files' and models' bytes, ``with_content``); ``done`` is called in this process
    as each finishes."""
    jobs = sorted(jobs, key=lambda j: -j.cost)
    if not jobs:  # a fully cached resume: nothing to start, Ray least of all
        return
    if backend == "ray":
        from visform.train.distributed import connect, run_tasks

        connect(address, num_cpus=n_jobs if address is None else None, ship_code=ship[0],
                share_key=ship[1])  # fmt: skip
        verified: dict[str, tuple[str, str, tuple]] = {}
        shipped = [with_content(j, verified) for j in jobs]
        originals = {id(s): j for s, j in zip(shipped, jobs, strict=True)}
        run_tasks(run_job, shipped, lambda s, r: done(originals[id(s)], r))
        return
    if n_jobs == 1 or len(jobs) <= 1:
        for job in jobs:
            done(job, run_job(job))
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    ctx = multiprocessing.get_context("spawn")
    with _single_threaded_children():
        pool = ProcessPoolExecutor(
            max_workers=min(n_jobs, len(jobs)),
            mp_context=ctx,
            initializer=_init_worker,
            initargs=(os.getpid(),),
        )
        try:
            futures = {pool.submit(run_job, job): job for job in jobs}
            for fut in as_completed(futures):
                done(futures[fut], fut.result())
        except BrokenProcessPool as e:
            pool.shutdown(wait=False, cancel_futures=True)
            raise WorkerError(
                "a benchmark worker process died; cells finished so far are cached (--resume "
                "continues). Calling run_benchmark from a script needs the "
                "`if __name__ == '__main__':` guard (workers are spawned), or use jobs=1"
            ) from e
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


def _from_json(x: Any) -> Any:
    """Undo ``visform_env.io.write_json``'s encoding of non-finite floats."""
    if x is None:
        return math.nan
    if x == "inf":
        return math.inf
    if x == "-inf":
        return -math.inf
    return x


def _cell_record(cell: Cell, result: dict[str, Any], seeds: list[int]) -> dict[str, Any]:
    from visform.train.stats import aggregate

    per = [{k: float(_from_json(e[k])) for k in METRICS} for e in result["episodes"]]
    return {
        "key": cell.key,
        "scenario": cell.scenario,
        "policy": cell.policy.name,
        "shield": cell.policy.shield,
        "model": cell.policy.digest,
        "sweep": cell.sweep,
        "field": cell.field,
        "value": cell.value,
        "seeds": seeds,
        "wall_time": result["wall_time"],
        "aggregate": aggregate(per),
        "episodes": result["episodes"],
    }


def _cell_signature(rec: dict[str, Any]) -> str:
    """HMAC-SHA256 of a cell record as stored (canonical JSON, without its ``signature``)
    under this account's key (``visform_env.io.record_signature``): a cell edited and
    re-hashed by someone without the key no longer fits it."""
    return record_signature(as_stored(rec))


def _write_cell(path: Path, rec: dict[str, Any]) -> dict[str, Any]:
    """Write a cell record with its signature; returns the record as resume will read it."""
    write_json(path, {**rec, "signature": _cell_signature(rec)})
    return json.loads(path.read_text())


def _load_cached(path: Path, cell: Cell, seeds: list[int]) -> tuple[dict[str, Any] | None, str]:
    """The cached record of ``cell`` and ``""``, or ``None`` and why it cannot be used
    (``""`` when there is no file: nothing to report). The file is read once and the bytes
    checked are the bytes used."""
    if not path.exists() and not path.is_symlink():
        return None, ""
    try:
        rec = parse_json(read_file(path), path)
    except (OSError, ValueError) as e:
        return None, f"unreadable ({type(e).__name__})"
    if not isinstance(rec, dict) or "signature" not in rec:
        return None, "no signature"
    if not signed_here(rec):
        return None, "signature mismatch (edited, or not written on this account)"
    if rec.get("key") != cell.key or rec.get("seeds") != seeds:
        return None, (f"written for another cell or other seeds (cell {rec.get('key')!r}, not "
                      f"{cell.key!r})")  # fmt: skip
    if not all(m in rec.get("aggregate", {}) for m in METRICS):
        return None, "metrics missing"
    return rec, ""


@contextlib.contextmanager
def out_lock(out: Path) -> Iterator[None]:
    """Hold ``out/.lock`` for the whole run so a second benchmark on the same folder fails at
    once (``visform_env.io.folder_lock``)."""
    if out.exists() and not out.is_dir():
        raise BenchmarkError(f"--out {str(out)!r} is a file, expected a folder")
    with folder_lock(out, "benchmark", BenchmarkError):
        yield


def _row(rec: dict[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {
        "scenario": rec["scenario"],
        "policy": rec["policy"],
        "shield": bool(rec["shield"]),
        "sweep": rec["sweep"],
        "value": rec["value"],
        "episodes": len(rec["seeds"]),
    }
    for m in METRICS:
        a = rec["aggregate"][m]
        for part in ("mean", "ci_low", "ci_high"):
            row[f"{m}_{part}"] = float(_from_json(a[part]))
    # from the episodes, not the cached aggregate: cells cached before these columns existed
    # give them too, without a rerun
    for m in METRICS:
        values = [float(_from_json(e[m])) for e in rec["episodes"]]
        iqm = iqm_ci(values)
        for part, v in zip(IQM_PARTS, iqm, strict=True):
            row[f"{m}_{part}"] = v
    return row


def check_out_dir(out: Path, config: dict[str, Any], resume: bool) -> None:
    """Refuse an output folder holding another benchmark, or results without ``resume``."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise BenchmarkError(f"--out {str(out)!r} is a file, expected a folder")
    check_stored_config(out / "benchmark.json", config, "a benchmark", BenchmarkError)
    cached = list((out / "cells").glob("*.json")) if (out / "cells").is_dir() else []
    if not resume and (cached or (out / "results.csv").exists()):
        raise BenchmarkError(
            f"--out {str(out)!r} already holds benchmark results ({len(cached)} cached cells); "
            "pass --resume to continue it, or choose another --out"
        )


def run_benchmark(
    spec: BenchmarkSpec,
    out: Path,
    jobs: int,
    resume: bool,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    plots: bool = True,
    backend: str = "local",
    address: str | None = None,
    ship_code: bool = False,
    share_key: bool = False,
) -> list[dict[str, Any]]:
    """Run (or resume) the benchmark into ``out``; returns the rows of ``results.csv``.

    Everything is validated before any work: ``spec`` (``plan_benchmark``), ``out``
    (``check_out_dir``) and, for ``backend="ray"``, Ray itself and ``address``. ``log``
    receives notes such as skipped policies (default: stderr); ``plots=False`` skips the
    figures (tables only). ``backend`` chooses how cells execute (``"local"``: processes on
    this machine, ``jobs`` of them; ``"ray"``: Ray tasks, on a local Ray of ``jobs`` CPUs or
    the cluster at ``address``; ``ship_code`` / ``share_key``: this visform and this account's
    signing key sent to the workers, ``visform.train.distributed.runtime_env``); the results
    are the same either way."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise BenchmarkError(f"jobs: expected an integer >= 1, got {jobs!r}")
    if backend not in BACKENDS:
        raise BenchmarkError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "ray":
        from visform.train.distributed import check_address, require_ray

        require_ray()
        check_address(address)
    elif address is not None:
        raise BenchmarkError("--address needs --backend ray")
    log = log or get_logger(__name__).info
    out = Path(out)
    plan = plan_benchmark(spec)
    with out_lock(out):  # first: a running benchmark is named as such, not as "results"
        check_out_dir(out, plan.config, resume)
        return _run_locked(plan, out, jobs, resume, progress, log, plots, backend, address,
                           (ship_code, share_key))  # fmt: skip


def _run_locked(
    plan,
    out: Path,
    jobs: int,
    resume: bool,
    progress: bool,
    log: Callable,
    plots: bool,
    backend: str = "local",
    address: str | None = None,
    ship: tuple[bool, bool] = (False, False),
) -> list[dict[str, Any]]:
    for note in plan.notes:
        log(note)
    write_json(out / "benchmark.json", plan.config)

    cells_dir = out / "cells"
    records: dict[str, dict[str, Any]] = {}
    for cell in plan.cells if resume else ():
        rec, why = _load_cached(cells_dir / f"{cell.key}.json", cell, plan.seeds)
        if rec is not None:
            records[cell.key] = rec
        elif why:
            log(
                f"cell {cell.key}.json ({cell.scenario} {cell.policy.name} {cell.sweep}) is "
                f"corrupt ({why}); recomputing it"
            )
    pending = [c for c in plan.cells if c.key not in records]
    by_run: dict[str, list[Cell]] = {}
    for c in pending:
        by_run.setdefault(c.run, []).append(c)

    from tqdm import tqdm

    bar = tqdm(
        total=len(plan.cells),
        initial=len(records),
        desc="benchmark",
        unit="cell",
        disable=not progress,
    )

    def done(job: Job, result: dict[str, Any]) -> None:
        for cell in by_run[job.run]:
            # what resume would read back: the same numbers either way
            path = cells_dir / f"{cell.key}.json"
            records[cell.key] = _write_cell(path, _cell_record(cell, result, plan.seeds))
            bar.update(1)
            bar.set_postfix_str(f"{cell.scenario} {cell.policy.name} {cell.sweep}", refresh=False)

    try:
        _execute([plan.jobs[r] for r in by_run], jobs, done, backend, address, ship)
    finally:
        bar.close()
    rows = [_row(records[c.key]) for c in plan.cells]
    write_outputs(plan, rows, out, plots)
    return rows
