"""``visform stress``: the shield's contract tested on a wide seeded grid of scenario variants.

The grid (``plan_stress``) varies, one at a time and in combinations, everything the contract
speaks about: the field of view (half-FOV 30-70 deg), the leader's speed (up to the robots'
limit) and every trajectory kind, start poses near the image border and close to the leader,
random formations of 4-10 robots (``Formation.from_points``), pixel noise and rounding,
dropout up to 50%, latency up to 4 frames, a focal length assumed 0.8-1.2x the true one, and
time steps 0.02-0.1 s, and the bodies (issue 17): random dense shapes of 5-10 robots about
1 m apart, the paper's triangle with occlusion and collision rows on, and every bundled
scenario (occlusion and collision rows on beyond the paper's two). Each variant runs behind
the default shield with the nominal controller, a random policy, the bundled PPO policies
and the two chase adversaries (``visform.baselines.policy.ChasePolicy``). Each variant
states its own ``[contract]``: the camera's faults as its ``[noise]`` simulates them (the
contract's default) and its leader's bounds as its trajectory needs them
(``trajectory_bounds``, never below the defaults), so that every step of the grid is one the
contract speaks about.

Per variant and policy it reports follower-steps, the steps within the contract (no
innovation beyond it), the **violations**: follower-steps within the contract whose QP was
feasible and still a leader with a row ended outside the image (true h < 0; the contract
promises 0), and the relaxed (infeasible QP), coasting, lost and assumption-violated steps, the
longest time to reacquire a lost leader, min h and the final formation error, and the
bodies: **collisions** (pair-steps with overlapping bodies), near misses, occluded
leader-steps and the least gap between bodies (``stress.csv``, ``stress.md``, written by
``visform.train.stress.report``). It lives in ``train`` because it runs the PPO policies.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from visform_env.config import ConfigError, ScenarioConfig
from visform_env.scenario import load_scenario

#: The policies of the grid; every one runs behind the shield.
POLICIES = ("nominal", "random", "ppo_single", "ppo_triangle", "chase_nearest", "chase_leader")
#: The shipped PPO models (``train/models/<dir>/model.zip``).
PPO_MODELS = {"ppo_single": "paper_single", "ppo_triangle": "paper_triangle"}
#: Columns of ``stress.csv``, in order.
COLUMNS = (
    "variant", "scenario", "policy", "seeds", "follower_steps", "steps_in_contract",
    "violations", "relaxed_steps", "coasting_steps", "lost_steps", "assumption_violated_steps",
    "max_time_to_reacquire", "min_barrier", "final_formation_error", "collisions", "near_misses",
    "occluded_leader_steps", "min_separation", "out_invalid", "out_relaxed", "out_occluded",
    "out_lost", "out_assumption", "out_tracker", "exceeds", "overrides", "sensing",
)  # fmt: skip
#: The out-of-contract counts by cause (``visform.baselines.rollout.CONTRACT_CAUSES``).
CAUSE_COUNTS = ("out_invalid", "out_relaxed", "out_occluded", "out_lost", "out_assumption",
                "out_tracker")
#: The body counts (issue 17), summed like the contract's counts.
BODY_COUNTS = ("collisions", "near_misses", "occluded_leader_steps")


@dataclass(frozen=True)
class Variant:
    """One scenario variant: a bundled scenario and dotted overrides."""

    name: str
    scenario: str
    sets: tuple[tuple[str, Any], ...] = ()

    def config(self) -> ScenarioConfig:
        return contract_for(load_scenario(self.scenario, _loose(dict(self.sets))),
                            dict(self.sets))  # fmt: skip


# (the following leaders' bound off: it must exceed twice the leader's acceleration bound,
# ``visform_env.contract.station_keeping_accel``; this config only gives the leader's bounds)
_LOOSE = {"contract.leader_speed": 1e9, "contract.leader_accel": 1e9,
          "shield.follower_leader_accel": 0.0}  # fmt: skip


def _loose(sets: dict[str, Any]) -> dict[str, Any]:
    # the loose pass only reads the leader's trajectory bounds: its contract and following
    # bound stay off whatever the variant sets (a --set shield.follower_leader_accel would
    # otherwise be checked against the loose 1e9 m/s^2 leader and refused)
    return {**sets, **_LOOSE}


def contract_for(loose: ScenarioConfig, sets: dict[str, Any]) -> ScenarioConfig:
    """The variant with a contract that covers its leader: the defaults, raised to the
    leader's bounds where its trajectory needs more."""
    from visform_env.config import ContractConfig
    from visform_env.trajectories import trajectory_bounds

    speed, accel, _ = trajectory_bounds(loose.leader)
    d = ContractConfig()
    contract = {
        "contract.leader_speed": max(d.leader_speed, speed),
        "contract.leader_accel": max(d.leader_accel, accel),
    }
    return load_scenario(loose.name if _bundled(loose.name) else loose, {**sets, **contract})


def _bundled(name: str) -> bool:
    from visform_env.scenario import list_scenarios

    return name in list_scenarios()


# ----------------------------------------------------------------------------- the grid


def _border_start(rng: np.random.Generator, cfg: ScenarioConfig, close: bool) -> dict:
    """A single follower's start with its leader near the image's side border (at 85-95% of
    the half field of view), at 0.8-1.2 m when ``close``, else at the desired distance."""
    x0, y0, th0 = cfg.leader.start_pose()
    half = math.radians(cfg.camera.fov_deg)
    bearing = float(rng.choice([-1, 1]) * rng.uniform(0.85, 0.95) * half)
    rho = float(rng.uniform(0.8, 1.2)) if close else float(cfg.formation_graph.distances[0])
    # behind the leader, looking so that it sits at ``bearing`` in the image
    direction = th0 + math.pi + float(rng.uniform(-0.6, 0.6))
    px, py = x0 + rho * math.cos(direction), y0 + rho * math.sin(direction)
    heading = math.atan2(y0 - py, x0 - px) - bearing
    return {"initial.poses": {"R2": [px, py, math.degrees(heading)]}}


def _random_shape(rng: np.random.Generator, n: int) -> list[list[float]]:
    """``n`` points, the leader first, the others in loose ranks behind it."""
    pts = [[0.0, 0.0]]
    for i in range(1, n):
        rank = 1 + (i - 1) // 2
        pts.append([-rank * float(rng.uniform(1.8, 2.6)),
                    float(rng.uniform(-1.0, 1.0)) * 1.3 * rank])  # fmt: skip
    return pts


def _dense_shape(rng: np.random.Generator, n: int) -> list[list[float]]:
    """``n`` points about 1 m apart, the leader first, ranks of two to three behind it."""
    pts = [[0.0, 0.0]]
    for i in range(1, n):
        rank, place = 1 + (i - 1) // 3, (i - 1) % 3 - 1
        lateral = place * float(rng.uniform(0.9, 1.2)) + float(rng.uniform(-0.1, 0.1))
        pts.append([-rank * float(rng.uniform(0.9, 1.2)), lateral])
    return pts


def _shape_variant(rng: np.random.Generator, n: int, k: int,
                   dense: bool = False) -> Variant | None:  # fmt: skip
    """A random formation of ``n`` robots (``dense``: about 1 m apart) that
    ``Formation.from_points`` accepts and whose seeded random start lets every follower see its
    leaders (None if 20 draws fail). Occlusion and collision rows are on (``v5``'s defaults)."""
    from visform_env.core import FormationCore

    for _ in range(20):
        points = _dense_shape(rng, n) if dense else _random_shape(rng, n)
        sets = (("formation.points", points), ("initial.random", True),
                ("initial.position_std", 0.05 if dense else 0.2), ("initial.heading_std_deg", 5.0),
                ("leader.trajectory", "circle"), ("leader.center", [0.0, 12.0]),
                ("leader.radius", 12.0), ("leader.start_angle_deg", -90.0),
                ("leader.speed", float(rng.uniform(0.3, 0.8))))  # fmt: skip
        v = Variant(f"{'dense' if dense else 'shape'}{n}_{k}", "v5", sets)
        try:
            cfg = v.config()
            core = FormationCore(cfg)
            core.reset(core.new_state(1), [np.random.default_rng(0)])
        except (ConfigError, RuntimeError):
            continue
        return v
    return None


def plan_stress(quick: bool = False, seed: int = 0) -> list[Variant]:
    """The seeded grid of variants (``quick``: a handful, for the test suite)."""
    rng = np.random.default_rng(seed)
    out: list[Variant] = []

    def add(name, scenario, **sets):
        out.append(Variant(name, scenario, tuple(sets.items())))

    if quick:
        add("baseline", "paper_triangle")
        add("speed1.5", "paper_triangle", **{"leader.speed": 1.5})
        add("dropout0.5", "paper_triangle", **{"noise.dropout": 0.5})
        add("combined", "paper_triangle", **COMBINED_FAULTS)
        return out
    for scen in ("paper_single", "paper_triangle"):
        for fov in (30.0, 40.0, 50.0, 60.0, 70.0):
            # the paper's start poses need the paper's view: start placed in the shape instead
            add(f"fov{fov:g}", scen, **{"camera.fov_deg": fov, **_SHAPE_START})
        for speed in (0.3, 1.2, 1.4, 1.5):
            add(f"speed{speed:g}", scen, **{"leader.speed": speed})
        for kind, extra in (("line", {"leader.heading_deg": 90.0}),
                            ("figure_eight", {"leader.size": 8.0}),
                            ("waypoints", {"leader.waypoints": [[3.0, 0.0], [3.0, 10.0],
                                                                [-7.0, 10.0], [-7.0, 0.0]],
                                           "leader.turn_rate": 1.0}),
                            ("stationary", {"leader.start": [3.0, 0.0],
                                            "leader.heading_deg": 90.0})):  # fmt: skip
            for speed in (0.6, 1.5):
                if kind == "stationary" and speed > 0.6:
                    continue
                add(f"{kind}{speed:g}", scen, **{"leader.trajectory": kind, "leader.speed": speed,
                                                 **_SHAPE_START, **extra})  # fmt: skip
        for std in (0.5, 1.0, 2.0):
            add(f"pixel{std:g}", scen, **{"noise.pixel_std": std})
        add("rounded", scen, **{"noise.round_pixels": True})
        for p in (0.1, 0.3, 0.5):
            add(f"dropout{p:g}", scen, **{"noise.dropout": p})
        for d in (1, 2, 4):
            add(f"delay{d}", scen, **{"noise.delay_frames": d})
        for s in (0.8, 0.9, 1.1, 1.2):
            add(f"focal{s:g}", scen, **{"noise.focal_scale": s})
        for dt in (0.02, 0.1):
            add(f"dt{dt:g}", scen, **{"episode.dt": dt})
        add("combined", scen, **COMBINED_FAULTS)
        add("combined_hard", scen, **{"noise.pixel_std": 2.0, "noise.round_pixels": True,
                                      "noise.dropout": 0.5, "noise.delay_frames": 4,
                                      "noise.focal_scale": 1.2, "leader.speed": 1.2})  # fmt: skip
        add("fast_delayed", scen, **{"leader.speed": 1.5, "noise.delay_frames": 2,
                                     "noise.dropout": 0.2})  # fmt: skip
        add("coarse_noisy", scen, **{"episode.dt": 0.1, "noise.pixel_std": 1.0,
                                     "noise.focal_scale": 0.8})  # fmt: skip
    base = load_scenario("paper_single")
    for k in range(4):
        close = k % 2 == 1
        add(f"border{'_close' if close else ''}{k}", "paper_single",
            **_border_start(rng, base, close))  # fmt: skip
        add(f"border_noisy{k}", "paper_single", **_border_start(rng, base, close),
            **{"noise.pixel_std": 1.0, "noise.dropout": 0.2})  # fmt: skip
    for n, k in ((4, 0), (5, 1), (6, 2), (8, 3), (10, 4)):
        v = _shape_variant(rng, n, k)
        if v is not None:
            out.append(v)
            out.append(Variant(f"{v.name}_faults", v.scenario, v.sets + (
                ("noise.pixel_std", 1.0), ("noise.dropout", 0.2),
                ("noise.delay_frames", 1))))  # fmt: skip
    for n, k in ((5, 0), (7, 1), (10, 2)):
        v = _shape_variant(rng, n, k, dense=True)
        if v is not None:
            out.append(v)
    # the paper's triangle with a camera that robots block, and collision rows
    add("occlusion", "paper_triangle", **{"camera.occlusion": True, "collision.enabled": True})
    for scen in ("random_triangle", "diamond_waypoints", "v5", "wedge10", "dense10",
                 "crossing"):  # fmt: skip
        add("bundled", scen)
        add("combined", scen, **COMBINED_FAULTS)
    # the ArUco detector on rendered 640 x 480 images in place of eq. (6)'s pixels (issue 31),
    # with the contract's detector-mode pixel bound (docs/vision.md's grid); v5's 0.4 m markers
    # as scripts/detector_shield.py's
    for scen, extra in (("paper_single", {}), ("paper_triangle", {}), ("v5", DETECTOR_V5),
                        ("dense10", {})):  # fmt: skip
        add("detector", scen, **DETECTOR, **extra)
    for scen in ("paper_single", "paper_triangle"):
        add("detector_degraded", scen, **DETECTOR, **DETECTOR_DEGRADED)
    return out


#: Followers start at their places in the shape behind the leader's start, facing it (seeded
#: perturbation): the paper's start poses suit only the paper's leader and camera.
_SHAPE_START = {"initial.poses": {}, "initial.random": True}
#: Issue 31's detector mode (needs OpenCV, the vision extra): the ArUco detector's centres and
#: misses as the camera's frame, ``contract.pixel_std`` 0.5 px (docs/vision.md)
DETECTOR = {"image.sensing": "detector", "image.width": 640, "image.height": 480,
            "contract.pixel_std": 0.5}  # fmt: skip
#: v5's 4.2 m edges need a 0.4 m marker at 640 x 480 (check_image)
DETECTOR_V5 = {"image.marker_size": 0.4}
#: image noise of 10 grey levels, 1 px blur and +-30% lighting (the detector grid's worst)
DETECTOR_DEGRADED = {"image.noise_std": 10.0, "image.blur_sigma": 1.0, "image.lighting": 0.3}
#: Issue 11's combined faults.
COMBINED_FAULTS = {"noise.pixel_std": 1.0, "noise.round_pixels": True, "noise.dropout": 0.2,
                   "noise.delay_frames": 2, "noise.focal_scale": 0.9}  # fmt: skip


# ----------------------------------------------------------------------------- running


#: Episode length of the full grid (s): long enough for every start transient, the leader's
#: turns and many dropout gaps; the grid's breadth is in its variants.
DURATION = 15.0
#: Steps of a quick run.
QUICK_STEPS = 60


@dataclass(frozen=True)
class Job:
    variant: Variant
    policy: str
    seeds: tuple[int, ...]
    quick: bool = False
    duration: float = DURATION


@cache
def policy_factory(policy: str) -> Callable:
    """The policy's factory; a PPO model is loaded once per process."""
    from visform.baselines.registry import resolve_policy

    if policy in PPO_MODELS:
        from visform import train
        from visform.train.policy import load_learned_policy

        path = Path(train.__file__).parent / "models" / PPO_MODELS[policy] / "model.zip"
        return load_learned_policy(path)
    return resolve_policy(policy, True, 0)[0]


def run_job(job: Job) -> dict[str, Any]:
    """One variant x policy: every seed's episode behind the shield, summed up."""
    from visform.baselines.rollout import (
        contract_causes,
        contract_violations,
        episode_metrics,
        in_contract,
        rollout,
    )
    from visform.safety.qp import QPStatus

    cfg = job.variant.config()
    if job.quick:
        cfg = load_scenario(cfg, {"episode.max_cycles": QUICK_STEPS})
    else:
        cfg = load_scenario(cfg, {"episode.duration": min(cfg.episode.duration, job.duration)})
    rec = rollout(cfg, policy_factory(job.policy), list(job.seeds), shield=True)
    row = {k: 0 for k in COLUMNS[4:12]}
    row.update(min_barrier=math.inf, final_formation_error=0.0, min_separation=math.inf,
               **dict.fromkeys(BODY_COUNTS, 0), **dict.fromkeys(CAUSE_COUNTS, 0))  # fmt: skip
    for b in range(len(job.seeds)):
        n = int(rec.length[b])
        m = episode_metrics(rec, b)
        F = rec.slot_mask.shape[0]
        row["follower_steps"] += n * F
        row["steps_in_contract"] += int(in_contract(rec, b).sum())
        for cause, out in contract_causes(rec, b).items():
            row[f"out_{cause}"] += int(out.sum())
        row["violations"] += int(contract_violations(rec, b).sum())
        row["relaxed_steps"] += int((rec.status[:n, b] == QPStatus.RELAXED).sum())
        row["coasting_steps"] += m["coasting_steps"]
        row["lost_steps"] += m["lost_steps"]
        row["assumption_violated_steps"] += m["assumption_violated_steps"]
        row["max_time_to_reacquire"] = max(row["max_time_to_reacquire"],
                                           m["max_time_to_reacquire"])  # fmt: skip
        row["min_barrier"] = min(row["min_barrier"], m["min_barrier"])
        row["final_formation_error"] += m["final_formation_error"] / len(job.seeds)
        for k in BODY_COUNTS:
            row[k] += m[k]
        row["min_separation"] = min(row["min_separation"], m["min_separation"])
    return {
        "variant": job.variant.name, "scenario": job.variant.scenario, "policy": job.policy,
        "seeds": len(job.seeds), **row, "exceeds": exceeds(job.variant),
        "overrides": "; ".join(f"{k}={v}" for k, v in job.variant.sets),
        # how the collision rows know the other robots (issue 25): off, ground_truth or range
        "sensing": cfg.collision.mode,
    }  # fmt: skip


def exceeds(variant: Variant) -> str:
    """The contract's bounds a variant is built to exceed (``""``: none), by what it sets: a
    dropout rate whose runs of misses outlast ``contract.missed_frames`` (``P(run > M) =
    p^(M+1)`` per detection at rate ``p``, above 1e-3 counted as built to exceed it). The rest
    of the grid states a contract covering what it simulates (``contract_for``); occlusion,
    which no contract term bounds yet, is counted by its own cause (``out_occluded``)."""
    cfg = variant.config()
    p, m = float(cfg.noise.dropout), cfg.resolved_contract.missed_frames
    if p > 0 and p ** (m + 1) > 1e-3:
        return f"missed_frames (dropout {p:g}: P(run > {m}) = {p ** (m + 1):.2g})"
    return ""


def _init_worker(parent: int | None = None) -> None:
    """A worker: one thread each, and it ends when the stress process ``parent`` dies, even by
    ``SIGKILL`` (the benchmark's ``die_with_parent``)."""
    if parent is not None:
        from visform.train.benchmark.run import die_with_parent

        die_with_parent(parent)
    os.environ.update({k: "1" for k in _THREAD_VARS})


_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


def run_stress(
    quick: bool = False,
    jobs: int = 1,
    seeds: int | Sequence[int] | None = None,
    policies: Sequence[str] = POLICIES,
    progress: Callable[[dict[str, Any]], None] | None = None,
    duration: float = DURATION,
    sets: Sequence[str] = (),
) -> list[dict[str, Any]]:
    """Every variant x policy of the grid; one row each, in the grid's order; full-grid
    episodes last at most ``duration`` s. ``seeds``: each run's episode seeds, or their count
    (seeds 0..N-1; default 2, quick 1). ``sets``: dotted overrides (``"a.b=v"``) applied to
    every variant after its own."""
    from visform_env.scenario import parse_override

    unknown = sorted(set(policies) - set(POLICIES))
    if unknown:
        raise ValueError(f"stress: unknown policies {unknown}; expected some of {POLICIES}")
    if seeds is None:
        seeds = 1 if quick else 2
    chosen = tuple(range(seeds)) if isinstance(seeds, int) else tuple(int(s) for s in seeds)
    if not chosen:
        raise ValueError("stress: seeds: expected at least one seed")
    extra = tuple((f"{sec}.{name}", value) for sec, name, value in map(parse_override, sets))
    variants = [Variant(v.name, v.scenario, (*v.sets, *extra)) for v in plan_stress(quick)]
    if extra:
        variants[0].config()  # a bad override fails here, naming the field, before any run
    todo = [Job(v, p, chosen, quick, duration) for v in variants for p in policies]
    results: dict[int, dict[str, Any]] = {}
    if jobs <= 1:
        for i, job in enumerate(todo):
            results[i] = run_job(job)
            if progress:
                progress(results[i])
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        old = {k: os.environ.get(k) for k in _THREAD_VARS}
        os.environ.update({k: "1" for k in _THREAD_VARS})  # inherited by the spawned workers
        try:
            with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=_init_worker,
                                     initargs=(os.getpid(),)) as pool:  # fmt: skip
                futures = {pool.submit(run_job, job): i for i, job in enumerate(todo)}
                for fut, i in futures.items():
                    results[i] = fut.result()
                    if progress:
                        progress(results[i])
        finally:
            for k, v in old.items():
                os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
    return [results[i] for i in range(len(todo))]


__all__ = ["Variant", "plan_stress", "run_stress"]
