"""Run policies on a scenario and measure them: the engine of ``visform run``/``evaluate``.

``rollout`` steps B seeded copies of a scenario at once (``BatchedFormationEnv``, the same
physics as the PettingZoo env) for one episode each, optionally behind the safety filter, and
records everything as arrays. ``episode_metrics`` turns one recorded copy into the numbers of
``metrics.json``; ``write_timeseries`` writes its ``timeseries.csv``.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from visform.baselines.policy import Policy
from visform.safety.filter import shield_active
from visform.safety.qp import QPStatus
from visform.safety.shield import with_shield
from visform_env.batched import BatchedFormationEnv
from visform_env.bodies import separation_metrics
from visform_env.config import ScenarioConfig, check_recorded
from visform_env.io import atomic_write

#: Formation is "reached" once the largest |e| stays below this (m).
FORMATION_THRESHOLD = 0.2
#: The window of ``late_formation_error``: an episode's last this many seconds (s).
LATE_WINDOW = 5.0
#: The metrics ``visform run`` prints (``metrics.json`` holds these and more).
HEADLINE_METRICS = (
    "min_barrier",
    "violation_fraction",
    "final_formation_error",
    "rms_formation_error",
    "shield_interventions",
    "infeasible_steps",
    "episode_cost",
    "steps",
)


@dataclass
class Recording:
    """One episode per copy; time-major arrays, ``T`` steps, ``B`` copies."""

    config: ScenarioConfig
    seeds: list[int]
    shielded: bool
    t: np.ndarray  # (T+1,)
    poses: np.ndarray  # (T+1, B, R, 3)
    pixel: np.ndarray  # (T+1, B, F, 2, 2) what the cameras delivered
    seen: np.ndarray  # (T+1, B, F, 2)
    barrier: np.ndarray  # (T+1, B, F, 2) true h
    formation_error: np.ndarray  # (T+1, B, F, 2)
    visible: np.ndarray  # (T+1, B, F, 2)
    u_nominal: np.ndarray  # (T, B, F, 2) the policy's input (physical)
    u_safe: np.ndarray  # (T, B, F, 2) the applied input (physical)
    delta: np.ndarray  # (T, B, F) ||u_safe - u_nominal||
    status: np.ndarray  # (T, B, F) QPStatus (OPTIMAL when unshielded)
    slack: np.ndarray  # (T, B, F, 2)
    reward: np.ndarray  # (T, B, F)
    length: np.ndarray  # (B,) steps actually taken (an episode may terminate early)
    wall_time: float  # s, the whole rollout
    slot_mask: np.ndarray  # (F, 2)
    # the shield's view of each leader (all False when unshielded; zeros when not given)
    rows: np.ndarray | None = None  # (T, B, F, 2) the shield imposed a CBF row for it
    lost: np.ndarray | None = None  # (T, B, F, 2) a leader that gave no row (QPStatus.LOST)
    assumption_violated: np.ndarray | None = None  # (T, B, F) an innovation beyond [contract]
    occluded: np.ndarray | None = None  # (T+1, B, F, 2) another robot's body hid the leader

    def __post_init__(self) -> None:
        for name, shape in (("rows", self.slack.shape), ("lost", self.slack.shape),
                            ("assumption_violated", self.delta.shape),
                            ("occluded", self.seen.shape)):  # fmt: skip
            if getattr(self, name) is None:
                setattr(self, name, np.zeros(shape, bool))

    @property
    def num_envs(self) -> int:
        return len(self.seeds)

    @classmethod
    def allocate(cls, config: ScenarioConfig, seeds: Sequence[int], shielded: bool,
                 steps: int) -> Recording:  # fmt: skip
        """Zeroed arrays for ``steps`` steps of ``len(seeds)`` copies."""
        from visform_env.core import FormationCore

        core = FormationCore(config)
        T, B, F, R = steps, len(seeds), core.n_followers, core.n_robots
        check_recorded(T, R, B, "rollout: ")
        return cls(
            config=config,
            seeds=list(seeds),
            shielded=shielded,
            t=np.zeros(T + 1),
            poses=np.zeros((T + 1, B, R, 3)),
            pixel=np.zeros((T + 1, B, F, 2, 2)),
            seen=np.zeros((T + 1, B, F, 2), bool),
            barrier=np.zeros((T + 1, B, F, 2)),
            formation_error=np.zeros((T + 1, B, F, 2)),
            visible=np.zeros((T + 1, B, F, 2), bool),
            u_nominal=np.zeros((T, B, F, 2)),
            u_safe=np.zeros((T, B, F, 2)),
            delta=np.zeros((T, B, F)),
            status=np.zeros((T, B, F), np.int8),
            slack=np.zeros((T, B, F, 2)),
            reward=np.zeros((T, B, F)),
            length=np.full(B, T),
            wall_time=0.0,
            slot_mask=core.slot_mask.copy(),
        )


def rollout(
    config: ScenarioConfig,
    make_policy: Callable[[BatchedFormationEnv], Policy],
    seeds: Sequence[int],
    shield: bool | dict[str, Any] = False,
    progress: Callable[[int], None] | None = None,
) -> Recording:
    """One episode for each seed, all copies stepped together."""
    seeds = [int(s) for s in seeds]
    env = with_shield(BatchedFormationEnv(config, len(seeds), autoreset=False), shield)
    policy = make_policy(env)
    core = env.core
    T, B = core.max_steps, len(seeds)
    rec = Recording.allocate(env.config, seeds, env.shielded, T)
    start = time.perf_counter()
    obs, _ = env.reset(seed=seeds)
    policy.reset(seed=seeds[0])
    _record_state(rec, env, 0)
    alive = np.ones(B, bool)
    for k in range(T):
        action = policy.act_batch(obs)
        obs, reward, term, trunc, info = env.step(action)
        u_nom = core.action_to_input(action)
        if "shield" in info:
            res = info["shield"]
            u_nom = res.u_nominal  # the same input, converted as the shield measured delta
            rec.u_safe[k], rec.delta[k], rec.status[k] = res.u_safe, res.delta, res.status
            rec.slack[k], rec.rows[k], rec.lost[k] = res.slack, res.rows, res.lost
            rec.assumption_violated[k] = res.assumption_violated
        else:
            rec.u_safe[k] = u_nom
        rec.u_nominal[k] = u_nom
        rec.reward[k] = reward
        _record_state(rec, env, k + 1)
        ended = alive & (term | trunc)
        rec.length[ended] = k + 1
        alive &= ~ended
        if progress is not None:
            progress(k + 1)
        if not alive.any():
            break
    rec.wall_time = time.perf_counter() - start
    return rec


def _record_state(rec: Recording, env: BatchedFormationEnv, k: int) -> None:
    s = env.state
    rec.t[k] = s.t.max()  # the running copies' clock (an ended copy's stopped at its end)
    rec.poses[k] = s.poses
    rec.pixel[k], rec.seen[k] = env.core.measurement(s)
    rec.barrier[k] = s.barrier
    rec.formation_error[k] = s.formation_error
    rec.visible[k] = s.visible
    rec.occluded[k] = s.occluded


def time_to_formation(err_max: np.ndarray, t: np.ndarray, threshold: float) -> float:
    """First time after which ``err_max`` stays below ``threshold`` (nan if never)."""
    above = np.flatnonzero(err_max >= threshold)
    if above.size == 0:
        return float(t[0])
    last = above[-1]
    return float(t[last + 1]) if last + 1 < len(t) else math.nan


def late_error(err_max: np.ndarray, t: np.ndarray, window: float = LATE_WINDOW) -> float:
    """Mean of ``err_max`` over the states after the reset whose time is within ``window``
    seconds of the last one (the whole episode if it is shorter): the windowed late-episode
    error, a steady-state figure where the final error is one instant."""
    if len(t) < 2:
        return float(err_max[-1])
    late = t[1:] >= t[-1] - window - 1e-9
    return float(err_max[1:][late].mean())


def episode_metrics(rec: Recording, b: int = 0) -> dict[str, float]:
    """The numbers of ``metrics.json`` for copy ``b``."""
    n = int(rec.length[b])
    mask = rec.slot_mask
    h = rec.barrier[: n + 1, b][:, mask]  # (n+1, E)
    e = rec.formation_error[: n + 1, b][:, mask]
    err_max = np.abs(e).max(axis=1)
    status = rec.status[:n, b]
    delta = rec.delta[:n, b]
    active = shield_active(delta, status)
    F = mask.shape[0]
    # the safe-RL cost of each state after a step: a follower's leaders out of its image
    cost = np.count_nonzero(mask & ~rec.visible[1 : n + 1, b], axis=-1)  # (n, F)
    return {
        "steps": n,
        "min_barrier": float(h.min()),
        "violation_fraction": float(np.mean(np.any(h[1:] < 0, axis=1))) if n else 0.0,
        "final_formation_error": float(err_max[-1]),
        "late_formation_error": late_error(err_max, rec.t[: n + 1]),
        "rms_formation_error": float(np.sqrt(np.mean(e[1:] ** 2))) if n else 0.0,
        "time_to_formation": time_to_formation(err_max, rec.t[: n + 1], FORMATION_THRESHOLD),
        "return": float(rec.reward[:n, b].sum(axis=0).mean()),
        "episode_cost": float(cost.sum(axis=0).mean()),
        "shield_interventions": int(active.sum()) if rec.shielded else 0,
        "intervention_rate": float(active.mean()) if rec.shielded and n else 0.0,
        "mean_correction": float(delta.mean()) if rec.shielded and n else 0.0,
        "infeasible_steps": int(np.isin(status, (QPStatus.RELAXED, QPStatus.INVALID)).sum()),
        "coasting_steps": int((status == QPStatus.COASTING).sum()),
        "lost_steps": int((status == QPStatus.LOST).sum()),
        "assumption_violated_steps": int(rec.assumption_violated[:n, b].sum()),
        "contract_violations": int(contract_violations(rec, b).sum()),
        "steps_in_contract": int(in_contract(rec, b).sum()),
        "in_contract_share": in_contract_share(rec, b),
        **{f"out_of_contract_{k}": int(v.sum()) for k, v in contract_causes(rec, b).items()},
        "max_time_to_reacquire": max_time_to_reacquire(rec, b),
        "wall_time_per_step": rec.wall_time / max(1, int(rec.length.max())) / rec.num_envs,
        "followers": F,
        **body_metrics(rec, b),
    }


def body_metrics(rec: Recording, b: int = 0) -> dict[str, float]:
    """Copy ``b``'s bodies over its episode (``visform_env.bodies``): ``collisions`` (pair-steps
    with overlapping bodies), ``near_misses`` (pair-steps within ``collision.margin`` of
    touching), ``min_separation`` (the least gap, m) and ``occluded_leader_steps`` (leader-steps
    another robot's body hid). Steps after the reset state only, as the other counts."""
    n = int(rec.length[b])
    cfg = rec.config
    radius, _ = cfg.bodies.arrays(tuple(cfg.formation_graph.names))
    out = separation_metrics(rec.poses[1 : n + 1, b], radius, cfg.collision.margin)
    out["occluded_leader_steps"] = int(np.count_nonzero(rec.occluded[1 : n + 1, b]))
    return out


#: Why a follower-step is outside the contract, each step attributed to the first that applies
#: (``contract_causes``): its input was unusable (INVALID), its QP relaxed, a leader it should
#: track gave no row while another robot's body hid it (occlusion: set aside from the coverage
#: shares until the line-of-sight barrier lands), a leader gave no row otherwise (missed for
#: more than ``contract.missed_frames`` frames, or never seen yet: LOST), or an assumption broke
#: (an innovation beyond the contract, a following leader beyond its bound), or the tracker is
#: not the one the tightening is derived for (``estimator.method`` other than the two-frame
#: ``difference``, with the camera observed: docs/contract.md).
CONTRACT_CAUSES = ("invalid", "relaxed", "occluded", "lost", "assumption", "tracker")
#: Statuses of a step within the contract: the QP was feasible and every leader the follower
#: should track gave a row (LOST is feasible but promises nothing about the lost leader).
CONTRACT_STATUSES = (QPStatus.OPTIMAL, QPStatus.COASTING)


def in_contract(rec: Recording, b: int = 0) -> np.ndarray:
    """Follower-steps ``(n, F)`` of copy ``b`` within the shield's contract: its QP was
    feasible, every leader it should track gave a row (status OPTIMAL or COASTING: a LOST step
    is out, the contract's missed-frames bound broke) and no assumption was seen to break."""
    n = int(rec.length[b])
    return steps_in_contract(rec.status[:n, b], rec.assumption_violated[:n, b], rec.config)


def steps_in_contract(
    status: np.ndarray, assumption_violated: np.ndarray, cfg: ScenarioConfig
) -> np.ndarray:
    """``in_contract`` on the filter's own arrays (any shape; a ``FilterResult``'s ``status``
    and ``assumption_violated``), for a scenario ``cfg``: what a training env counts with."""
    ok = np.isin(status, CONTRACT_STATUSES) & ~np.asarray(assumption_violated, dtype=bool)
    return ok & _derived_tracker(cfg)


def in_contract_share(rec: Recording, b: int = 0) -> float:
    """The share of copy ``b``'s follower-steps within the contract (``in_contract``), the
    steps lost to occlusion set aside (``contract_causes``: until the line-of-sight barrier
    lands); nan without the shield (the contract is the shield's) or without a step."""
    if not rec.shielded:
        return math.nan
    n = int(rec.length[b])
    rest = n * rec.slot_mask.shape[0] - int(contract_causes(rec, b)["occluded"].sum())
    return int(in_contract(rec, b).sum()) / rest if rest else math.nan


def _derived_tracker(cfg: ScenarioConfig) -> bool:
    """Whether the contract's tightening is derived for the scenario's tracker."""
    return cfg.estimator.method == "difference" or cfg.shield.observe != "camera"


def contract_causes(rec: Recording, b: int = 0) -> dict[str, np.ndarray]:
    """Copy ``b``'s follower-steps ``(n, F)`` outside the contract, by cause
    (``CONTRACT_CAUSES``, disjoint; together the complement of ``in_contract``). A lost step
    counts as occluded when a lost leader was hidden by a body on any frame its track could
    still have coasted over (the step's frame and the ``missed_frames + delay_frames + 1``
    before it)."""
    n = int(rec.length[b])
    st, av = rec.status[:n, b], rec.assumption_violated[:n, b]
    c = rec.config.resolved_contract
    win = c.missed_frames + c.delay_frames + 1
    occ = rec.occluded[: n + 1, b]  # (n+1, F, 2), frame k = the state step k starts from
    # any occlusion over frames k - win .. k, per slot: a running window over the cumulative sum
    csum = np.concatenate([np.zeros((1,) + occ.shape[1:], np.int64), np.cumsum(occ, axis=0)])
    k = np.arange(n)
    hidden = (csum[k + 1] - csum[np.maximum(k - win, 0)]) > 0  # (n, F, 2)
    invalid = st == QPStatus.INVALID
    relaxed = st == QPStatus.RELAXED
    lost = st == QPStatus.LOST
    occluded = lost & np.any(rec.lost[:n, b] & hidden, axis=-1)
    lost = lost & ~occluded
    assumption = np.isin(st, CONTRACT_STATUSES) & av
    tracker = np.isin(st, CONTRACT_STATUSES) & ~av & (not _derived_tracker(rec.config))
    return dict(zip(CONTRACT_CAUSES, (invalid, relaxed, occluded, lost, assumption, tracker),
                    strict=True))  # fmt: skip


def outside_safe_set(rec: Recording, b: int = 0) -> np.ndarray:
    """Follower-steps ``(n, F)`` of copy ``b`` that ended with a leader it should keep in view
    outside the image (true h < 0), whether or not the shield still had a row for it."""
    n = int(rec.length[b])
    return np.any(rec.slot_mask & (rec.barrier[1 : n + 1, b] < 0.0), axis=-1)


def contract_violations(rec: Recording, b: int = 0) -> np.ndarray:
    """Follower-steps ``(n, F)`` of copy ``b`` on which the shield's promise broke: within the
    contract (``in_contract``) and still a leader ended the step outside the image
    (``outside_safe_set``). Zero is what the contract promises."""
    return in_contract(rec, b) & outside_safe_set(rec, b)


def max_time_to_reacquire(rec: Recording, b: int = 0) -> float:
    """The longest stretch (s) any leader of copy ``b`` stayed lost before the shield had a
    row for it again (0 if none was lost; a stretch still open at the end counts to the end)."""
    n = int(rec.length[b])
    lost = rec.lost[:n, b].reshape(n, -1)
    longest = 0
    for col in lost.T:
        run = 0
        for x in col:
            run = run + 1 if x else 0
            longest = max(longest, run)
    return longest * rec.config.drive().dt


def _edge_labels(config: ScenarioConfig) -> list[tuple[int, int, str]]:
    """``(follower slot index, leader slot, "R3_R1")`` for every edge."""
    from visform_env.core import FormationCore

    core = FormationCore(config)
    out = []
    for fi, agent in enumerate(core.agents):
        for s in range(2):
            if core.slot_mask[fi, s]:
                out.append((fi, s, f"{agent}_{core.names[core.slot_leaders[fi, s]]}"))
    return out


def write_timeseries(rec: Recording, path: str | Path, b: int = 0) -> Path:
    """``timeseries.csv`` for copy ``b``: time; poses; pixels; barrier and formation error per
    edge; nominal and safe inputs per follower. Written atomically."""
    from visform_env.core import FormationCore

    core = FormationCore(rec.config)
    edges = _edge_labels(rec.config)
    header = ["t"]
    header += [f"{n}_{c}" for n in core.names for c in ("x", "y", "theta")]
    header += [f"pixel_{lab}_{c}" for _, _, lab in edges for c in ("m", "n", "seen")]
    header += [f"barrier_{lab}" for _, _, lab in edges]
    header += [f"formation_error_{lab}" for _, _, lab in edges]
    header += [
        f"{kind}_{a}_{c}"
        for kind in ("nominal", "safe")
        for a in core.agents
        for c in ("v", "omega")
    ]
    n = int(rec.length[b])
    rows = []
    for k in range(n + 1):
        row = [rec.t[k]]
        row += rec.poses[k, b].ravel().tolist()
        for fi, s, _ in edges:
            row += [*rec.pixel[k, b, fi, s].tolist(), int(rec.seen[k, b, fi, s])]
        row += [rec.barrier[k, b, fi, s] for fi, s, _ in edges]
        row += [rec.formation_error[k, b, fi, s] for fi, s, _ in edges]
        kk = min(k, n - 1)  # the last state has no action; repeat the last one
        row += rec.u_nominal[kk, b].ravel().tolist() + rec.u_safe[kk, b].ravel().tolist()
        rows.append(row)
    return atomic_write(path, lambda fh: _write_csv(fh, header, rows))


def _write_csv(fh, header, rows) -> None:
    w = csv.writer(fh)
    w.writerow(header)
    for row in rows:
        w.writerow([f"{v:.6g}" if isinstance(v, float) else v for v in row])
