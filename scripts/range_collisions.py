"""Collisions behind the shield under adversarial chase policies, with the collision rows from
the simulator's positions (``collision.sensing = "ground_truth"``) or from the range sensor
(``"range"``): issue 25 item 5's targets.

For every scenario x policy x pixel noise x sensing mode, one batched rollout of full
episodes over the seeds behind the default shield. Per cell: follower-steps, follower-steps
with the follower's body overlapping another (collisions), the least gap between two bodies
(m), the follower-steps on which at least one collision row was active, relaxed QPs, and the
mean final formation error; with the range sensor, how many follower-steps used the
tracker's estimate of the scripted leader's velocity and on how many the true velocity was
beyond its stated bound ``eps_w`` (the assumption ``docs/contract.md`` lists).

    PYTHONPATH=$PWD python scripts/range_collisions.py [--seeds 0 1 2 3 4] [--sensing range]
        [--neighbours worst_case]
    PYTHONPATH=$PWD python scripts/range_collisions.py --stress --sensing range
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from visform.safety.collision import CollisionRows
from visform.safety.qp import QPStatus
from visform.safety.shield import BatchedSafetyShield
from visform.train.stress.run import policy_factory
from visform_env.batched import BatchedFormationEnv
from visform_env.scenario import load_scenario

SCENARIOS = ("crossing", "dense10", "wedge10", "v5")
POLICIES = ("chase_nearest", "chase_leader")


def run_cell(scenario: str, policy: str, seeds: list[int], pixel_std: float, sensing: str,
             neighbours: str = "reciprocal", sets: tuple[str, ...] = ()) -> dict:  # fmt: skip
    """One cell: every seed's episode stepped together behind the shield; ``sets`` dotted
    overrides (``"collision.dropout=0.2"``) applied last."""
    from visform_env.scenario import parse_override

    extra = {f"{sec}.{name}": value for sec, name, value in map(parse_override, sets)}
    cfg = load_scenario(scenario, {"noise.pixel_std": pixel_std, "collision.sensing": sensing,
                                   "collision.neighbours": neighbours, **extra})  # fmt: skip
    env = BatchedFormationEnv(cfg, len(seeds), autoreset=False)
    shield = BatchedSafetyShield(env)
    barrier = shield.extra_rows["collision"]  # the barrier set's collision instance
    rows = barrier.collision_rows
    assert isinstance(rows, CollisionRows)
    active_steps = [0]
    collision_rows = barrier.rows

    def counted(e):  # once a step, inside the shield's filter call
        A, b, act = collision_rows(e)
        active_steps[0] += int(act.any(-1)[~done].sum())
        return A, b, act

    barrier.rows = counted
    # the stated assumption on the tracker (docs/contract.md): ||w - w_hat|| <= eps_w where used
    beyond, used = [0], [0]
    if sensing == "range":
        estimate = rows.leader_velocity

        def checked(track, poses):
            w, eps_w, known = estimate(track, poses)
            true = env.sim_state.vel_world[:, None, rows.leader]
            out = np.hypot(*(w - true).transpose(2, 0, 1)) > eps_w
            beyond[0] += int((out & known)[~done].sum())
            used[0] += int(known[~done].sum())
            return w, eps_w, known

        rows.leader_velocity = checked
    pol = policy_factory(policy)(shield)  # the stress grid's policies, PPO models included
    obs, _ = shield.reset(seed=seeds)
    pol.reset(seed=seeds[0])
    B, F = len(seeds), env.n_followers
    done = np.zeros(B, bool)
    steps = collisions = relaxed = 0
    gap = np.inf
    err = np.zeros(B)
    for _ in range(env.core.max_steps):
        obs, _, term, trunc, info = shield.step(pol.act_batch(obs))
        live = ~done
        steps += int(live.sum()) * F
        collisions += int((info["collisions"][live] > 0).sum())  # follower-steps touching
        gap = min(gap, float(info["min_separation"][live].min()))
        relaxed += int((info["shield"].status[live] == QPStatus.RELAXED).sum())
        err[live] = np.abs(env.sim_state.formation_error[live]).sum((-1, -2)) / F
        done |= term | trunc
        if done.all():
            break
    return {"scenario": scenario, "policy": policy, "pixel_std": pixel_std, "sensing": sensing,
            "follower_steps": steps, "collisions": collisions, "min_gap": gap,
            "row_active_steps": active_steps[0], "relaxed": relaxed,
            "final_formation_error": float(err.mean()), "velocity_estimates": used[0],
            "beyond_velocity_bound": beyond[0]}  # fmt: skip


def stress_cells(sensing: str, policies: tuple[str, ...], seeds: tuple[int, ...]) -> None:
    """The stress grid's variants with collision rows on (its random shapes, dense shapes, the
    occluded triangle and the bundled scenarios beyond the paper's two, bundled and with the
    combined faults) with ``collision.sensing`` set, every policy given, as ``visform stress``
    runs them (``run_job``): one markdown row per run."""
    from visform.train.stress.run import Job, Variant, plan_stress, run_job

    scen = ("random_triangle", "diamond_waypoints", "v5", "wedge10", "dense10", "crossing")
    chosen = [v for v in plan_stress()
              if v.name.startswith(("shape", "dense", "occlusion")) or v.scenario in scen]
    print("| variant | scenario | policy | follower-steps | collisions | least gap (m) | relaxed "
          "| violations | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for v in chosen:
        v = Variant(v.name, v.scenario, (*v.sets, ("collision.sensing", sensing)))
        if not v.config().collision.enabled:
            continue
        for p in policies:
            t = time.perf_counter()
            r = run_job(Job(v, p, seeds))
            print(f"| {r['variant']} | {r['scenario']} | {p} | {r['follower_steps']} | "
                  f"{r['collisions']} | {r['min_separation']:.3f} | {r['relaxed_steps']} | "
                  f"{r['violations']} | {time.perf_counter() - t:.0f} |", flush=True)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--policies", nargs="+", default=list(POLICIES))
    ap.add_argument("--pixel-std", type=float, nargs="+", default=[0.0, 1.0])
    ap.add_argument("--sensing", nargs="+", default=["ground_truth", "range"])
    ap.add_argument("--neighbours", default="reciprocal", choices=["reciprocal", "worst_case"])
    ap.add_argument("--set", dest="sets", nargs="+", default=[],
                    help="dotted overrides for every cell, e.g. collision.dropout=0.2")
    ap.add_argument("--stress", action="store_true",
                    help="the stress grid's collision cells instead (--sensing: one mode; "
                         "--policies default: the grid's; --seeds default 0 1)")  # fmt: skip
    a = ap.parse_args()
    if a.stress:
        from visform.train.stress.run import POLICIES as GRID

        explicit = "--policies" in sys.argv
        explicit_seeds = "--seeds" in sys.argv
        stress_cells(a.sensing[0], tuple(a.policies) if explicit else GRID,
                     tuple(a.seeds) if explicit_seeds else (0, 1))  # fmt: skip
        return
    print("| scenario | policy | pixel_std | sensing | follower-steps | collisions | least gap (m) "
          "| steps with collision rows active | relaxed | final formation error (m) "
          "| leader velocity estimates used | beyond eps_w | s |")
    print("|" + "---|" * 13)
    for scen in a.scenarios:
        for pol in a.policies:
            for std in a.pixel_std:
                for sensing in a.sensing:
                    t = time.perf_counter()
                    r = run_cell(scen, pol, a.seeds, std, sensing, a.neighbours,
                                 tuple(a.sets))  # fmt: skip
                    print(f"| {scen} | {pol} | {std:g} | {sensing} | {r['follower_steps']} | "
                          f"{r['collisions']} | {r['min_gap']:.3f} | {r['row_active_steps']} | "
                          f"{r['relaxed']} | {r['final_formation_error']:.3f} | "
                          f"{r['velocity_estimates']} | {r['beyond_velocity_bound']} | "
                          f"{time.perf_counter() - t:.0f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
