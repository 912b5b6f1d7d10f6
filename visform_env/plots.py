"""Static figures of a recorded episode: trajectories, barrier values, formation errors.

These are the analogues of the paper's Figs. 2 to 6. Figures are built on
``matplotlib.figure.Figure`` (no pyplot state) and saved atomically.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Polygon, Wedge

from visform_env.core import FormationCore
from visform_env.io import save_figure
from visform_env.palette import ALERT, IN_VIEW, robot_colors

#: Barrier plots clip values below this (h -> -inf as a leader nears the camera plane).
BARRIER_PLOT_FLOOR = -1.0


def _robot_marker(ax, pose, color, size=0.35, zorder=5):
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    pts = np.array([[1.0, 0.0], [-0.6, 0.5], [-0.6, -0.5]]) * size
    pts = pts @ np.array([[c, s], [-s, c]]) + (x, y)
    ax.add_patch(Polygon(pts, closed=True, fc=color, ec="black", lw=0.6, zorder=zorder))


def _fov_wedge(ax, pose, reach: float, fov_deg: float, colour) -> None:
    """A camera's field of view: a faint fill and a fainter outline, so overlaps stay legible."""
    x, y, th = pose
    lo, hi = math.degrees(th) - fov_deg, math.degrees(th) + fov_deg
    ax.add_patch(Wedge((x, y), reach, lo, hi, fc=colour, alpha=FOV_ALPHA, ec="none"))
    ax.add_patch(Wedge((x, y), reach, lo, hi, fc="none", ec=colour, alpha=0.3, lw=0.6))


def _edges(core: FormationCore):
    for fi, agent in enumerate(core.agents):
        for s in range(2):
            if core.slot_mask[fi, s]:
                yield fi, s, f"{agent}\u2192{core.names[core.slot_leaders[fi, s]]}"


#: FOV wedges are drawn this transparent (with a fainter outline): several overlap.
FOV_ALPHA = 0.06


def plot_trajectory(
    rec,
    path: str | Path,
    b: int = 0,
    snapshots: Sequence[float] = (),
    title: str = "",
    fov_snapshots: Sequence[float] | None = None,
) -> Path:
    """World paths; at each snapshot time the robots and the formation edges, and at each of
    ``fov_snapshots`` (default: every snapshot) the followers' FOV wedges (red where a leader
    is out of view), each reaching a little past that follower's farthest desired leader."""
    core = FormationCore(rec.config)
    n = int(rec.length[b])
    poses = rec.poses[: n + 1, b]
    colors = robot_colors(core.n_robots)
    fig = Figure(figsize=(6.4, 5.6))
    ax = fig.add_subplot()
    for r, name in enumerate(core.names):
        ax.plot(
            poses[:, r, 0],
            poses[:, r, 1],
            color=colors[r],
            lw=1.2 if r == core.leader else 1.0,
            ls="--" if r == core.leader else "-",
            label=name,
        )
    fov = rec.config.camera.fov_deg
    snapshots = tuple(snapshots) or (0.0,)
    fov_steps = {
        int(np.clip(round(ts / core.dt), 0, n))
        for ts in (snapshots if fov_snapshots is None else fov_snapshots)
    }
    for ts in snapshots:
        k = int(np.clip(round(ts / core.dt), 0, n))
        for r in range(core.n_robots):
            _robot_marker(ax, poses[k, r], colors[r])
        for fi, i in enumerate(core.followers):
            if k in fov_steps:
                lost = bool(np.any(~rec.visible[k, b, fi] & core.slot_mask[fi]))
                reach = 1.15 * float(core.slot_distance[fi][core.slot_mask[fi]].max())
                _fov_wedge(ax, poses[k, i], reach, fov, ALERT if lost else IN_VIEW)
            for s in range(2):
                if core.slot_mask[fi, s]:
                    j = core.slot_leaders[fi, s]
                    ax.plot(
                        *zip(poses[k, i, :2], poses[k, j, :2], strict=True),
                        color="0.5",
                        lw=0.7,
                        ls=":",
                    )
        lead = poses[k, core.leader]
        label = "start" if k == 0 else f"after {rec.t[k]:.0f} s"
        ax.annotate(label, lead[:2], xytext=(6, 6), textcoords="offset points", fontsize=8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title or f"{rec.config.name}: trajectories")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_barrier(rec, path: str | Path, b: int = 0, title: str = "") -> Path:
    """True h (eq. 12) per edge over time; the safe range is [0, 1]."""
    core = FormationCore(rec.config)
    n = int(rec.length[b])
    t = rec.t[: n + 1]
    fig = Figure(figsize=(6.4, 3.6))
    ax = fig.add_subplot()
    clipped, lowest = False, 0.0
    for fi, s, label in _edges(core):
        h = rec.barrier[: n + 1, b, fi, s]
        clipped |= bool(np.any(h < BARRIER_PLOT_FLOOR))
        lowest = min(lowest, float(h.min()))
        ax.plot(t, np.maximum(h, BARRIER_PLOT_FLOOR), lw=1.2, label=f"h {label}")
    ax.axhline(0.0, color=ALERT, lw=0.8, ls="--")
    ax.set_ylim(max(BARRIER_PLOT_FLOOR, lowest) - 0.1, 1.05)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("barrier h")
    if clipped:
        ax.text(
            0.99,
            0.02,
            f"values below {BARRIER_PLOT_FLOOR:g} drawn at {BARRIER_PLOT_FLOOR:g}",
            transform=ax.transAxes,
            ha="right",
            va="bottom",
            fontsize=7,
            color="0.4",
        )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right" if not clipped else "center right")
    ax.set_title(title or f"{rec.config.name}: barrier values")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_formation_error(rec, path: str | Path, b: int = 0, title: str = "") -> Path:
    """``||r|| - d`` per edge over time."""
    core = FormationCore(rec.config)
    n = int(rec.length[b])
    t = rec.t[: n + 1]
    fig = Figure(figsize=(6.4, 3.6))
    ax = fig.add_subplot()
    for fi, s, label in _edges(core):
        ax.plot(t, rec.formation_error[: n + 1, b, fi, s], lw=1.2, label=f"e {label}")
    ax.axhline(0.0, color="0.3", lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("||r|| - d (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or f"{rec.config.name}: formation error")
    fig.tight_layout()
    return save_figure(fig, path)
