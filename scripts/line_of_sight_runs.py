"""How long each loss of sight to a body lasts behind the shield (issue 25: could the tracker
coast through them?). For one or more scenarios and policies, seeded episodes behind the
batched shield; every maximal run of consecutive frames on which a body hid a tracked leader
is one occlusion, counted by its length in frames against ``contract.missed_frames`` (the frames
the tracker coasts, ``visform_env.contract``).

    python scripts/line_of_sight_runs.py crossing wedge10 [--policies cbf] [--seeds 3]
        [--set section.field=value ...]

Per scenario and policy: the number of occlusions, the leader-steps they hid, how many of them
(and of their steps) lasted at most ``missed_frames`` frames (a tracker coasting within its
budget would have carried them), the longest, and the share of follower-steps in which the
shield reported a leader lost (``QPStatus.LOST``).
"""

from __future__ import annotations

import argparse

import numpy as np

from visform.baselines.rollout import rollout
from visform.safety.qp import QPStatus
from visform.train.registry import resolve_policy
from visform_env.scenario import load_scenario


def run_lengths(hidden: np.ndarray) -> list[int]:
    """Lengths of the maximal runs of True along axis 0 of ``hidden`` ``(T, ...)``, over every
    other index."""
    flat = hidden.reshape(hidden.shape[0], -1)
    out: list[int] = []
    for col in flat.T:
        padded = np.concatenate(([False], col, [False])).astype(np.int8)
        edges = np.flatnonzero(np.diff(padded))
        out += list(edges[1::2] - edges[::2])
    return out


def measure(name: str, policy: str, seeds: list[int], sets: list[str]) -> dict:
    cfg = load_scenario(name, sets)
    coast = cfg.resolved_contract.missed_frames
    rec = rollout(cfg, resolve_policy(policy, shield=True)[0], seeds, shield=True)
    runs: list[int] = []
    lost = steps = 0
    for b in range(len(seeds)):
        n = int(rec.length[b])
        runs += run_lengths(rec.occluded[1 : n + 1, b] & rec.slot_mask)
        lost += int((rec.status[:n, b] == QPStatus.LOST).sum())
        steps += n * rec.slot_mask.shape[0]
    r = np.asarray(runs, dtype=np.int64)
    short = r <= coast
    return dict(missed_frames=coast, occlusions=len(r), occluded_steps=int(r.sum()),
                short=int(short.sum()), short_steps=int(r[short].sum()),
                longest=int(r.max()) if len(r) else 0,
                lengths_p50_90=(np.percentile(r, [50, 90]).tolist() if len(r) else None),
                lost_share=round(lost / max(steps, 1), 4))  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="+")
    ap.add_argument("--policies", nargs="+", default=["cbf"])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    a = ap.parse_args()
    for name in a.scenarios:
        for policy in a.policies:
            out = measure(name, policy, list(range(a.seeds)), a.sets)
            print(f"{name} {policy}: {out}", flush=True)


if __name__ == "__main__":
    main()
