"""REPRODUCTION.md: the paper's claims beside what ``visform reproduce`` measured, and the
explanations of ``visform.baselines.analysis`` in words."""

from __future__ import annotations

import math

from visform.baselines.analysis import (
    LONG_RUN,
    PREDICTION_TOLERANCE,
    behind_camera,
    edge_final,
    edge_min,
    fmt_intervals,
    negative_intervals,
)
from visform.baselines.rollout import Recording
from visform.safety.barrier import BARRIER_FLOOR, describe_barrier
from visform_env.tables import markdown_table


def _continuous_outcome(name: str, m: dict) -> str:
    if m["min_barrier"] >= 0:
        return f"on {name} h stayed >= 0 (min {m['min_barrier']:.4f})"
    return (
        f"on {name} h fell below 0 (min {m['min_barrier']:.4g}, violation fraction "
        f"{m['violation_fraction']:.3f})"
    )


def _fig4a_lines(a: dict) -> list[str]:
    cam, tru = a["camera"], a["truth"]
    v0, w0 = a["initial_input"]
    values = sorted(set(cam["reported_h_behind"] + tru["reported_h_behind"]))
    reported = ", ".join(f"{v:g}" for v in values) or "none"
    return [
        "- **Fig. 4a: the h < 0 interval is the controller's doing, not dead reckoning's.** "
        "Run again on the true relative positions instead of the camera, the nominal controller "
        f"has h < 0 during {fmt_intervals(tru['h_negative'])} (camera: "
        f"{fmt_intervals(cam['h_negative'])}). R2 starts {a['initial_distance']:.2f} m from "
        f"R1, closer than d = {a['desired_distance']:g} m, so eq. (14)'s weight "
        "K(|r|^2 - d^2) is negative: the law moves R2 away from R1 and turns its camera away "
        f"from it (first input v = {v0:.2f} m/s, omega = {w0:.2f} rad/s, at the limits, with "
        f"R1 at a bearing of {a['initial_bearing_deg']:+.0f} deg). R1 leaves the image at "
        f"{cam['left_image_at']:.2f} s and is behind the camera (x_F <= 0) during "
        f"{fmt_intervals(cam['behind_camera'])} (true positions: "
        f"{fmt_intervals(tru['behind_camera'])}); |r| reaches d at "
        f"{cam['distance_reaches_d_at']:.2f} s (true positions: "
        f"{tru['distance_reaches_d_at']:.2f} s). With true positions R2 then holds |r| at "
        f"{tru['distance_behind_after_d'][0]:.2f}-{tru['distance_behind_after_d'][1]:.2f} m "
        "with R1 behind its camera, sitting near the centre of R1's circle "
        f"({tru['follower_to_centre_behind'][0]:.2f}-{tru['follower_to_centre_behind'][1]:.2f}"
        f" m from it; radius {a['radius']:g} m, d = {a['desired_distance']:g} m). Eq. (14) "
        "regulates distance and nothing else: a leader at d behind the camera satisfies it as "
        "well as one ahead, so R2 hardly turns and R1 comes back into view only as it goes "
        "round. What the follower senses while R1 is out of view changes the detail of the "
        "interval, not its start or its end; the paper does not say what its follower sensed "
        "then.",
        "- **h for a leader behind the camera.** Eq. (6) exists only in front of the camera "
        "(x_F > 0). Behind it, m and n flip sign and eq. (12) evaluated blindly would call the "
        "leader well inside the image: up to h = "
        f"{cam['blind_h_behind_max']:.3f} while R1 was behind R2 here. This project reports "
        f"the floor h = {a['barrier_floor']:g} (`BARRIER_FLOOR`, `safety/barrier.py`) there "
        f"(reported at those steps: {reported}), so such a step counts as a violation; the "
        "floor also caps h below it in front of the camera (a leader near the camera plane). "
        f"A min h of {a['barrier_floor']:g} is therefore a label, not a measurement: read it "
        'as "a leader was behind the camera (or far outside the image)"; the last column of '
        "the table of all runs says for how long a leader was behind a camera.",
    ]


def _calibration_lines(rows: list[dict], r3: dict) -> list[str]:
    lines = [
        "## Calibration: a focal length assumed s times the true one",
        "",
        "The follower inverts eq. (6) with focal lengths s a_m, s a_n: x_hat = -s a_n h_f / n "
        "= s x_F, but y_hat = -m x_hat / (s a_m) = y_F (the focal length cancels). Depth "
        "scales, the lateral offset does not, so the bearing estimate is off too (tan b_hat = "
        "tan b / s), and eq. (14) regulates |r_hat| = sqrt(s^2 x_F^2 + y_F^2), not |r|. For a "
        "follower behind the circling leader the steady state follows from the relative "
        "kinematics (`calibrated_steady_state` in `baselines/reproduce.py`: the follower turns "
        "with the leader and eq. (14) on the estimate supplies the input that holds r still); "
        "'d/s - d' is what scaling the whole position by s would predict. Final error of "
        "nominal + shield (signed, |r| - d), predicted beside measured:",
        "",
    ]
    body = []
    for r in rows:
        if r["as_predicted"]:
            verdict = "as predicted"
        elif not r["settled"]:
            verdict = "**not settled**"
        else:
            verdict = "**differs**" if r["predicted"] is not None else "settled"
        pred = f"{r['predicted']:+.3f}" if r["predicted"] is not None else "(two leaders)"
        body.append([f"{r['scenario']} ({r['duration']:g} s)", r["edge"],
                     f"{r['focal_scale']:g}", pred, f"{r['scaled']:+.3f}",
                     f"{r['measured']:+.3f}", f"{r['last_min']:+.3f} to {r['last_max']:+.3f}",
                     verdict])  # fmt: skip
    lines += markdown_table(["scenario", "edge", "s", "predicted (m)", "d/s - d (m)",
                             "measured (m)", "last 5 s (m)", ""], body)  # fmt: skip
    predicted = [r for r in rows if r["predicted"] is not None]
    good = [r for r in predicted if r["as_predicted"]]
    lines.append("")
    if good:
        worst = max(abs(r["measured"] - r["predicted"]) for r in good)
        lines.append(
            f"{len(good)} of the {len(predicted)} single-leader edge/scale pairs settle within "
            f"{worst:.3f} m of the prediction (tolerance {PREDICTION_TOLERANCE} m). There the "
            "larger error is the expected consequence of a wrong focal length, not a defect: "
            "the shield keeps every leader in view (the image is right) and the follower holds "
            "the distance its distorted estimate calls d."
        )
    unsettled = [r for r in rows if not r["settled"]]
    if unsettled:
        windows = ", ".join(f"{v:.2f}" for v in r3["long_window_max"])
        lines += [
            "",
            "Not settled: "
            + ", ".join(f"{r['edge']} at s = {r['focal_scale']:g}" for r in unsettled)
            + f". R3, the one follower with two leaders, does not settle: over a {LONG_RUN:g} s "
            f"run at s = 0.8 its largest |e| per 10 s window was {windows} m; the benchmark's "
            "30 s figure is a snapshot of that wandering. In the last 10 s of the 30 s run R1's "
            f"circle brought it to {r3['r3_r1_min_distance_last10']:.2f} m of R3 (d = "
            f"{r3['d'][0]:g} m) while R3 estimated it at {r3['r3_r1_estimated_last']:.2f} m, too "
            "close, so eq. (14) turned R3's camera "
            f"away from R1 (nominal omega down to {r3['r3_nominal_omega_min_last10']:.2f} "
            f"rad/s); the shield, holding R1 in R3's image (min h {r3['r3_r1_min_h_last10']:.3f}"
            f"), overrode R3 on {100 * r3['r3_shield_active_last10']:.0f}% of those steps. With "
            "the metric distorted, R3's estimated distances change when it merely turns, and eq. "
            "(14), a gradient law on true distances, loses its convergence: R3's steady states "
            "(found by `follower_steady_states`, with R2 at its own steady state, inputs "
            "unclipped, shield inactive) are, per focal scale:",
            "",
        ]
        for fs, st in r3["steady_states"].items():
            if st["in_view"]:
                desc = "; ".join(
                    f"{_bearings(x)}, errors {_errors(x, r3['d'])}, "
                    + ("stable" if x["max_real_eig"] < 0 else "**unstable**")
                    + f" (max Re eigenvalue {x['max_real_eig']:+.2f} 1/s)"
                    for x in st["in_view"]
                )
            elif st["nearest"] is not None:
                x = st["nearest"]
                desc = (
                    f"none with both leaders inside the +-{r3['fov_deg']:g} deg field of view; "
                    f"the nearest has {_bearings(x)}"
                )
            else:
                desc = "none found"
            lines.append(f"- s = {fs}: {desc}")

        def scales(pick) -> str:
            return ", ".join(fs for fs, st in r3["steady_states"].items() if pick(st)) or "none"

        stable = scales(lambda st: any(x["max_real_eig"] < 0 for x in st["in_view"]))
        unstable = scales(
            lambda st: st["in_view"] and all(x["max_real_eig"] >= 0 for x in st["in_view"])
        )
        outside = scales(lambda st: not st["in_view"])
        lines += [
            "",
            f"So R3 has a stable steady state with both leaders in view at s = {stable} only; "
            f"at s = {unstable} every such state is unstable, and at s = {outside} there is none "
            "(the nearest puts a leader beyond the image edge, which the shield does not "
            "allow). Without a stable state in view R3 wanders, while the shield keeps both "
            "leaders in view at every s. This is a property of eq. (14) with two leaders and a "
            "miscalibrated camera, not a defect of the estimator, the camera model or the "
            "shield, so nothing is changed there; formation accuracy with an uncertain focal "
            "length needs a calibrated camera (or a controller that does not rely on metric "
            "distance).",
        ]
    return lines


def _bearings(st: dict) -> str:
    return "bearings " + " and ".join(f"{math.degrees(b):+.0f}" for b in st["bearings"]) + " deg"


def _errors(st: dict, d: list[float]) -> str:
    return " and ".join(f"{r - dd:+.2f}" for r, dd in zip(st["distances"], d, strict=True)) + " m"


def reproduction_markdown(
    runs, recs: dict[str, Recording], metrics: dict[str, dict], analysis: dict
) -> str:
    """REPRODUCTION.md from the runs, their recordings and metrics, and the analyses."""
    single = recs["single_nominal"].config
    tri = recs["triangle_cbf"].config
    iv = negative_intervals(recs["single_nominal"], 0, 0)
    neg_at_start = bool(iv and iv[0][0] <= 1.0)
    neg_near_5 = any(a <= 5.5 and b >= 4.5 for a, b in iv)
    m_cbf = metrics["single_cbf"]
    tri_min = edge_min(recs["triangle_cbf"])
    tri_fin = edge_final(recs["triangle_cbf"])
    tri_fin_ff = edge_final(recs["triangle_cbf_feedforward"])
    single_fin = edge_final(recs["single_cbf"])
    single_fin_ff = edge_final(recs["single_cbf_feedforward"])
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
        f"{single.robot.omega_max} rad/s; dt = {single.drive().dt} s.",
        f"- Shield: discrete-time CBF on the exact one-step prediction, alpha(h) = gamma h with "
        f"gamma = {single.shield.cbf_rate}, margin {single.shield.margin}, robust tightening "
        f"{single.shield.robust} sigma, exact QP solver; leader velocity by two-frame "
        "difference and odometry (Sec. 3.2).",
        "",
        "## The paper's outcomes beside ours",
        "",
        *markdown_table(["paper (Sec. 3.3)", "measured", ""], [
            ["Nominal alone: h drops below 0 at the beginning (Fig. 4a)",
             f"h < 0 during {fmt_intervals(iv)} (with true positions instead of the camera: "
             f"{fmt_intervals(analysis['fig4a']['truth']['h_negative'])}); min h = "
             f"{describe_barrier(metrics['single_nominal']['min_barrier'], 3)}",
             ok(neg_at_start)],
            ['... and around 5 s; R1 leaves R2\'s FOV "after 5 s" (Figs. 2, 4a)',
             f"R1 out of view at t = 5 s: {'yes' if neg_near_5 else 'no'}", ok(neg_near_5)],
            ["With the CBF, h stays >= 0 throughout (Figs. 3, 4b)",
             f"min h = {m_cbf['min_barrier']:.4f}, violation fraction "
             f"{m_cbf['violation_fraction']:.3f}, {m_cbf['infeasible_steps']} infeasible QPs",
             ok(m_cbf["min_barrier"] >= 0)],
            ["Triangle: both of R3's constraints hold (Fig. 6a)",
             "min h " + ", ".join(f"{k}: {v:.4f}" for k, v in r3.items())
             + f" (R2->R1: {tri_min.get('R2->R1', float('nan')):.4f})",
             ok(all(v >= 0 for v in tri_min.values()))],
            ["Triangle: formation error converges to zero (Fig. 6b)", f"final {fin(tri_fin)}",
             "reproduced (to a small steady-state error)"
             if all(b < 0.2 for _, b in tri_fin.values()) else "**differs**"],
        ]),  # fmt: skip
        "",
        "## Where we differ, and why",
        "",
        "- With eq. (14) as written the formation error settles at a small non-zero value "
        "rather than exactly zero: the leader keeps circling and the law has no feed-forward "
        "of its velocity, so a steady lag remains (it shrinks as the gain grows). Adding the "
        "feed-forward of the estimated leader velocity (an option, `controller.feedforward`) "
        f"removes it: paper_single {fin(single_fin_ff)} (without: {fin(single_fin)}); "
        f"triangle {fin(tri_fin_ff)}.",
        *_fig4a_lines(analysis["fig4a"]),
        "- Eq. (13) as written (continuous time, no margin), its input held over a "
        f"{single.drive().dt} s step: "
        + _continuous_outcome("paper_single", cont)
        + "; "
        + _continuous_outcome("paper_triangle", cont_tri)
        + ". The discrete-time condition used by default keeps h >= 0 at every step of both "
        "(table above); see `safety/filter.py`.",
        "",
        *_calibration_lines(analysis["calibration"], analysis["r3_focal0.8"]),
        "",
        "## Figures",
        "",
        *markdown_table(["", ""], [
            ["![Fig. 2](fig2_nominal_trajectory.png)", "![Fig. 3](fig3_cbf_trajectory.png)"],
            ["![Fig. 4a](fig4a_nominal_barrier.png)", "![Fig. 4b](fig4b_cbf_barrier.png)"],
            ["![Fig. 5](fig5_triangle_trajectory.png)", "![Fig. 6a](fig6a_triangle_barrier.png)"],
            ["![Fig. 6b](fig6b_triangle_formation_error.png)",
             "![continuous](ablation_continuous_barrier.png)"],
        ]),  # fmt: skip
        "",
        "## All runs",
        "",
        f"min h = {BARRIER_FLOOR:g} is the floor (a leader behind the camera, see above), not a "
        "measured value; 'behind camera' is the time some leader spent behind its follower's "
        "camera (x_F <= 0).",
        "",
    ]
    body = []
    for name, m in metrics.items():
        rec = recs[name]
        behind = float(behind_camera(rec)[1:].sum() * rec.config.drive().dt)
        body.append([name, f"{m['min_barrier']:.4g}", f"{m['violation_fraction']:.3f}",
                     f"{m['final_formation_error']:.3f}", f"{m['rms_formation_error']:.3f}",
                     str(m["shield_interventions"]), f"{behind:.2f}"])  # fmt: skip
    head = ["run", "min h", "violation fraction", "final error (m)", "RMS error (m)",
            "interventions", "behind camera (s)"]  # fmt: skip
    lines += markdown_table(head, body)
    return "\n".join(lines) + "\n"
