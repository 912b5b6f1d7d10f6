"""``visform reproduce``: the paper's simulations (Sec. 3.3, Figs. 2 to 6) regenerated.

Runs the nominal controller alone and behind the shield on ``paper_single``, the shielded
controller on ``paper_triangle``, plus two ablations the paper does not show (the
continuous-time condition of eq. 13 as written, and leader-velocity feed-forward), then writes
the figures and ``REPRODUCTION.md``, which sets each claim of the paper beside what was measured.

Two analyses explain what the figures show. Fig. 4a: the nominal controller is run again on the
true relative positions instead of the camera, to tell the controller's doing from the
estimator's. Calibration: the shielded controller with a focal length assumed ``s`` times the
true one, its final error per edge beside ``calibrated_steady_state``'s prediction.
"""


from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from visform.baselines.analysis import (
    CALIBRATION_SCALES,
    LONG_RUN,
    TrueNominal,
    calibration_analysis,
    fig4a_analysis,
    r3_unsettled,
)
from visform.baselines.registry import resolve_policy
from visform.baselines.reproduce_report import reproduction_markdown
from visform.baselines.rollout import Recording, episode_metrics, rollout, write_timeseries
from visform_env.io import write_json, write_text
from visform_env.plots import plot_barrier, plot_formation_error, plot_trajectory
from visform_env.scenario import load_scenario

TIMING_FILE = "timing.json"


def reproduce(out: str | Path, progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Run everything, write figures, ``metrics.json`` per run and ``REPRODUCTION.md``.

    ``summary.json`` holds the paper's runs; the runs behind the explanations write their
    ``metrics.json`` under ``analysis/`` and what was derived from them to ``analysis.json``.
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
    # not part of the paper's figures: the runs behind the two explanations of REPRODUCTION.md
    analysis_runs = {"single_nominal_truth": (single, TrueNominal, {})}
    for scen, base in (("single", single), ("triangle", triangle)):
        # paper_single's 20 s are too short for s = 0.8 to settle; the triangle keeps its 30 s,
        # the benchmark's calibration sweep
        duration = max(base.episode.duration, 30.0)
        for fs in CALIBRATION_SCALES:
            analysis_runs[f"{scen}_cbf_focal{fs:g}"] = (
                load_scenario(base, {"noise.focal_scale": fs, "episode.duration": duration}),
                "cbf",
                {},
            )
    analysis_runs["triangle_cbf_focal0.8_long"] = (
        load_scenario(triangle, {"noise.focal_scale": 0.8, "episode.duration": LONG_RUN}),
        "cbf",
        {},
    )
    total = len(runs) + len(analysis_runs)
    recs: dict[str, Recording] = {}
    metrics: dict[str, dict] = {}
    timing: dict[str, dict[str, float]] = {}
    for i, (name, (cfg, pol, shield_opts)) in enumerate({**runs, **analysis_runs}.items()):
        if progress:
            progress(name, i, total)
        if isinstance(pol, str):
            factory, shielded, _ = resolve_policy(pol)
        else:
            factory, shielded = pol, False
        shield = (shield_opts or True) if shielded else False
        rec = rollout(cfg, factory, [0], shield=shield)
        recs[name] = rec
        m = episode_metrics(rec)
        # wall time varies run to run: it goes to the untracked timing file, so the files
        # that carry the paper's numbers come out byte-identical on every run
        timing[name] = {
            "wall_time": rec.wall_time,
            "wall_time_per_step": m.pop("wall_time_per_step"),
        }
        if name in runs:
            metrics[name] = m
            write_json(out / name / "metrics.json", m)
            write_timeseries(rec, out / name / "timeseries.csv")
        else:
            write_json(out / "analysis" / name / "metrics.json", m)
    if progress:
        progress("figures", total, total)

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
    analysis = {
        "fig4a": fig4a_analysis(recs),
        "calibration": calibration_analysis(recs),
        "r3_focal0.8": r3_unsettled(recs),
    }
    write_json(out / "analysis.json", analysis)
    report = reproduction_markdown(runs, recs, metrics, analysis)
    write_text(out / "REPRODUCTION.md", report)
    write_json(out / "summary.json", metrics)
    write_json(out / TIMING_FILE, timing)
    return metrics

