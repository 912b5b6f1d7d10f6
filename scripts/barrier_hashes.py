"""Hashes of seeded shielded rollouts: the visibility barrier's results before and after a change
to the shield's barrier composition (issue 25: bit-identical).

    python scripts/barrier_hashes.py            # one line per scenario: sha256 of the arrays
    python scripts/barrier_hashes.py --set collision.sensing=range --set noise.pixel_std=1 \
        crossing dense10 wedge10                # the range-sensed collision rows, 1 px of noise

Each run is the paper's method (``cbf``) and ``random`` behind the batched shield, seeds 0..3,
``episode.duration`` shortened to 6 s; ``line_of_sight`` is switched off where the scenario has
it, so the figures compare the rows the shield had before the barrier protocol. The hash covers
the applied inputs, QP status, slack, rows, true barriers and poses of every step.
"""

from __future__ import annotations

import argparse
import hashlib

import numpy as np

from visform.baselines.registry import resolve_policy
from visform.baselines.rollout import rollout
from visform_env.scenario import load_scenario

SCENARIOS = ("paper_single", "paper_triangle", "crossing", "dense10", "wedge10")


def digest(name: str, policy: str, los: bool, sets: tuple[str, ...] = ()) -> str:
    """``sets``: ``section.field=value`` overrides, applied after the 6 s duration."""
    over = {"episode": {"duration": 6.0}}
    if los:
        over["barriers"] = {"line_of_sight": {"enabled": False}}
    try:
        cfg = load_scenario(name, **over)
    except Exception:  # a checkout without the [barriers] section (before the protocol)
        cfg = load_scenario(name, episode={"duration": 6.0})
    if sets:
        cfg = load_scenario(cfg, list(sets))
    factory, _, _ = resolve_policy(policy, shield=True)
    rec = rollout(cfg, factory, [0, 1, 2, 3], shield=True)
    h = hashlib.sha256()
    for a in (rec.u_safe, rec.status, rec.slack, rec.rows, rec.barrier, rec.poses):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=list(SCENARIOS))
    ap.add_argument("--set", dest="sets", action="append", default=[],
                    help="section.field=value, applied to every scenario (repeatable)")
    args = ap.parse_args()
    for name in args.scenarios:
        for policy in ("cbf", "random"):
            print(name, policy, digest(name, policy, True, tuple(args.sets)), flush=True)
