"""``visform stress``'s outputs: the grid's totals, per axis, as ``stress.csv`` and
``stress.md`` (``visform.train.stress.run`` plans and runs the grid).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from visform.train.stress.run import BODY_COUNTS, CAUSE_COUNTS, COLUMNS
from visform_env.io import atomic_write
from visform_env.tables import markdown_table


def totals(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The grid's sums (min h: the least; reacquire: the longest)."""
    out: dict[str, Any] = {"variants": len({(r["scenario"], r["variant"]) for r in rows}),
                           "runs": len(rows)}  # fmt: skip
    for k in COLUMNS[4:11]:
        out[k] = sum(int(r[k]) for r in rows)
    out["max_time_to_reacquire"] = max((float(r["max_time_to_reacquire"]) for r in rows),
                                       default=0.0)  # fmt: skip
    out["min_barrier"] = min((float(r["min_barrier"]) for r in rows), default=math.nan)
    for k in (*BODY_COUNTS, *CAUSE_COUNTS):
        out[k] = sum(int(r[k]) for r in rows)
    out["in_contract_share"] = share(out)
    out["min_separation"] = min((float(r["min_separation"]) for r in rows), default=math.nan)
    # the shield promises no collision only where collision rows are on: the chase policies
    # drive into their neighbours on variants without them, and those cells are counted apart
    guarded = [r for r in rows if r.get("sensing", "off") != "off"]
    out["collisions_guarded"] = sum(int(r["collisions"]) for r in guarded)
    out["min_separation_guarded"] = min((float(r["min_separation"]) for r in guarded),
                                        default=math.nan)  # fmt: skip
    return out


def share(r: dict[str, Any]) -> float:
    """The share of follower-steps within the contract, occlusion-caused losses set aside
    (``visform.baselines.rollout.CONTRACT_CAUSES``)."""
    steps = int(r["follower_steps"]) - int(r["out_occluded"])
    return int(r["steps_in_contract"]) / steps if steps else math.nan


#: What each variant varies, by the start of its name (the grid's axes).
AXES = (("fov", "field of view 30-70 deg"), ("speed", "leader speed 0.3-1.5 m/s"),
        ("line", "line leader"), ("figure_eight", "figure-eight leader"),
        ("waypoints", "rounded waypoints"), ("stationary", "stationary leader"),
        ("pixel", "pixel noise 0.5-2 px"), ("rounded", "rounding"),
        ("dropout", "dropout 10-50%"), ("delay", "delay 1-4 frames"),
        ("focal", "focal scale 0.8-1.2"), ("dt", "dt 0.02 / 0.1 s"),
        ("combined", "combined faults"), ("fast_delayed", "fast + delay + dropout"),
        ("coarse_noisy", "dt 0.1 + noise + focal 0.8"), ("border", "start near the border"),
        ("shape", "random 4-10 robot shapes"), ("dense", "random dense shapes (~1 m)"),
        ("occlusion", "occlusion + collision rows"),
        ("bundled", "other bundled scenarios"))  # fmt: skip


def axis_summary(rows: Sequence[dict[str, Any]]) -> list[tuple[str, dict[str, Any]]]:
    """``totals`` per axis of the grid (``AXES``), in its order."""
    out = []
    for prefix, label in AXES:
        part = [r for r in rows if str(r["variant"]).startswith(prefix)]
        if part:
            out.append((label, totals(part)))
    return out


#: The per-axis table's columns (``axis_row``).
AXIS_HEAD = ("axis", "runs", "follower-steps", "in contract", "share", "violations",
             "out: relaxed", "out: occluded", "out: lost", "out: assumption", "reacquire (s)",
             "min h", "collisions", "occluded", "min gap (m)")  # fmt: skip


def axis_row(label: str, a: dict[str, Any]) -> list[str]:
    """One axis's ``totals`` as the cells of ``AXIS_HEAD``."""
    return [label, str(a["runs"]), str(a["follower_steps"]), str(a["steps_in_contract"]),
            f"{a['in_contract_share']:.2%}", str(a["violations"]), str(a["out_relaxed"]),
            str(a["out_occluded"]), str(a["out_lost"]), str(a["out_assumption"]),
            f"{a['max_time_to_reacquire']:.2f}", f"{a['min_barrier']:.3g}", str(a["collisions"]),
            str(a["occluded_leader_steps"]), f"{a['min_separation']:.3g}"]  # fmt: skip


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def stress_markdown(rows: Sequence[dict[str, Any]], command: str) -> str:
    t = totals(rows)
    head = ["variant", "scenario", "policy", "sensing", "follower-steps", "in contract", "share",
            "violations", "out: relaxed", "out: occluded", "out: lost", "out: assumption",
            "out: invalid", "coasting", "reacquire (s)", "min h", "final error (m)",
            "collisions", "near misses", "occluded", "min gap (m)", "built to exceed"]  # fmt: skip
    keys = ["variant", "scenario", "policy", "sensing", "follower_steps", "steps_in_contract",
            "share", "violations", "out_relaxed", "out_occluded", "out_lost", "out_assumption",
            "out_invalid", "coasting_steps", "max_time_to_reacquire", "min_barrier",
            "final_formation_error", *BODY_COUNTS, "min_separation", "exceeds"]  # fmt: skip
    lines = [
        "# Stress grid of the shield's contract",
        "",
        f"`{command}`",
        "",
        f"{t['variants']} variants x policies = {t['runs']} runs, {t['follower_steps']} "
        f"follower-steps, {t['steps_in_contract']} within the contract (docs/contract.md: "
        f"feasible, every leader with a row, no assumption seen to break): "
        f"**{t['in_contract_share']:.2%}** of those not lost to occlusion. **Violations** (a "
        f"step within the contract that still ended with a leader it should keep in view out of "
        f"the image, with a row or not): **{t['violations']}**. Out of contract, by cause: "
        f"relaxed (infeasible QP) {t['out_relaxed']}, a leader lost to occlusion "
        f"{t['out_occluded']} (set aside from the share), lost otherwise {t['out_lost']} "
        f"(longest time to reacquire {t['max_time_to_reacquire']:.2f} s), an assumption seen to "
        f"break {t['out_assumption']}, unusable input {t['out_invalid']}; coasting (in "
        f"contract) {t['coasting_steps']}; least true h {t['min_barrier']:.3g} (below 0 only on "
        "out-of-contract steps: anywhere else it would count as a violation). Variants built "
        "to exceed a bound say which in the last column. **Collisions** (pair-steps with "
        "overlapping bodies) where collision rows are on (`sensing` not `off`, the shield's "
        f"promise): **{t['collisions_guarded']}**, least gap {t['min_separation_guarded']:.3g} m; "
        f"in all cells, with those without collision rows (no promise): {t['collisions']}; "
        f"near misses (within collision.margin) {t['near_misses']}; least gap between bodies "
        f"{t['min_separation']:.3g} m; occluded leader-steps {t['occluded_leader_steps']}.",
        "",
        *markdown_table(AXIS_HEAD, (axis_row(label, a) for label, a in axis_summary(rows))),
        "",
        "Every variant and policy:",
        "",
    ]
    shown = ({**r, "share": f"{share(r):.2%}"} for r in rows)
    lines += markdown_table(head, ([_fmt(r[k]) for k in keys] for r in shown))
    return "\n".join(lines) + "\n"


def write_outputs(rows: Sequence[dict[str, Any]], out: str | Path, command: str) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(COLUMNS))
    w.writeheader()
    for r in rows:
        w.writerow({k: _fmt(r[k]) for k in COLUMNS})
    text = buf.getvalue()
    atomic_write(out / "stress.csv", lambda fh: fh.write(text))
    md = stress_markdown(rows, command)
    atomic_write(out / "stress.md", lambda fh: fh.write(md))


__all__ = ["totals", "write_outputs"]
