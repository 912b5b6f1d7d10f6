"""Per-QP time of the exact CBF-QP solver, batched, for m = 2, 4, 8, 16 rows.

Not a test (timings vary with the machine and its load): prints the median over repeats of
the nanoseconds per QP of ``solve_cbf_qp`` (the public call, Python checks included) and of
the compiled ``qp_many`` it calls (CPU time by default, ``--wall`` for wall-clock time), at
N = 1024 and 4096, on random feasible instances (rows
through a common point of the box, the nominal input outside some of them) and infeasible ones
(two conflicting rows plus random feasible-looking ones, in random order).

    PYTHONPATH=$PWD NUMBA_NUM_THREADS=1 python scripts/qp_speed.py
    PYTHONPATH=$PWD python scripts/qp_speed.py --rows 2 4 8 --sizes 1024 --repeats 9

Run it from a checkout whose ``safety`` you want to time (``PYTHONPATH`` picks it).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

LB, UB = np.array([-1.5, -2.0]), np.array([1.5, 2.0])  # the scenarios' actuator box


def instances(n: int, m: int, feasible: bool, seed: int = 0):
    """``n`` random ``m``-row CBF-QPs in the actuator box; feasible ones share a point of the
    box, infeasible ones hold two rows that exclude each other inside the box."""
    rng = np.random.default_rng(seed + 1000 * m + feasible)
    u0 = rng.uniform(LB, UB, (n, 2)) * 1.2
    a = rng.normal(size=(n, m, 2)) * 10.0 ** rng.uniform(-0.5, 0.5, (n, m, 1))
    nrm = np.linalg.norm(a, axis=-1)
    p = rng.uniform(LB, UB, (n, 1, 2)) * 0.8  # a point every row keeps (feasible instances)
    if not feasible:
        p = rng.uniform(LB, UB, (n, m, 2)) * 0.8  # each row keeps its own point
    b = np.einsum("nmi,nmi->nm", a, np.broadcast_to(p, a.shape)) - nrm * rng.uniform(0, 0.5, (n, m))
    if not feasible and m >= 2:
        # rows 0 and 1: n . (u - c) >= r and n' . (u - c) >= r with n' nearly -n: empty
        c = rng.uniform(LB, UB, (n, 2)) * 0.8
        ang = rng.uniform(0, 2 * np.pi, n)
        n0 = np.stack([np.cos(ang), np.sin(ang)], -1)
        ang1 = ang + np.pi + rng.uniform(-0.3, 0.3, n)
        n1 = np.stack([np.cos(ang1), np.sin(ang1)], -1)
        r = rng.uniform(0.05, 0.5, n)
        for j, nj in ((0, n0), (1, n1)):
            s = nrm[:, j, None]
            a[:, j] = s * nj
            b[:, j] = s[:, 0] * (np.einsum("ni,ni->n", nj, c) + r)
        order = np.argsort(rng.random((n, m)), axis=1)  # the conflict anywhere in the list
        a = np.take_along_axis(a, order[..., None], 1)
        b = np.take_along_axis(b, order, 1)
    return u0, np.ascontiguousarray(a), np.ascontiguousarray(b)


def median_ns(fn, n: int, repeats: int, clock, min_time: float = 0.05) -> float:
    fn()  # compile / warm up
    reps = 1
    while True:
        t0 = clock()
        for _ in range(reps):
            fn()
        if clock() - t0 >= min_time or reps >= 1 << 12:
            break
        reps *= 2
    times = []
    for _ in range(repeats):
        t0 = clock()
        for _ in range(reps):
            fn()
        times.append((clock() - t0) / reps)
    return statistics.median(times) / n * 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, nargs="+", default=[2, 4, 8, 16])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 4096])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--wall", action="store_true",
                    help="wall-clock time (default: this process's CPU time, which other jobs on "
                    "a shared machine do not inflate; qp_many runs in one thread)")
    ap.add_argument("--cap", type=int, default=4096,
                    help="time at most this many instances (a slow solver: fewer, per-QP)")
    args = ap.parse_args()
    clock = time.perf_counter if args.wall else time.process_time

    import numba

    from visform.safety.qp import QPStatus, solve_cbf_qp
    from visform.safety.qp_kernel import qp_many

    print(f"numba threads {numba.get_num_threads()}; ns per QP ({'wall' if args.wall else 'CPU'} "
          f"time), median of {args.repeats}")
    print(f"{'rows':>4} {'kind':>10} {'N':>6} {'relaxed':>8} {'solve_cbf_qp':>13} {'qp_many':>9}")
    for m in args.rows:
        for feasible in (True, False):
            for n in args.sizes:
                u0, A, b = instances(n, m, feasible)
                k = min(n, args.cap)
                u0, A, b = u0[:k], A[:k], b[:k]
                lb2, ub2 = np.tile(LB, (k, 1)), np.tile(UB, (k, 1))
                mask = np.ones((k, m), bool)
                out = np.empty((k, 2)), np.empty(k, np.int8), np.empty((k, m))
                relaxed = np.mean(solve_cbf_qp(u0, A, b, LB, UB).status == QPStatus.RELAXED)
                def api(u0=u0, A=A, b=b):
                    solve_cbf_qp(u0, A, b, LB, UB)

                def kernel(u0=u0, A=A, b=b, mask=mask, lb2=lb2, ub2=ub2, out=out):
                    qp_many(u0, A, b, mask, lb2, ub2, 1e4, 1e-9, *out)

                t_api = median_ns(api, k, args.repeats, clock)
                t_ker = median_ns(kernel, k, args.repeats, clock)
                kind = "feasible" if feasible else "infeasible"
                note = "" if k == n else f"  (timed on {k})"
                print(f"{m:>4} {kind:>10} {n:>6} {relaxed:>8.2f} {t_api:>13.1f} {t_ker:>9.1f}"
                      f"{note}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
