"""Where the line-of-sight barrier binds, for one scenario and policy behind the batched shield
with the barrier on (issue 25: why it costs the paper's method its formation error).

    python scripts/line_of_sight_diagnose.py crossing [--policy cbf] [--seeds 0 1 2]
        [--set section.field=value ...]

Per run: the final formation error (the largest follower's, mean over seeds) and its RMS over
follower-steps (m), relaxed QP follower-steps, leader-steps lost to
occlusion, follower-steps with an active line-of-sight row and those on which the applied speed
differs from the policy's by more than 1 mm/s (``cut``), per follower; the least ``h`` (m, L1
of ``visform.safety.barriers.line_of_sight``) of the triples a cut follower is the camera of
(10th, 50th, 90th percentile: near 0, a sight line held at the margin; above ``activation``,
the follower was cut as an occluder or target); and the triples (camera, leader, occluder)
most often within 0.05 m of the margin, with how many of those steps had the camera's or the
occluder's QP relaxed.
"""

from __future__ import annotations

import argparse
import collections

import numpy as np

from visform.baselines.registry import resolve_policy
from visform.safety.qp import QPStatus
from visform.safety.shield import with_shield
from visform_env.batched import BatchedFormationEnv
from visform_env.scenario import load_scenario

#: A speed change (m/s) below this is not a cut (the QP's rounding).
CUT = 1e-3
#: Triples within this (m) of the margin are listed.
NEAR = 0.05


def diagnose(name: str, policy: str, seeds: list[int], sets: list[str]) -> dict:
    cfg = load_scenario(name, ["barriers.line_of_sight.enabled=true", *sets])
    env = with_shield(BatchedFormationEnv(cfg, len(seeds), autoreset=False), True)
    pol = resolve_policy(policy, shield=True)[0](env)
    barrier = env.extra_rows["line_of_sight"]
    names = cfg.formation_graph.names
    followers = list(barrier.followers)
    seen: dict[str, np.ndarray] = {}
    rows = barrier.rows

    def recorded(e):  # the rows the shield asks for, inside its filter call
        out = rows(e)
        seen["active"] = out[2].any(-1)
        return out

    barrier.rows = recorded
    obs, _ = env.reset(seed=seeds)
    pol.reset(seed=seeds[0])
    B, F = len(seeds), len(followers)
    cut_per = np.zeros(F, np.int64)
    sq_err = 0.0
    out = dict(relaxed=0, occluded=0, row_steps=0, cut=0, steps=0)
    h_cut: list[float] = []
    near, near_relaxed = collections.Counter(), collections.Counter()
    alive = np.ones(B, bool)
    for _ in range(env.core.max_steps):
        h, valid = barrier.values(env.unwrapped.sim_state.poses)
        obs, _, term, trunc, info = env.step(pol.act_batch(obs))
        res, state = info["shield"], env.unwrapped.state
        relaxed = res.status == QPStatus.RELAXED
        cut = (np.abs(res.u_safe[..., 0] - res.u_nominal[..., 0]) > CUT) & seen["active"]
        cut &= alive[:, None]
        err = np.abs(state.formation_error).max(-1)
        sq_err += float((err[alive] ** 2).sum())
        out["steps"] += int(alive.sum())
        out["relaxed"] += int(relaxed[alive].sum())
        out["occluded"] += int(state.occluded[alive].sum())
        out["row_steps"] += int(seen["active"][alive].sum())
        out["cut"] += int(cut.sum())
        cut_per += cut.sum(0)
        least = np.where(valid[None], h, np.inf).min(axis=(2, 3))  # (B, F): as the camera
        h_cut += list(least[cut])
        for b, f, s, k in np.argwhere(valid[None] & (h < NEAR) & alive[:, None, None, None]):
            key = (names[followers[f]], names[barrier.slot_leaders[f, s]], names[k])
            near[key] += 1
            occluder_relaxed = k in followers and relaxed[b, followers.index(k)]
            near_relaxed[key] += int(relaxed[b, f] or occluder_relaxed)
        alive &= ~(term | trunc)
        if not alive.any():
            break
    final = np.abs(env.unwrapped.state.formation_error).max(axis=(1, 2))
    out["final_err"] = float(final.mean())
    out["final_err_per_seed"] = final.round(3).tolist()
    out["rms_err"] = float(np.sqrt(sq_err / max(out["steps"] * F, 1)))  # over follower-steps
    out["cut_per_follower"] = {names[f]: int(c) for f, c in zip(followers, cut_per, strict=True)}
    out["h_at_cut_p10_50_90"] = (np.percentile(h_cut, [10, 50, 90]).round(3).tolist()
                                 if h_cut else None)  # fmt: skip
    out["near_triples"] = [(key, n, near_relaxed[key]) for key, n in near.most_common(5)]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("--policy", default="cbf")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--set", dest="sets", action="append", default=[])
    a = ap.parse_args()
    out = diagnose(a.scenario, a.policy, a.seeds, a.sets)
    for key, value in out.items():
        print(f"{key}: {value}")


if __name__ == "__main__":
    main()
