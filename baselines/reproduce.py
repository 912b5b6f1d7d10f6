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

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from baselines.nominal import NominalController, nominal_input
from baselines.registry import resolve_policy
from baselines.rollout import Recording, episode_metrics, rollout, write_timeseries
from safety.barrier import BARRIER_FLOOR, barrier_point, describe_barrier
from visform_env.camera import relative_body
from visform_env.config import ScenarioConfig, load_scenario
from visform_env.io import write_json, write_text
from visform_env.plots import plot_barrier, plot_formation_error, plot_trajectory

#: focal_scale values of the calibration analysis (1 is ``single_cbf``/``triangle_cbf``)
CALIBRATION_SCALES = (0.8, 0.9, 1.1, 1.2)
#: an edge's error "settled" if it moved less than this (m) over the last 5 s
SETTLED = 0.05
#: a settled edge is "as predicted" within this (m)
PREDICTION_TOLERANCE = 0.05
#: duration (s) of the long calibration run that shows whether R3 ever settles
LONG_RUN = 90.0


def calibrated_steady_state(
    gain: float, d: float, speed: float, radius: float, s: float
) -> tuple[float, float]:
    """Where eq. (14) holds a follower behind a leader on a circle when it assumes a focal
    length ``s`` times the true one: the true ``(x_F, y_F)`` of the leader, steady state.

    The follower inverts eq. (6) with ``s a_m``, ``s a_n``: ``x_hat = -s a_n h_f / n = s x_F``
    but ``y_hat = -m x_hat / (s a_m) = y_F``; depth scales, the lateral offset does not (so
    the bearing is off too, ``tan b_hat = tan b / s``). In the steady state the follower turns
    with the leader, ``omega = Omega = speed / radius``, and the relative kinematics
    ``r' = M(r) u + w = 0`` (``M = [[-1, y], [0, -x]]``, ``w = speed (cos psi, sin psi)``,
    ``psi`` the leader's heading in F_i) give ``v = y Omega + speed cos psi`` and
    ``x = radius sin psi``. Eq. (14) on the estimate, ``(v, omega) = W (s x, y)`` with
    ``W = K (s^2 x^2 + y^2 - d^2)``, then gives ``W = Omega / y`` and
    ``Omega y^2 + speed cos(psi) y - Omega s x = 0`` (a quadratic in ``y``), which leaves one
    equation in ``psi``, ``K (s^2 x^2 + y^2 - d^2) y = Omega``, solved here. A clockwise circle
    mirrors ``y``; the distance is the same. Inputs are assumed inside the actuator limits.
    """
    from scipy.optimize import brentq

    omega = speed / radius

    def xy(psi: float) -> tuple[float, float]:
        x, c = radius * math.sin(psi), speed * math.cos(psi)
        return x, (-c + math.sqrt(c * c + 4 * omega**2 * s * x)) / (2 * omega)

    def residual(psi: float) -> float:
        x, y = xy(psi)
        return gain * ((s * x) ** 2 + y * y - d * d) * y - omega

    grid = np.linspace(1e-6, math.pi - 1e-6, 2001)
    g = np.array([residual(p) for p in grid])
    roots = [
        brentq(residual, grid[i], grid[i + 1], xtol=1e-13)
        for i in np.flatnonzero(np.sign(g[:-1]) != np.sign(g[1:]))
    ]
    if len(roots) != 1:
        raise ValueError(f"focal scale {s}: expected one steady state, found {len(roots)}")
    return xy(roots[0])


def _rot(angle: float, v) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def follower_steady_states(
    gain: float, s: float, omega: float, leaders: list[tuple[np.ndarray, float]]
) -> list[dict]:
    """Every steady state of one follower running eq. (14) on miscalibrated estimates of
    ``leaders`` (positions in a frame turning at ``omega`` about the origin with the formation,
    and desired distances), found from a grid of starts: its pose ``(X, Y, phi)``, the leaders'
    bearings (rad) and distances in its F_i, and the eigenvalues of the linearised dynamics.

    In the turning frame the follower moves by ``P' = v (cos phi, sin phi) - omega (-Y, X)``,
    ``phi' = w - omega`` with ``(v, w)`` eq. (14) on ``r_hat = (s x_F, y_F)`` per leader (see
    ``calibrated_steady_state``, its one-leader case in closed form). Inputs are assumed
    inside the actuator limits and the shield inactive.
    """
    from scipy.optimize import fsolve

    def rates(z: np.ndarray) -> np.ndarray:
        X, Y, phi = z
        u = np.zeros(2)
        for pos, d in leaders:
            r = _rot(-phi, pos - z[:2])
            r_hat = np.array([s * r[0], r[1]])
            u += gain * (r_hat @ r_hat - d * d) * r_hat
        return np.array([u[0] * math.cos(phi) + omega * Y, u[0] * math.sin(phi) - omega * X,
                         u[1] - omega])  # fmt: skip

    found: dict[tuple, dict] = {}
    span = max(np.hypot(*p) + d for p, d in leaders)
    for X0 in np.linspace(-span, span, 7):
        for Y0 in np.linspace(-span, span, 7):
            for phi0 in np.linspace(-math.pi, math.pi, 6, endpoint=False):
                z, _, ok, _ = fsolve(rates, [X0, Y0, phi0], full_output=True)
                if ok != 1 or np.abs(rates(z)).max() > 1e-9:
                    continue
                z[2] = (z[2] + math.pi) % (2 * math.pi) - math.pi
                key = tuple(np.round(z, 4))
                if key in found:
                    continue
                jac = np.empty((3, 3))
                for j in range(3):
                    dz = np.zeros(3)
                    dz[j] = 1e-6
                    jac[:, j] = (rates(z + dz) - rates(z - dz)) / 2e-6
                rel = [_rot(-z[2], pos - z[:2]) for pos, _ in leaders]
                found[key] = {
                    "pose": [float(v) for v in z],
                    "bearings": [math.atan2(r[1], r[0]) for r in rel],
                    "distances": [float(np.hypot(*r)) for r in rel],
                    "max_real_eig": float(np.linalg.eigvals(jac).real.max()),
                }
    return list(found.values())


def triangle_r3_steady_states(config: ScenarioConfig, s: float) -> list[dict]:
    """R3's steady states on ``paper_triangle`` at focal scale ``s`` (``follower_steady_states``)
    with R1 on its circle and R2 at its own steady state (``calibrated_steady_state``), in the
    frame turning with R1, R1 at ``(radius, 0)`` heading +90 deg (counter-clockwise)."""
    gain, lead = config.controller.gain, config.leader
    d = {(f, ldr): dist for f, ldr, dist in config.formation.edges}
    omega = lead.speed / lead.radius
    x2, y2 = calibrated_steady_state(gain, d["R2", "R1"], lead.speed, lead.radius, s)
    psi2 = math.asin(min(1.0, x2 / lead.radius))  # R1's heading in F_2: x = radius sin psi
    if omega * (s * x2 / y2 - y2) < 0:  # cos psi = (v - y omega) / speed, v = omega s x / y
        psi2 = math.pi - psi2
    p1 = np.array([lead.radius, 0.0])
    p2 = p1 - _rot(math.pi / 2 - psi2, (x2, y2))
    return follower_steady_states(gain, s, omega, [(p1, d["R3", "R1"]), (p2, d["R3", "R2"])])


class TrueNominal(NominalController):
    """eq. (14) on the true relative positions instead of the camera (an ablation, for Fig. 4a):
    reads the env's state, which no deployable controller can."""

    name = "nominal_truth"

    def __init__(self, env):
        super().__init__(env.config, env.possible_agents, env.num_envs)
        self.env = env

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        core = self.env.core
        rel, _ = core.ground_truth(self.env.state)
        u = nominal_input(rel, core.slot_distance, core.slot_mask, self.gain)
        return np.clip(self.model.input_to_action(u), -1.0, 1.0).astype(np.float32)


def _intervals(t: np.ndarray, flag: np.ndarray) -> list[tuple[float, float]]:
    """``(start, end)`` times of the runs of ``flag``; a run still on at the end ends there."""
    out, start = [], None
    for k in range(len(t)):
        if flag[k] and start is None:
            start = t[k]
        if not flag[k] and start is not None:
            out.append((float(start), float(t[k])))
            start = None
    if start is not None:
        out.append((float(start), float(t[-1])))
    return out


def _negative_intervals(rec: Recording, fi: int, s: int) -> list[tuple[float, float]]:
    """Time intervals where the true barrier of one edge is below zero."""
    n = int(rec.length[0])
    return _intervals(rec.t[: n + 1], rec.barrier[: n + 1, 0, fi, s] < 0)


def edge_rel(rec: Recording, fi: int, s: int) -> np.ndarray:
    """True position ``(n+1, 2)`` of slot ``s``'s leader in follower ``fi``'s F_i, eq. (3)."""
    from visform_env.core import FormationCore

    core = FormationCore(rec.config)
    p = rec.poses[: int(rec.length[0]) + 1, 0]
    return relative_body(p[:, core.followers[fi]], p[:, core.slot_leaders[fi, s], :2])


def behind_camera(rec: Recording) -> np.ndarray:
    """Per recorded step: whether some follower had a leader behind its camera (x_F <= 0)."""
    out = np.zeros(int(rec.length[0]) + 1, bool)
    for fi, s in zip(*np.nonzero(rec.slot_mask), strict=True):
        out |= edge_rel(rec, fi, s)[:, 0] <= 0
    return out


def blind_barrier(rel: np.ndarray, config: ScenarioConfig) -> np.ndarray:
    """eq. (12) on eq. (6) evaluated with no check that ``x_F > 0``: what a barrier would report
    behind the camera if nobody told it the projection does not exist there."""
    a_m, a_n, hf, a, b = config.camera.intrinsics().params
    # eq. (6) written out: ``project_point`` (rightly) refuses x_F <= 0, which is the point here
    return np.array(
        [barrier_point(-a_m * y / x, -a_n * hf / x, a, b, config.barrier.k) for x, y in rel]
    )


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
        "r3_focal0.8": _r3_unsettled(recs),
    }
    write_json(out / "analysis.json", analysis)
    report = _report(runs, recs, metrics, analysis)
    write_text(out / "REPRODUCTION.md", report)
    write_json(out / "summary.json", metrics)
    write_json(out / TIMING_FILE, timing)
    return metrics


def _range(v: np.ndarray) -> list[float] | None:
    return [float(v.min()), float(v.max())] if v.size else None


def _sensing_run(rec: Recording) -> dict:
    """The R2->R1 edge of one paper_single run: when h < 0, when R1 was behind the camera,
    what was reported there and what eq. (12) evaluated blindly would have said."""
    n = int(rec.length[0])
    t, h = rec.t[: n + 1], rec.barrier[: n + 1, 0, 0, 0]
    rel = edge_rel(rec, 0, 0)
    behind = rel[:, 0] <= 0
    out_of_image = ~rec.visible[: n + 1, 0, 0, 0]
    reached = np.hypot(*rel.T) >= float(rec.config.formation.edges[0][2])
    follower = rec.poses[: n + 1, 0, 1, :2]  # R2 (robot 1); R1 circles ``leader.center``
    to_centre = np.hypot(*(follower - np.asarray(rec.config.leader.center)).T)
    return {
        "h_negative": _intervals(t, h < 0),
        "distance_reaches_d_at": float(t[np.argmax(reached)]) if reached.any() else None,
        "behind_camera": _intervals(t, behind),
        "left_image_at": float(t[np.argmax(out_of_image)]) if out_of_image.any() else None,
        "reported_h_behind": sorted({float(v) for v in h[behind]}),
        "blind_h_behind_max": float(blind_barrier(rel[behind], rec.config).max())
        if behind.any()
        else None,
        "min_h": float(h.min()),
        "follower_to_centre_behind": _range(to_centre[behind]),
        "distance_behind_after_d": _range(
            np.hypot(*rel.T)[behind & np.maximum.accumulate(reached)]
        ),
    }


def fig4a_analysis(recs: dict[str, Recording]) -> dict:
    """Fig. 4a's h < 0 interval with camera sensing and with true positions, and its cause: the
    first input of eq. (14) from the initial pose."""
    rec = recs["single_nominal"]
    r0 = edge_rel(rec, 0, 0)[0]
    d = float(rec.config.formation.edges[0][2])
    v0, w0 = (float(u) for u in rec.u_nominal[0, 0, 0])
    return {
        "camera": _sensing_run(rec),
        "truth": _sensing_run(recs["single_nominal_truth"]),
        "initial_distance": float(np.hypot(*r0)),
        "desired_distance": d,
        "initial_bearing_deg": math.degrees(math.atan2(r0[1], r0[0])),
        "initial_input": [v0, w0],
        "barrier_floor": BARRIER_FLOOR,
        "radius": rec.config.leader.radius,
    }


def _edge_rows(rec: Recording):
    """``(name, fi, s, d)`` per edge of a recording's formation."""
    from visform_env.core import FormationCore

    core = FormationCore(rec.config)
    for fi, s in zip(*np.nonzero(core.slot_mask), strict=True):
        name = f"{core.agents[fi]}->{core.names[core.slot_leaders[fi, s]]}"
        yield name, int(fi), int(s), float(core.slot_distance[fi, s])


def calibration_analysis(recs: dict[str, Recording], last_s: float = 5.0) -> list[dict]:
    """Per scenario, edge and focal scale (1 included): the final error measured with nominal +
    shield beside ``calibrated_steady_state``'s prediction, for each follower whose one leader
    is the circling R1 (``None`` for a follower with two leaders), and beside ``d / s - d``,
    what a position scaled by ``s`` as a whole would give."""
    from visform_env.core import FormationCore

    rows = []
    for scen in ("single", "triangle"):
        for fs in (*CALIBRATION_SCALES[:2], 1.0, *CALIBRATION_SCALES[2:]):
            rec = recs[f"{scen}_cbf" if fs == 1.0 else f"{scen}_cbf_focal{fs:g}"]
            cfg, n = rec.config, int(rec.length[0])
            core = FormationCore(cfg)
            for name, fi, s, d in _edge_rows(rec):
                e = rec.formation_error[: n + 1, 0, fi, s]
                tail = e[max(0, n - int(round(last_s / cfg.episode.dt))) :]
                pred = None
                if core.slot_mask[fi].sum() == 1 and core.slot_leaders[fi, s] == 0:
                    x, y = calibrated_steady_state(
                        cfg.controller.gain, d, cfg.leader.speed, cfg.leader.radius, fs
                    )
                    pred = math.hypot(x, y) - d
                settled = bool(tail.max() - tail.min() < SETTLED)
                close = pred is not None and abs(float(e[-1]) - pred) <= PREDICTION_TOLERANCE
                rows.append(
                    {
                        "scenario": cfg.name,
                        "edge": name,
                        "focal_scale": fs,
                        "duration": cfg.episode.duration,
                        "predicted": pred,
                        "scaled": d / fs - d,
                        "measured": float(e[-1]),
                        "last_min": float(tail.min()),
                        "last_max": float(tail.max()),
                        "settled": settled,
                        "as_predicted": settled and close,
                    }
                )
    return rows


def _r3_unsettled(recs: dict[str, Recording]) -> dict:
    """Why R3 does not settle with a miscalibrated camera: its errors per 10 s of the long run
    at focal scale 0.8; at the end of the 30 s run how close R1 came and how much the shield
    was steering R3; and R3's steady states (``triangle_r3_steady_states``) per focal scale."""
    from safety.filter import shield_active

    long = recs["triangle_cbf_focal0.8_long"]
    rec = recs["triangle_cbf_focal0.8"]
    n, dt = int(rec.length[0]), rec.config.episode.dt
    k0 = n - int(round(10.0 / dt))
    fi, s = next((fi, s) for name, fi, s, _ in _edge_rows(rec) if name == "R3->R1")
    windows = []
    nl = int(long.length[0])
    step = int(round(10.0 / dt))
    for k in range(0, nl, step):
        e = long.formation_error[k + 1 : k + step + 1, 0, fi]
        windows.append(float(np.abs(e).max()))
    rel = edge_rel(rec, fi, s)
    dist = np.hypot(*rel[k0:].T)
    x_end, y_end = rel[-1]
    active = shield_active(rec.delta[k0:n, 0, fi], rec.status[k0:n, 0, fi])
    cfg = recs["triangle_cbf"].config
    half_fov = math.radians(cfg.camera.fov_deg)
    steady = {}
    for fs in sorted((*CALIBRATION_SCALES, 1.0)):
        states = triangle_r3_steady_states(cfg, fs)
        in_view = [st for st in states if max(abs(b) for b in st["bearings"]) < half_fov]
        steady[f"{fs:g}"] = {
            "in_view": in_view,
            "nearest": None
            if in_view or not states
            else min(states, key=lambda st: max(abs(b) for b in st["bearings"])),
        }
    edges = {(f, ldr): length for f, ldr, length in cfg.formation.edges}
    return {
        "d": [edges["R3", "R1"], edges["R3", "R2"]],
        "fov_deg": cfg.camera.fov_deg,
        "steady_states": steady,
        "long_window_max": windows,
        "r3_r1_min_distance_last10": float(dist.min()),
        # what R3's camera makes of R1 at the end: x_F scaled by s, y_F not
        "r3_r1_estimated_last": float(np.hypot(rec.config.noise.focal_scale * x_end, y_end)),
        "r3_r1_min_h_last10": float(rec.barrier[k0 : n + 1, 0, fi, s].min()),
        "r3_shield_active_last10": float(active.mean()),
        "r3_nominal_omega_min_last10": float(rec.u_nominal[k0:n, 0, fi, 1].min()),
    }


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
        f"has h < 0 during {_fmt_intervals(tru['h_negative'])} (camera: "
        f"{_fmt_intervals(cam['h_negative'])}). R2 starts {a['initial_distance']:.2f} m from "
        f"R1, closer than d = {a['desired_distance']:g} m, so eq. (14)'s weight "
        "K(|r|^2 - d^2) is negative: the law moves R2 away from R1 and turns its camera away "
        f"from it (first input v = {v0:.2f} m/s, omega = {w0:.2f} rad/s, at the limits, with "
        f"R1 at a bearing of {a['initial_bearing_deg']:+.0f} deg). R1 leaves the image at "
        f"{cam['left_image_at']:.2f} s and is behind the camera (x_F <= 0) during "
        f"{_fmt_intervals(cam['behind_camera'])} (true positions: "
        f"{_fmt_intervals(tru['behind_camera'])}); |r| reaches d at "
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
        "| scenario | edge | s | predicted (m) | d/s - d (m) | measured (m) | last 5 s (m) | |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["as_predicted"]:
            verdict = "as predicted"
        elif not r["settled"]:
            verdict = "**not settled**"
        else:
            verdict = "**differs**" if r["predicted"] is not None else "settled"
        pred = f"{r['predicted']:+.3f}" if r["predicted"] is not None else "(two leaders)"
        lines.append(
            f"| {r['scenario']} ({r['duration']:g} s) | {r['edge']} | {r['focal_scale']:g} | "
            f"{pred} | {r['scaled']:+.3f} | {r['measured']:+.3f} | {r['last_min']:+.3f} to "
            f"{r['last_max']:+.3f} | {verdict} |"
        )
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


def _report(runs, recs: dict[str, Recording], metrics: dict[str, dict], analysis: dict) -> str:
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
        f"gamma = {single.shield.cbf_rate}, margin {single.shield.margin}, robust tightening "
        f"{single.shield.robust} sigma, exact QP solver; leader velocity by two-frame "
        "difference and odometry (Sec. 3.2).",
        "",
        "## The paper's outcomes beside ours",
        "",
        "| paper (Sec. 3.3) | measured | |",
        "|---|---|---|",
        f"| Nominal alone: h drops below 0 at the beginning (Fig. 4a) | h < 0 during "
        f"{_fmt_intervals(iv)} (with true positions instead of the camera: "
        f"{_fmt_intervals(analysis['fig4a']['truth']['h_negative'])}); min h = "
        f"{describe_barrier(metrics['single_nominal']['min_barrier'], 3)} | "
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
        *_fig4a_lines(analysis["fig4a"]),
        "- Eq. (13) as written (continuous time, no margin), its input held over a "
        f"{single.episode.dt} s step: "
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
        f"min h = {BARRIER_FLOOR:g} is the floor (a leader behind the camera, see above), not a "
        "measured value; 'behind camera' is the time some leader spent behind its follower's "
        "camera (x_F <= 0).",
        "",
        "| run | min h | violation fraction | final error (m) | RMS error (m) | interventions "
        "| behind camera (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in metrics.items():
        rec = recs[name]
        behind = float(behind_camera(rec)[1:].sum() * rec.config.episode.dt)
        lines.append(
            f"| {name} | {m['min_barrier']:.4g} | {m['violation_fraction']:.3f} | "
            f"{m['final_formation_error']:.3f} | {m['rms_formation_error']:.3f} | "
            f"{m['shield_interventions']} | {behind:.2f} |"
        )
    return "\n".join(lines) + "\n"
