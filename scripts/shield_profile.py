"""Where the batched shield's time goes: CPU ns per follower-step of the tracker kernel, the
filter kernel and the whole shielded step, and how many followers the QP corrects.

Not a test (timings vary with the machine and its load): wraps ``visform.safety.estimation``'s
tracker kernel and ``visform.safety.filter``'s filter kernel with ``time.process_time_ns`` (the CPU
time of every thread of the process), steps ``paper_triangle`` behind the shield at batch
``B`` with uniform random actions and prints medians over the steps after a warm-up, and the
shares of followers the shield corrected (``FilterResult.active``) and of each QP status.

    PYTHONPATH=$PWD python scripts/shield_profile.py
    PYTHONPATH=$PWD python scripts/shield_profile.py --batch 1024 --steps 40
    PYTHONPATH=$PWD python scripts/shield_profile.py --count --batch 256

``--count`` says how often each piece of the filter's step runs instead (in a subprocess with
``NUMBA_DISABLE_JIT=1``, so the kernels are Python functions whose calls can be counted; the
same bits as compiled, slower): per follower-step, how many QPs the sequential linearisation
solved, whether the safeguard's bisection ran, and how often the exact condition was
evaluated.

Run it from a checkout whose ``safety`` you want to time (``PYTHONPATH`` picks it).
"""

from __future__ import annotations

import argparse
import collections
import os
import statistics
import subprocess
import sys
import time

import numpy as np

import visform.safety.estimation as estimation
import visform.safety.filter as flt
from visform.safety.qp import QPStatus
from visform.safety.shield import with_shield
from visform_env.batched import BatchedFormationEnv

WARMUP = 5


def _timed(kernel, into: list[int]):
    def run(*args):
        t0 = time.process_time_ns()
        out = kernel(*args)
        into.append(time.process_time_ns() - t0)
        return out

    return run


def _count(batch: int, steps: int) -> None:
    """The ``--count`` report (run with ``NUMBA_DISABLE_JIT=1``): wraps the functions the
    filter's span calls, in the span's own globals, with counters per follower index."""
    import visform.safety.filter_kernels as fk

    span = fk.filter_span_few  # paper_triangle has no extra rows
    # per follower index: exact-condition evaluations, QPs, bisections
    checks, qps_of, bisected = collections.Counter(), collections.Counter(), collections.Counter()
    condition, safeguard, linearise = fk.condition_one, fk.safeguard_one, fk.linearise_one
    current = [0]  # the follower the QP is solved for: the one linearised last

    def condition_one(i, *a):
        checks[i] += 1
        return condition(i, *a)

    def safeguard_one(i, *a):
        before = checks[i]
        status = safeguard(i, *a)
        if checks[i] - before > 1:  # more than its final evaluation: it bisected
            bisected[i] += 1
        return status

    def linearise_one(i, *a):
        current[0] = i
        return linearise(i, *a)

    def qp(*a):
        qps_of[current[0]] += 1
        return fk.qp_point_yielding_few(*a)

    glb = span.__globals__
    glb.update(condition_one=condition_one, safeguard_one=safeguard_one,
               linearise_one=linearise_one, qp_point_yielding=qp)  # fmt: skip
    fk.condition_one = condition_one  # also the calls from inside the safeguard
    env = with_shield(BatchedFormationEnv("paper_triangle", batch), True)
    # the counters follow the discrete condition's sequential QP (a continuous one solves
    # without linearising)
    assert env.filter.options.condition == "discrete"
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    qps, evals, bis, n = [], [], [], batch * env.n_followers
    for t in range(steps):
        for c in (checks, qps_of, bisected):
            c.clear()
        with np.errstate(all="ignore"):  # as compiled: inf - inf is NaN without a warning
            env.step(rng.uniform(-1, 1, (batch, env.n_followers, 2)))
        if t >= WARMUP:
            qps.append(np.array([qps_of[i] for i in range(n)]))
            evals.append(np.array([checks[i] for i in range(n)]))
            bis.append(np.array([bisected[i] for i in range(n)]))
    qps, evals, bis = np.concatenate(qps), np.concatenate(evals), np.concatenate(bis)
    print(f"{len(qps)} follower-steps of paper_triangle at B = {batch}, uniform random actions")
    print(f"no QP (the proposal meets the exact condition) {np.mean(qps == 0):.1%}")
    hist = np.bincount(qps)
    print("QPs solved per follower-step", ", ".join(f"{k}: {v / len(qps):.1%}"
                                                 for k, v in enumerate(hist) if v))  # fmt: skip
    print(f"QPs per corrected follower-step: mean {qps[qps > 0].mean():.2f}, max {qps.max()}")
    print(f"bisection ran {np.mean(bis > 0):.2%} of follower-steps")
    print(f"exact condition evaluations: mean {evals.mean():.2f} per follower-step, "
          f"max {evals.max()}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--count", action="store_true", help="count calls instead of timing")
    args = ap.parse_args()
    if args.count:
        if os.environ.get("NUMBA_DISABLE_JIT") != "1":
            cmd = [sys.executable, __file__, "--count", "--batch", str(args.batch), "--steps",
                   str(args.steps)]  # fmt: skip
            raise SystemExit(subprocess.call(cmd, env={**os.environ, "NUMBA_DISABLE_JIT": "1"}))
        _count(args.batch, args.steps)
        return
    times: dict[str, list[int]] = {"tracker kernel": [], "filter kernel": [], "step": []}
    estimation.track_kernel = _timed(estimation.track_kernel, times["tracker kernel"])
    pick = flt.filter_kernel
    flt.filter_kernel = lambda extra: _timed(pick(extra), times["filter kernel"])
    env = with_shield(BatchedFormationEnv("paper_triangle", args.batch), True)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    active, status = [], []
    for t in range(args.steps):
        action = rng.uniform(-1, 1, (args.batch, env.n_followers, 2))
        t0 = time.process_time_ns()
        res = env.step(action)[-1]["shield"]
        times["step"].append(time.process_time_ns() - t0)
        if t >= WARMUP:
            active.append(res.active.mean())
            status.append(np.bincount(res.status.ravel(), minlength=len(QPStatus)))
    followers = args.batch * env.n_followers
    for name, ts in times.items():
        print(f"{name:15s} {statistics.median(ts[WARMUP:]) / followers:7.0f} ns per follower-step")
    print(f"corrected (active) {np.mean(active):.1%} of the followers")
    shares = np.sum(status, axis=0) / np.sum(status)
    print("QP status", ", ".join(f"{s.name.lower()} {shares[s]:.1%}" for s in QPStatus))


if __name__ == "__main__":
    main()
