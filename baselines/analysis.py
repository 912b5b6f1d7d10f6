"""The analyses behind ``visform reproduce``'s explanations (REPRODUCTION.md).

Fig. 4a: the nominal controller run on the true relative positions (``TrueNominal``) as well as
on the camera, to tell the controller's doing from the estimator's, and where the leader is
behind the camera. Calibration: the steady state a follower settles in when its camera's focal
length is assumed ``s`` times the true one (``calibrated_steady_state``), the triangle's R3
steady states (``follower_steady_states``), and the measured final errors beside them.
"""

from __future__ import annotations

import math

import numpy as np

from visform.baselines.nominal import NominalController, nominal_input
from visform.baselines.rollout import Recording
from visform.safety.barrier import BARRIER_FLOOR, barrier_point
from visform_env.camera import relative_body
from visform_env.config import ScenarioConfig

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


def negative_intervals(rec: Recording, fi: int, s: int) -> list[tuple[float, float]]:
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


def fmt_intervals(iv: list[tuple[float, float]]) -> str:
    return ", ".join(f"{a:.2f}-{b:.2f} s" for a, b in iv) or "none"


def edge_min(rec: Recording) -> dict[str, float]:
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


def edge_final(rec: Recording, last_s: float = 5.0) -> dict[str, tuple[float, float]]:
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
                tail = e[max(0, n - int(round(last_s / cfg.drive().dt))) :]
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


def r3_unsettled(recs: dict[str, Recording]) -> dict:
    """Why R3 does not settle with a miscalibrated camera: its errors per 10 s of the long run
    at focal scale 0.8; at the end of the 30 s run how close R1 came and how much the shield
    was steering R3; and R3's steady states (``triangle_r3_steady_states``) per focal scale."""
    from visform.safety.filter import shield_active

    long = recs["triangle_cbf_focal0.8_long"]
    rec = recs["triangle_cbf_focal0.8"]
    n, dt = int(rec.length[0]), rec.config.drive().dt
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

