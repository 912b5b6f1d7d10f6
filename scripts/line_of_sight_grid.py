"""Leader-steps lost to occlusion behind the shield, with the line-of-sight barrier off and on
(issue 25's targets): dense10, wedge10 and the stress grid's dense and random shapes, for the
paper's method (``cbf``), ``random``, ``ppo_single``, ``ppo_triangle`` and the generalist.

    python scripts/line_of_sight_grid.py [--seeds 5] [--duration 40] [--stress-duration 15]
        [--cells dense10 ...] [--policies cbf ...] [--set section.field=value ...]
        [--out FILE.json]

Per cell and setting: ``occluded`` (leader-steps a body hid, ``body_metrics``), ``rms_err``
(the episodes' mean RMS formation error, m), ``contract_viol`` (feasible steps within the
contract that ended with a leader out of the image: the contract's 0), ``relaxed`` (QP steps
that softened rows), ``collisions`` (pair-steps with overlapping bodies). Every episode is
seeded (0..seeds-1), the same for both settings; the stress variants are ``plan_stress()``'s.
``--set`` overrides apply to both settings (``barriers.priority`` with ``line_of_sight`` after
``visibility``: the barrier yields to the leaders' rows, ``visform.safety.barriers.protocol``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from visform.baselines.rollout import body_metrics, contract_violations, episode_metrics, rollout
from visform.safety.qp import QPStatus
from visform.train.registry import resolve_policy
from visform.train.stress.run import plan_stress
from visform_env.scenario import load_scenario
from visform_env.tables import markdown_table

POLICIES = ("cbf", "random", "ppo_single", "ppo_triangle", "generalist")
_FACTORIES: dict[str, object] = {}


def policy_factory(name: str):
    """The policy's factory, behind the shield; a model is loaded once."""
    if name not in _FACTORIES:
        _FACTORIES[name] = resolve_policy(name, shield=True)[0]
    return _FACTORIES[name]
OFF = {"barriers.line_of_sight.enabled": False}
ON = {"barriers.line_of_sight.enabled": True}


def cells() -> list[tuple[str, object]]:
    """``(label, config)``: the two bundled scenarios, then the stress grid's shapes."""
    out = [(name, load_scenario(name)) for name in ("dense10", "wedge10")]
    for v in plan_stress():
        if v.name.startswith(("dense", "shape")) and not v.name.endswith("_faults"):
            out.append((v.name, v.config()))
    return out


def measure(cfg, policy: str, seeds: list[int], duration: float, los: bool,
            sets: tuple[str, ...] = ()) -> dict:  # fmt: skip
    cfg = load_scenario(cfg, list(sets))
    cfg = load_scenario(cfg, {"episode.duration": min(cfg.episode.duration, duration),
                              **(ON if los else OFF)})  # fmt: skip
    rec = rollout(cfg, policy_factory(policy), seeds, shield=True)
    out = dict(occluded=0, rms_err=0.0, contract_viol=0, relaxed=0, collisions=0, steps=0)
    for b in range(len(seeds)):
        n = int(rec.length[b])
        body, m = body_metrics(rec, b), episode_metrics(rec, b)
        out["occluded"] += body["occluded_leader_steps"]
        out["collisions"] += body["collisions"]
        out["rms_err"] += m["rms_formation_error"] / len(seeds)
        out["contract_viol"] += int(contract_violations(rec, b).sum())
        out["relaxed"] += int((rec.status[:n, b] == QPStatus.RELAXED).sum())
        out["steps"] += n * rec.slot_mask.shape[0]
    out["wall_s"] = round(rec.wall_time, 1)
    return out


HEADER = ("cell", "policy", "occluded off", "occluded on", "fall", "rms err off (m)",
          "rms err on (m)", "change", "relaxed off", "relaxed on", "contract viol. on",
          "collisions on")


def markdown(rows: list[dict]) -> str:
    """The rows as the table docs/barriers.md shows (``visform_env.tables.markdown_table``)."""
    cells = []
    for r in rows:
        off, on = r["off"], r["on"]
        fall = ("n/a" if off["occluded"] == 0 else
                "inf" if on["occluded"] == 0 else f"{off['occluded'] / on['occluded']:.1f}x")
        change = 100 * (on["rms_err"] / off["rms_err"] - 1)
        cells.append((r["cell"], r["policy"], str(off["occluded"]), str(on["occluded"]), fall,
                      f"{off['rms_err']:.3f}", f"{on['rms_err']:.3f}", f"{change:+.1f}%",
                      str(off["relaxed"]), str(on["relaxed"]), str(on["contract_viol"]),
                      str(on["collisions"])))  # fmt: skip
    return "\n".join(markdown_table(HEADER, cells))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--duration", type=float, default=40.0, help="bundled scenarios (s)")
    ap.add_argument("--stress-duration", type=float, default=15.0,
                    help="the stress grid's variants (s; its DURATION)")
    ap.add_argument("--cells", nargs="*", help="labels to run (default: all)")
    ap.add_argument("--policies", nargs="*", default=list(POLICIES))
    ap.add_argument("--set", dest="sets", action="append", default=[],
                    help="section.field=value, both settings (repeatable)")
    ap.add_argument("--out", help="write the rows as JSON here")
    ap.add_argument("--markdown", nargs="+", metavar="JSON",
                    help="print the table of these --out files and stop")
    args = ap.parse_args(argv)
    if args.markdown:
        rows = []
        for path in args.markdown:
            with open(path, encoding="utf-8") as fh:
                rows += json.load(fh)
        print(markdown(rows))
        return
    seeds = list(range(args.seeds))
    rows = []
    for label, cfg in cells():
        if args.cells and label not in args.cells:
            continue
        for policy in args.policies:
            row = {"cell": label, "policy": policy}
            for los in (False, True):
                start = time.perf_counter()
                bundled = label in ("dense10", "wedge10")
                m = measure(cfg, policy, seeds,
                            args.duration if bundled else args.stress_duration, los,
                            tuple(args.sets))  # fmt: skip
                row["on" if los else "off"] = m
                print(f"{label:12s} {policy:12s} los={'on ' if los else 'off'} {m} "
                      f"({time.perf_counter() - start:.0f} s)", flush=True)
            off, on = row["off"]["occluded"], row["on"]["occluded"]
            row["fall"] = float("inf") if on == 0 and off > 0 else (off / on if on else 1.0)
            rows.append(row)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1, default=float)
    print(json.dumps([(r["cell"], r["policy"], r["off"]["occluded"], r["on"]["occluded"],
                       round(np.float64(r["fall"]), 2)) for r in rows]), file=sys.stderr)


if __name__ == "__main__":
    main()
