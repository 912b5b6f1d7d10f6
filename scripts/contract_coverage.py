"""How many follower-steps the shield's contract covers (issue 23's "done when"), from commands.

Not a test (minutes of CPU). Two parts:

1. Random-policy runs behind the default shield of ``--steps`` steps each (``--copies`` seeded
   copies of one long episode, seeds from ``--first-seed``) on ``paper_triangle``, ``v5``,
   ``wedge10`` and ``dense10``, with a perfect camera and with faults within the contract's
   bounds (``FAULTS``: pixel noise 1 px, 10% dropout, 2 frames of delay; the contract takes
   them from ``[noise]``). Per run: follower-steps, those within the contract
   (``visform.baselines.rollout.in_contract``) and their share with occlusion-caused losses set
   aside, the out-of-contract steps by cause (``CONTRACT_CAUSES``), the violations (a leader outside
   the image on a step within the contract, with a row or not), collisions, and the relaxed
   steps of followers that lead another on which their rate box was binding (the row that
   never gives way: ``visform.safety.filter``, "Which rows give way first").
2. With ``--stress DIR`` (a ``visform stress`` output), the grid's shares from its
   ``stress.csv``: variants with a perfect camera, with faults within the contract's bounds,
   with the ArUco detector on rendered images, and those built to exceed one (the
   ``exceeds`` column), per policy.

    PYTHONPATH=$PWD python scripts/contract_coverage.py --stress docs/stress
    PYTHONPATH=$PWD python scripts/contract_coverage.py --stress docs/stress --scenarios
    PYTHONPATH=$PWD python scripts/contract_coverage.py --steps 2000 --scenarios paper_triangle

Exits 1 if any violation or collision.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

from visform.baselines.rollout import (
    CONTRACT_CAUSES,
    contract_causes,
    contract_violations,
    episode_metrics,
    in_contract,
    rollout,
)
from visform.safety.filter_kernels import rate_box_point
from visform.safety.qp import QPStatus
from visform.train.stress.run import policy_factory
from visform_env.scenario import load_scenario
from visform_env.tables import markdown_table

SCENARIOS = ("paper_triangle", "v5", "wedge10", "dense10")
#: Camera faults within the contract's bounds (the contract covers what ``[noise]`` simulates;
#: 10% dropout outlasts the 5 missed frames with probability 1e-6 per detection).
FAULTS = {"noise.pixel_std": 1.0, "noise.dropout": 0.1, "noise.delay_frames": 2}
#: Camera fields of the stress grid's overrides: a variant setting none has a perfect camera.
CAMERA_FIELDS = ("noise.pixel_std", "noise.round_pixels", "noise.dropout", "noise.delay_frames",
                 "noise.focal_scale")  # fmt: skip
#: The stress grid's detector variants (issue 31): pixels from the ArUco detector on rendered
#: images, whose error the contract's ``pixel_std`` states from a measured grid
#: (docs/vision.md), not simulated within a bound: a class of their own.
DETECTOR_FIELD = "image.sensing"


#: The ``--stress`` table's columns (``stress_shares``).
STRESS_HEAD = ("stress grid", "policy", "runs", "follower-steps", "in contract", "share",
               "violations", "collisions")  # fmt: skip


def rate_box_binding(rec, b: int) -> int:
    """Relaxed steps of copy ``b``'s followers that lead another on which the applied input sat
    on its rate box's face strictly inside the actuator box (the rate box gave way to nothing:
    the leaders' rows did)."""
    cfg = rec.config
    f = cfg.formation_graph
    index = {robot: k for k, robot in enumerate(f.followers)}
    leads = sorted({index[int(f.slot_leaders[i, s])] for i in range(len(f.followers))
                    for s in range(2) if f.slot_mask[i, s] and int(f.slot_leaders[i, s]) in index})
    lb, ub = cfg.robot.lower, cfg.robot.upper
    a, dt = cfg.resolved_contract.follower_leader_accel, cfg.drive().dt
    n, count = int(rec.length[b]), 0
    for L in leads:
        for t in np.flatnonzero(rec.status[:n, b, L] == QPStatus.RELAXED):
            prev = rec.u_safe[t - 1, b, L] if t > 0 else np.zeros(2)
            box = rate_box_point(*prev, lb[0], lb[1], ub[0], ub[1], a, dt)
            u = rec.u_safe[t, b, L]
            faces = ((u[0] <= box[0] + 1e-9 and box[0] > lb[0]) or
                     (u[0] >= box[2] - 1e-9 and box[2] < ub[0]) or
                     (u[1] <= box[1] + 1e-9 and box[1] > lb[1]) or
                     (u[1] >= box[3] - 1e-9 and box[3] < ub[1]))  # fmt: skip
            count += bool(faces)
    return count


def run(scenario: str, faults: bool, steps: int, copies: int, first_seed: int) -> dict:
    sets = {"episode.max_cycles": steps // copies, **(FAULTS if faults else {})}
    cfg = load_scenario(scenario, sets)
    rec = rollout(cfg, policy_factory("random"), list(range(first_seed, first_seed + copies)),
                  shield=True)  # fmt: skip
    row = {"follower_steps": 0, "in_contract": 0, "violations": 0, "collisions": 0,
           "rate_box_binding": 0, **{c: 0 for c in contract_causes(rec, 0)}}  # fmt: skip
    for b in range(copies):
        n = int(rec.length[b])
        row["follower_steps"] += n * rec.slot_mask.shape[0]
        row["in_contract"] += int(in_contract(rec, b).sum())
        row["violations"] += int(contract_violations(rec, b).sum())
        row["collisions"] += int(episode_metrics(rec, b)["collisions"])
        row["rate_box_binding"] += rate_box_binding(rec, b)
        for c, out in contract_causes(rec, b).items():
            row[c] += int(out.sum())
    return row


def share(in_contract: int, steps: int, occluded: int) -> str:
    rest = steps - occluded
    return f"{in_contract / rest:.2%}" if rest else "n/a"


def stress_shares(path: Path) -> list[str]:
    """The stress grid's coverage by camera class and policy, from its ``stress.csv``."""
    rows = list(csv.DictReader(open(path / "stress.csv", newline="")))
    total = {}
    for r in rows:
        if r.get("exceeds"):
            cls = "built to exceed a bound"
        elif DETECTOR_FIELD in r["overrides"]:
            cls = "ArUco detector on rendered images"
        elif any(k in r["overrides"] for k in CAMERA_FIELDS):
            cls = "faults within the bounds"
        else:
            cls = "perfect camera"
        for key in ((cls, r["policy"]), (cls, "all")):
            t = total.setdefault(key, [0, 0, 0, 0, 0, 0])
            t[0] += 1
            t[1] += int(r["follower_steps"])
            t[2] += int(r["steps_in_contract"])
            t[3] += int(r["out_occluded"])
            t[4] += int(r["violations"])
            t[5] += int(r["collisions"])
    return markdown_table(STRESS_HEAD, ([cls, pol, str(t[0]), str(t[1]), str(t[2]),
                                         share(t[2], t[1], t[3]), str(t[4]), str(t[5])]
                                        for (cls, pol), t in sorted(total.items())))  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20_000, help="steps per run (all copies)")
    ap.add_argument("--copies", type=int, default=4)
    ap.add_argument("--first-seed", type=int, default=200)
    ap.add_argument("--scenarios", nargs="*", default=list(SCENARIOS),
                    help="the random-policy runs' scenarios (none: only the --stress table)")
    ap.add_argument("--stress", type=Path, default=None, help="a visform stress output folder")
    args = ap.parse_args(argv)
    start = time.perf_counter()
    bad = 0
    if args.stress is not None:
        lines = stress_shares(args.stress)
        print("\n".join(lines))
        bad += sum(int(x.split("|")[-3]) + int(x.split("|")[-2]) for x in lines[2:]
                   if "| all |" in x)  # fmt: skip
        print()
    head = ("scenario", "camera", "follower-steps", "in contract", "share",
            *(f"out: {c}" for c in CONTRACT_CAUSES), "violations", "collisions",
            "relaxed, rate box binding")  # fmt: skip
    for k, scen in enumerate(args.scenarios):
        for faults in (False, True):
            row = run(scen, faults, args.steps, args.copies, args.first_seed)
            cells = [scen, "faults" if faults else "perfect", str(row["follower_steps"]),
                     str(row["in_contract"]),
                     share(row["in_contract"], row["follower_steps"], row["occluded"]),
                     *(str(row[c]) for c in CONTRACT_CAUSES), str(row["violations"]),
                     str(row["collisions"]), str(row["rate_box_binding"])]  # fmt: skip
            lines = markdown_table(head, [cells])
            if k == 0 and not faults:  # the header once, each row as soon as it is measured
                print(f"random policy, {args.steps} steps a run ({args.copies} copies, seeds "
                      f"{args.first_seed}..{args.first_seed + args.copies - 1}); faults: {FAULTS}")
                print("\n".join(lines[:2]))
            print(lines[2], flush=True)
            bad += row["violations"] + row["collisions"]
    print(f"{time.perf_counter() - start:.0f} s")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
