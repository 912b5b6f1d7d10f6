"""Where the batched shield's time goes: CPU ns per follower-step of the tracker kernel, the
filter kernel and the whole shielded step, and how many followers the QP corrects.

Not a test (timings vary with the machine and its load): wraps ``safety.estimation``'s
tracker kernel and ``safety.filter``'s filter kernel with ``time.process_time_ns`` (the CPU
time of every thread of the process), steps ``paper_triangle`` behind the shield at batch
``B`` with uniform random actions and prints medians over the steps after a warm-up, and the
shares of followers the shield corrected (``FilterResult.active``) and of each QP status.

    PYTHONPATH=$PWD python scripts/shield_profile.py
    PYTHONPATH=$PWD python scripts/shield_profile.py --batch 1024 --steps 40

Run it from a checkout whose ``safety`` you want to time (``PYTHONPATH`` picks it).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import safety.estimation as estimation
import safety.filter as flt
from safety.qp import QPStatus
from safety.shield import with_shield
from visform_env.batched import BatchedFormationEnv

WARMUP = 5


def _timed(kernel, into: list[int]):
    def run(*args):
        t0 = time.process_time_ns()
        out = kernel(*args)
        into.append(time.process_time_ns() - t0)
        return out

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=25)
    args = ap.parse_args()
    times: dict[str, list[int]] = {"tracker kernel": [], "filter kernel": [], "step": []}
    estimation._track_kernel = _timed(estimation._track_kernel, times["tracker kernel"])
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
