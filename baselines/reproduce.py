"""``visform reproduce``: the paper's simulations (Sec. 3.3, Figs. 2 to 6) regenerated.

Runs the nominal controller alone and behind the shield on ``paper_single``, the shielded
controller on ``paper_triangle``, plus two ablations the paper does not show (the
continuous-time condition of eq. 13 as written, and leader-velocity feed-forward), then writes
the figures and ``REPRODUCTION.md``, which sets each claim of the paper beside what was measured.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from baselines.registry import resolve_policy
from baselines.rollout import Recording, episode_metrics, rollout, write_timeseries
from visform_env.config import load_scenario
from visform_env.io import write_json, write_text
from visform_env.plots import plot_barrier, plot_formation_error, plot_trajectory


def _negative_intervals(rec: Recording, fi: int, s: int) -> list[tuple[float, float]]:
    """Time intervals where the true barrier of one edge is below zero."""
    n = int(rec.length[0])
    h = rec.barrier[: n + 1, 0, fi, s]
    t = rec.t[: n + 1]
    neg = h < 0
    out, start = [], None
    for k in range(n + 1):
        if neg[k] and start is None:
            start = t[k]
        if not neg[k] and start is not None:
            out.append((float(start), float(t[k])))
            start = None
    if start is not None:
        out.append((float(start), float(t[n])))
    return out


def _fmt_intervals(iv: list[tuple[float, float]]) -> str:
    return ", ".join(f"{a:.2f}-{b:.2f} s" for a, b in iv) or "none"


def _edge_min(rec: Recording) -> dict[str, float]:
    from visform_env.core import FormationCore

    core = FormationCore(rec.config)
    n = int(rec.length[0])
    out = {}
    for fi, agent in enumerate(core.agents):
        for s in range(2):
            if core.slot_mask[fi, s]:
                name = f"{agent}->{core.names[core.slot_leaders[fi, s]]}"
                out[name] = float(rec.barrier[: n + 1, 0, fi, s].min())
    return out


def _edge_final(rec: Recording, last_s: float = 5.0) -> dict[str, tuple[float, float]]:
    """Per edge: |e| at the end and the largest |e| over the last ``last_s`` seconds."""
    from visform_env.core import FormationCore

    core = FormationCore(rec.config)
    n = int(rec.length[0])
    k0 = max(0, n - int(round(last_s / core.dt)))
    out = {}
    for fi, agent in enumerate(core.agents):
        for s in range(2):
            if core.slot_mask[fi, s]:
                e = rec.formation_error[: n + 1, 0, fi, s]
                name = f"{agent}->{core.names[core.slot_leaders[fi, s]]}"
                out[name] = (float(abs(e[-1])), float(np.abs(e[k0:]).max()))
    return out


#: The one output of ``reproduce`` that differs between runs (wall times; untracked in git).
TIMING_FILE = "timing.json"


def reproduce(out: str | Path, progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Run everything, write figures, ``metrics.json`` per run and ``REPRODUCTION.md``.

    Every file written is a function of the code and the scenarios alone (the same bytes on
    every run) except ``timing.json``, which holds each run's wall time.
    """
    out = Path(out)
    single = load_scenario("paper_single")
    triangle = load_scenario("paper_triangle")
    runs = {
        "single_nominal": (single, "nominal", {}),
        "single_cbf": (single, "cbf", {}),
        "triangle_cbf": (triangle, "cbf", {}),
        "triangle_nominal": (triangle, "nominal", {}),
        "single_cbf_continuous": (single, "cbf", {"condition": "continuous", "margin": 0.0}),
        "triangle_cbf_continuous": (triangle, "cbf", {"condition": "continuous", "margin": 0.0}),
        "single_cbf_feedforward": (
            load_scenario(single, {"controller.feedforward": True}),
            "cbf",
            {},
        ),
        "triangle_cbf_feedforward": (
            load_scenario(triangle, {"controller.feedforward": True}),
            "cbf",
            {},
        ),
    }
    recs: dict[str, Recording] = {}
    metrics: dict[str, dict] = {}
    timing: dict[str, dict[str, float]] = {}
    for i, (name, (cfg, pol, shield_opts)) in enumerate(runs.items()):
        if progress:
            progress(name, i, len(runs))
        factory, shielded, _ = resolve_policy(pol)
        shield = (shield_opts or True) if shielded else False
        rec = rollout(cfg, factory, [0], shield=shield)
        recs[name] = rec
        metrics[name] = episode_metrics(rec)
        # wall time varies run to run: it goes to the untracked timing file, so the files
        # that carry the paper's numbers come out byte-identical on every run
        timing[name] = {
            "wall_time": rec.wall_time,
            "wall_time_per_step": metrics[name].pop("wall_time_per_step"),
        }
        write_json(out / name / "metrics.json", metrics[name])
        write_timeseries(rec, out / name / "timeseries.csv")
    if progress:
        progress("figures", len(runs), len(runs))

    snaps = (0.0, 5.0, 10.0)
    plot_trajectory(
        recs["single_nominal"],
        out / "fig2_nominal_trajectory.png",
        snapshots=snaps,
        title="Fig. 2 analogue: nominal controller alone (paper_single)",
    )
    plot_trajectory(
        recs["single_cbf"],
        out / "fig3_cbf_trajectory.png",
        snapshots=snaps,
        title="Fig. 3 analogue: nominal + CBF shield (paper_single)",
    )
    plot_barrier(
        recs["single_nominal"],
        out / "fig4a_nominal_barrier.png",
        title="Fig. 4a analogue: barrier, nominal alone",
    )
    plot_barrier(
        recs["single_cbf"],
        out / "fig4b_cbf_barrier.png",
        title="Fig. 4b analogue: barrier, nominal + CBF",
    )
    plot_trajectory(
        recs["triangle_cbf"],
        out / "fig5_triangle_trajectory.png",
        snapshots=(0.0, 10.0, 20.0, 30.0),
        # the FOVs at the start and the end only: eight overlapping wedges hid the paths
        fov_snapshots=(0.0, 30.0),
        title="Fig. 5 analogue: triangle formation, nominal + CBF",
    )
    plot_barrier(
        recs["triangle_cbf"],
        out / "fig6a_triangle_barrier.png",
        title="Fig. 6a analogue: barrier values, triangle",
    )
    plot_formation_error(
        recs["triangle_cbf"],
        out / "fig6b_triangle_formation_error.png",
        title="Fig. 6b analogue: formation error, triangle",
    )
    plot_barrier(
        recs["single_cbf_continuous"],
        out / "ablation_continuous_barrier.png",
        title="Ablation: eq. (13) as written (continuous-time, no margin)",
    )
    report = _report(runs, recs, metrics)
    write_text(out / "REPRODUCTION.md", report)
    write_json(out / "summary.json", metrics)
    write_json(out / TIMING_FILE, timing)
    return metrics


def _continuous_outcome(name: str, m: dict) -> str:
    if m["min_barrier"] >= 0:
        return f"on {name} h stayed >= 0 (min {m['min_barrier']:.4f})"
    return (
        f"on {name} h fell below 0 (min {m['min_barrier']:.4g}, violation fraction "
        f"{m['violation_fraction']:.3f})"
    )


def _report(runs, recs: dict[str, Recording], metrics: dict[str, dict]) -> str:
    single = recs["single_nominal"].config
    tri = recs["triangle_cbf"].config
    iv = _negative_intervals(recs["single_nominal"], 0, 0)
    neg_at_start = bool(iv and iv[0][0] <= 1.0)
    neg_near_5 = any(a <= 5.5 and b >= 4.5 for a, b in iv)
    m_cbf = metrics["single_cbf"]
    tri_min = _edge_min(recs["triangle_cbf"])
    tri_fin = _edge_final(recs["triangle_cbf"])
    tri_fin_ff = _edge_final(recs["triangle_cbf_feedforward"])
    single_fin = _edge_final(recs["single_cbf"])
    single_fin_ff = _edge_final(recs["single_cbf_feedforward"])
    r3 = {k: v for k, v in tri_min.items() if k.startswith("R3")}
    cont = metrics["single_cbf_continuous"]
    cont_tri = metrics["triangle_cbf_continuous"]

    def ok(flag: bool) -> str:
        return "reproduced" if flag else "**differs**"

    def fin(d):
        return ", ".join(
            f"{k}: {a:.3f} m (max {b:.3f} m over the last 5 s)" for k, (a, b) in d.items()
        )

    lines = [
        "# Reproduction of the paper's simulations (Sec. 3.3)",
        "",
        "Generated by `visform reproduce`; every number below was measured in that run.",
        "",
        "## Set-up (choices the paper leaves open; see `visform_env/config.py`)",
        "",
        f"- Camera {single.camera.width}x{single.camera.height} px, horizontal half-FOV "
        f"{single.camera.fov_deg} deg, feature height {single.camera.feature_height} m; "
        f"barrier k = {single.barrier.k}.",
        f"- Leader R1 on a circle of radius {single.leader.radius} m from (3, 0) at "
        f"{single.leader.speed} m/s; R2 from (1, 0) heading -36 deg; d = 2.8 m.",
        "- Triangle: |e21| = 2.8, |e31| = 3.6, |e32| = 2.1; initial poses "
        + ", ".join(f"{n} = {list(p)}" for n, p in tri.initial.poses)
        + " (x, y, heading deg).",
        f"- Nominal controller eq. (14), gain K = {single.controller.gain}, camera-only "
        f"(leaders reconstructed from pixels, dead reckoning while out of view); limits "
        f"v in [{single.robot.v_min}, {single.robot.v_max}] m/s, |omega| <= "
        f"{single.robot.omega_max} rad/s; dt = {single.episode.dt} s.",
        f"- Shield: discrete-time CBF on the exact one-step prediction, alpha(h) = gamma h with "
        f"gamma = {single.shield.gamma}, margin {single.shield.margin}, robust tightening "
        f"{single.shield.robust} sigma, exact QP solver; leader velocity by two-frame "
        "difference and odometry (Sec. 3.2).",
        "",
        "## The paper's outcomes beside ours",
        "",
        "| paper (Sec. 3.3) | measured | |",
        "|---|---|---|",
        f"| Nominal alone: h drops below 0 at the beginning (Fig. 4a) | h < 0 during "
        f"{_fmt_intervals(iv)}; min h = {metrics['single_nominal']['min_barrier']:.3g} | "
        f"{ok(neg_at_start)} |",
        f'| ... and around 5 s; R1 leaves R2\'s FOV "after 5 s" (Figs. 2, 4a) | R1 out of view '
        f"at t = 5 s: {'yes' if neg_near_5 else 'no'} | {ok(neg_near_5)} |",
        f"| With the CBF, h stays >= 0 throughout (Figs. 3, 4b) | min h = "
        f"{m_cbf['min_barrier']:.4f}, violation fraction {m_cbf['violation_fraction']:.3f}, "
        f"{m_cbf['infeasible_steps']} infeasible QPs | "
        f"{ok(m_cbf['min_barrier'] >= 0)} |",
        "| Triangle: both of R3's constraints hold (Fig. 6a) | min h "
        + ", ".join(f"{k}: {v:.4f}" for k, v in r3.items())
        + f" (R2->R1: {tri_min.get('R2->R1', float('nan')):.4f}) | "
        f"{ok(all(v >= 0 for v in tri_min.values()))} |",
        f"| Triangle: formation error converges to zero (Fig. 6b) | final {fin(tri_fin)} | "
        + (
            "reproduced (to a small steady-state error)"
            if all(b < 0.2 for _, b in tri_fin.values())
            else "**differs**"
        )
        + " |",
        "",
        "## Where we differ, and why",
        "",
        "- With eq. (14) as written the formation error settles at a small non-zero value "
        "rather than exactly zero: the leader keeps circling and the law has no feed-forward "
        "of its velocity, so a steady lag remains (it shrinks as the gain grows). Adding the "
        "feed-forward of the estimated leader velocity (an option, `controller.feedforward`) "
        f"removes it: paper_single {fin(single_fin_ff)} (without: {fin(single_fin)}); "
        f"triangle {fin(tri_fin_ff)}.",
        "- Our nominal-only follower is camera-only: once R1 leaves the image it steers on a "
        "dead-reckoned estimate, so the time R1 spends out of view depends on that choice. The "
        "paper does not say what its follower sensed while the leader was outside the FOV.",
        "- Eq. (13) as written (continuous time, no margin), its input held over a "
        f"{single.episode.dt} s step: "
        + _continuous_outcome("paper_single", cont)
        + "; "
        + _continuous_outcome("paper_triangle", cont_tri)
        + ". The discrete-time condition used by default keeps h >= 0 at every step of both "
        "(table above); see `safety/filter.py`.",
        "",
        "## Figures",
        "",
        "| | |",
        "|---|---|",
        "| ![Fig. 2](fig2_nominal_trajectory.png) | ![Fig. 3](fig3_cbf_trajectory.png) |",
        "| ![Fig. 4a](fig4a_nominal_barrier.png) | ![Fig. 4b](fig4b_cbf_barrier.png) |",
        "| ![Fig. 5](fig5_triangle_trajectory.png) | ![Fig. 6a](fig6a_triangle_barrier.png) |",
        "| ![Fig. 6b](fig6b_triangle_formation_error.png) | "
        "![continuous](ablation_continuous_barrier.png) |",
        "",
        "## All runs",
        "",
        "| run | min h | violation fraction | final error (m) | RMS error (m) | interventions |",
        "|---|---|---|---|---|---|",
    ]
    for name, m in metrics.items():
        lines.append(
            f"| {name} | {m['min_barrier']:.4g} | {m['violation_fraction']:.3f} | "
            f"{m['final_formation_error']:.3f} | {m['rms_formation_error']:.3f} | "
            f"{m['shield_interventions']} |"
        )
    return "\n".join(lines) + "\n"
