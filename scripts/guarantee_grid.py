"""The shield's visibility guarantee on a wide seeded grid of the dense scenarios (issue 17).

Not a test (minutes of CPU): runs ``dense10`` and ``wedge10`` (bundled, and with issue 11's
combined camera faults) and the stress grid's random dense shapes (``visform.train.stress.run``:
``dense5_0``, ``dense7_1``, ``dense10_2``) with the random policy and both bundled PPO
policies behind the default shield, full-length episodes, on seeds the benchmark (0..9) and the
stress grid (0, 1) do not use, and prints per cell the follower-steps, those feasible and
within the contract, the steps that ended with a leader outside the safe set (true h < 0, any
leader the follower should keep in view, with a row or not) split by what the shield reported
(relaxed, otherwise out of contract, or within it:
the **violations**, which the contract promises are 0), occluded leader-steps and collisions.
Exits 1 if any violation.

    PYTHONPATH=$PWD python scripts/guarantee_grid.py                  # seeds 100..119
    PYTHONPATH=$PWD python scripts/guarantee_grid.py --seeds 5 --policies random
"""

from __future__ import annotations

import argparse
import sys
import time

from visform.baselines.rollout import episode_metrics, in_contract, outside_safe_set, rollout
from visform.safety.qp import QPStatus
from visform.train.stress.run import COMBINED_FAULTS, Variant, plan_stress, policy_factory
from visform_env.batched import BatchedFormationEnv

POLICIES = ("random", "ppo_single", "ppo_triangle")
#: Columns: follower-steps; of them feasible and within the contract; steps that ended with a
#: leader with a row outside the safe set (h < 0), and how the shield reported those: relaxed,
#: out of contract otherwise (lost, flagged, invalid:
#: ``visform.baselines.rollout.CONTRACT_CAUSES``), or within it (the violations);
#: occluded leader-steps; collisions (pair-steps).
KEYS = ("follower_steps", "in_contract", "h_below_0", "relaxed", "out_of_contract",
        "violations", "occluded", "collisions")  # fmt: skip


def variants() -> list[Variant]:
    out = []
    for scen in ("dense10", "wedge10"):
        out.append(Variant("bundled", scen))
        out.append(Variant("combined", scen, tuple(COMBINED_FAULTS.items())))
    out += [v for v in plan_stress() if v.name.startswith("dense")]
    return out


def startable(cfg, seeds) -> list[int]:
    """The seeds whose random start the scenario accepts (a dense shape's may not)."""
    ok = []
    for s in seeds:
        try:
            BatchedFormationEnv(cfg, 1).reset(seed=[s])
        except RuntimeError:
            continue
        ok.append(s)
    return ok


def cell(v: Variant, policy: str, seeds) -> dict[str, int]:
    cfg = v.config()
    seeds = startable(cfg, seeds)
    rec = rollout(cfg, policy_factory(policy), seeds, shield=True)
    row = dict.fromkeys(KEYS, 0)
    row["seeds"] = len(seeds)
    for b in range(len(seeds)):
        n = int(rec.length[b])
        m = episode_metrics(rec, b)  # contract_violations, occluded leader-steps, collisions
        st = rec.status[:n, b]
        out = outside_safe_set(rec, b)
        row["follower_steps"] += st.size
        inside = in_contract(rec, b)
        row["in_contract"] += int(inside.sum())
        row["h_below_0"] += int(out.sum())
        row["relaxed"] += int((out & (st == QPStatus.RELAXED)).sum())
        # the rest out of the contract: LOST, flagged, unusable input (relaxed counted above)
        row["out_of_contract"] += int((out & ~inside & (st != QPStatus.RELAXED)).sum())
        row["violations"] += m["contract_violations"]
        row["occluded"] += m["occluded_leader_steps"]
        row["collisions"] += int(m["collisions"])
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="episodes per cell")
    ap.add_argument("--first-seed", type=int, default=100)
    ap.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    args = ap.parse_args(argv)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    print(f"seeds {seeds[0]}..{seeds[-1]} (those a dense shape can start from), full episodes")
    print("| variant | scenario | policy | seeds | " + " | ".join(KEYS) + " |")
    print("|---" * (4 + len(KEYS)) + "|")
    total = dict.fromkeys(KEYS, 0)
    start = time.perf_counter()
    for v in variants():
        for p in args.policies:
            row = cell(v, p, seeds)
            print(f"| {v.name} | {v.scenario} | {p} | {row['seeds']} | "
                  + " | ".join(str(row[k]) for k in KEYS) + " |", flush=True)  # fmt: skip
            for k in KEYS:
                total[k] += row[k]
    print("| total | | | | " + " | ".join(str(total[k]) for k in KEYS) + " |")
    print(f"{time.perf_counter() - start:.0f} s")
    return 1 if total["violations"] else 0


if __name__ == "__main__":
    sys.exit(main())
