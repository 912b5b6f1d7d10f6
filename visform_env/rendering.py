"""Rendering: a top-down world view beside what every follower's camera sees.

``Renderer`` draws one copy of a ``SimState`` into a matplotlib ``Figure`` on its own Agg canvas
(pyplot is never touched for ``rgb_array``), so it works headless and leaves the user's pyplot
state alone. Artists are created once and updated in place; everything that does not change
from frame to frame (axes, ticks, image rectangles, the barrier's level set, the colour bar) is
rendered once into a cached background that each frame restores before drawing the moving
artists on top (blitting). The world view's limits follow the robots with hysteresis (and
take in the leader's whole path when it is compact, as on the paper's circle); only on frames
where they move is the world view's part of the background redrawn. ``fix_view`` pins them to
a box around given points instead: an animation of a recorded episode passes every pose of it,
so its axes never move (``visform render`` does).

Left: the world, robots as oriented triangles (the leader R1 in black), each follower's camera
field of view (half-angle ``camera.fov_deg``), the formation graph's edges follower -> leader
coloured by ``|formation error|`` on a fixed 0..1 m scale, the leader's path (bold) and the
followers' paths (faint). Right, one panel per follower: its image in centred pixels (eq. 6,
``n`` pointing down), the zero level set of the barrier, eq. (12), dashed, the measured feature
points (filled, what the follower's detector reports, with noise, dropout and delay) and where
they truly are (hollow; clipped to the image border, direction kept, when in front of the camera
but outside the image). The panel title gives the true barrier values.

``save_gif`` writes frames to an animated GIF atomically.

Over 400 lines because ``Renderer`` is one object: the world view and the camera panels share
one figure, one cached background and one blitting pass, and splitting them would hand the
figure's layout and artists across a module boundary.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib as mpl
import numpy as np
from matplotlib import patheffects
from matplotlib.artist import Artist
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Polygon, Rectangle

from visform_env.bodies import robot_gaps
from visform_env.camera import project
from visform_env.core import FormationCore, SimState
from visform_env.io import atomic_write
from visform_env.palette import ALERT, IMAGE_PLANE, LEADER, follower_color
from visform_env.trajectories import leader_state

#: |formation error| (m) at the red end of the edge colour scale (green is 0).
ERROR_SCALE = 1.0
ERROR_CMAP = "RdYlGn_r"
#: Most followers the camera grid lays out (3 x 3); more are refused rather than drawn illegibly.
MAX_PANELS = 9

# Layout, inches.
_HEIGHT = 6.5
_WORLD = 5.5
_LEFT = 0.65
_BOTTOM = 0.5
_CBAR_GAP, _CBAR_W, _CBAR_LABELS = 0.12, 0.14, 0.62
_CAM_GAP = 0.25
_CAM_TITLE = 0.3
_CAM_PAD = 0.06
_CAM_MAX_H = 2.6
_LEGEND_H = 0.4
_RIGHT = 0.2
# Image panels show this much beyond the image so markers clipped to the border stay visible.
_IMAGE_MARGIN = 1.06
# World view: extra margin around the robots (in units of the largest desired distance), the
# inner band a robot may enter before the limits move, and the per-frame approach rate.
_VIEW_MARGIN = 0.45
_VIEW_INNER = 0.15
_VIEW_RATE = 0.35
_VIEW_TOL = 0.02
_VIEW_LOOKAHEAD = 2.0  # s


def _is_interactive_backend(backend: str) -> bool:
    try:
        from matplotlib.backends import BackendFilter, backend_registry
    except ImportError:  # matplotlib < 3.9
        from matplotlib import rcsetup

        return backend.lower() in {b.lower() for b in rcsetup.interactive_bk}
    return backend.lower() in backend_registry.list_builtin(BackendFilter.INTERACTIVE)


def _interactive_pyplot():
    """pyplot if its backend can open a window, else None (headless: draw silently)."""
    backend = mpl.get_backend()  # resolves the automatic choice (Agg without a display)
    if not _is_interactive_backend(backend):
        return None
    import matplotlib.pyplot as plt

    return plt


def _superellipse(a: float, b: float, k: int, n: int = 240) -> np.ndarray:
    """Points of |m/a|^k + |n/b|^k = 1, the zero level set of eq. (12)."""
    s = np.linspace(0.0, 2.0 * math.pi, n)
    c, si = np.cos(s), np.sin(s)
    return np.stack(
        (a * np.sign(c) * np.abs(c) ** (2.0 / k), b * np.sign(si) * np.abs(si) ** (2.0 / k)), 1
    )


def _fmt_barrier(h: float, in_front: bool) -> str:
    if not in_front:  # eq. (6) does not exist there; the core reports BARRIER_FLOOR
        return "behind"
    if h < -9.99:  # h falls like a k-th power outside the image: digits say nothing
        return "< -10"
    return f"{h:+.2f}"


def _render_text(text: str, dpi: int, **props) -> np.ndarray:
    """``text`` rendered once by Agg onto a transparent background, ``(h, w, 4)`` uint8."""
    fig = Figure(figsize=(4, 1), dpi=dpi)
    fig.patch.set_alpha(0.0)
    canvas = FigureCanvasAgg(fig)
    t = fig.text(0.02, 0.1, text, ha="left", va="bottom", **props)
    canvas.draw()
    bb = t.get_window_extent(canvas.get_renderer())
    buf = np.asarray(canvas.buffer_rgba())
    top = buf.shape[0]
    x0, x1 = math.floor(bb.x0), math.ceil(bb.x1)
    y0, y1 = math.floor(bb.y0), math.ceil(bb.y1)
    # Agg's draw_image takes rows bottom-up
    return np.ascontiguousarray(buf[top - y1 : top - y0, x0:x1][::-1])


class _Label(Artist):
    """A fixed string pasted at a data position: rendered once, then a bitmap copy per frame,
    several times cheaper than redrawing a ``Text``."""

    def __init__(self, ax, text: str, ha: str = "left", va: str = "bottom", **props):
        super().__init__()
        self.set_figure(ax.figure)
        self.set_transform(ax.transData)
        self.set_clip_box(ax.bbox)
        self._image = _render_text(text, int(ax.figure.dpi), **props)
        self._xy = (0.0, 0.0)
        self._ha, self._va = ha, va

    def set_position(self, xy) -> None:
        self._xy = (float(xy[0]), float(xy[1]))

    def set_alignment(self, ha: str, va: str) -> None:
        self._ha, self._va = ha, va

    def draw(self, renderer) -> None:
        if not self.get_visible():
            return
        x, y = self.get_transform().transform(self._xy)
        h, w = self._image.shape[:2]
        x -= {"left": 0.0, "center": w / 2, "right": w}[self._ha]
        y -= {"bottom": 0.0, "center": h / 2, "top": h}[self._va]
        gc = renderer.new_gc()
        gc.set_clip_rectangle(self.get_clip_box())
        renderer.draw_image(gc, round(x), round(y), self._image)
        gc.restore()


class Renderer:
    """Frames of one scenario; ``draw`` returns an ``(H, W, 3)`` uint8 image.

    ``human=True`` also shows each frame in a window when pyplot's backend is interactive, and
    draws silently otherwise (no warning); the window shows the rendered frame. ``dpi`` scales
    the frame (80: 876 x 520 pixels for up to three followers, 1168 x 520 for nine); ``size``
    is ``(H, W)``.
    """

    def __init__(self, core: FormationCore, human: bool = False, dpi: int = 80):
        if not (isinstance(dpi, int) and 20 <= dpi <= 400):
            raise ValueError(f"dpi: expected an integer in [20, 400], got {dpi!r}")
        if core.n_followers > MAX_PANELS:
            raise ValueError(
                f"rendering lays out at most {MAX_PANELS} camera panels, the scenario has "
                f"{core.n_followers} followers"
            )
        self.core = core
        self.dpi = dpi
        self.human = human
        self._colours = self._robot_colours()
        self._d_max = float(np.max(core.slot_distance[core.slot_mask]))
        self._planned = self._planned_path()
        self._view: np.ndarray | None = None  # (cx, cy, half) of the world view
        self._fixed: np.ndarray | None = None  # the view fix_view pinned, if any
        self._background = None
        self._build_figure()
        self._window = None
        self._plt = _interactive_pyplot() if human else None

    # ------------------------------------------------------------------ setup

    def _robot_colours(self) -> list[str]:
        colours = [LEADER] * self.core.n_robots
        for fi, i in enumerate(self.core.followers):
            colours[i] = follower_color(fi)
        return colours

    def _planned_path(self) -> np.ndarray:
        core = self.core
        t = np.linspace(0.0, core.max_steps * core.dt, 400)
        pos, _, _ = leader_state(core.config.leader, t)
        return pos

    def _grid(self) -> tuple[int, int]:
        f = self.core.n_followers
        cols = 1 if f <= 3 else (2 if f <= 6 else 3)
        return cols, math.ceil(f / cols)

    def _build_figure(self) -> None:
        core = self.core
        intr = core.intr_true
        aspect = intr.a / intr.b
        cols, rows = self._grid()
        avail = _HEIGHT - _CAM_PAD - _LEGEND_H
        cam_h = min(avail / rows - _CAM_TITLE - _CAM_PAD, _CAM_MAX_H)
        cam_w = cam_h * aspect
        cam_x0 = _LEFT + _WORLD + _CBAR_GAP + _CBAR_W + _CBAR_LABELS + _CAM_GAP
        width = cam_x0 + cols * cam_w + (cols - 1) * _CAM_GAP + _RIGHT
        # even pixel sizes (video encoders want them) and exact inch sizes for the layout
        px_w = 2 * math.ceil(width * self.dpi / 2)
        px_h = 2 * math.ceil(_HEIGHT * self.dpi / 2)
        W, H = px_w / self.dpi, px_h / self.dpi
        self.fig = Figure(figsize=(W, H), dpi=self.dpi, facecolor="white")
        self.canvas = FigureCanvasAgg(self.fig)
        self.size = (px_h, px_w)
        self._animated: list = []
        self._cam_artists: list = []
        self._moving = False

        def box(x: float, y: float, w: float, h: float) -> list[float]:
            return [x / W, y / H, w / W, h / H]

        world_y = _BOTTOM
        # blanks the world view with its tick labels before a redraw of its limits
        self._world_blank = Rectangle(
            (0, 0),
            (_LEFT + _WORLD + _CBAR_GAP / 2) / W,
            1.0,
            transform=self.fig.transFigure,
            fc="white",
            ec="none",
        )
        self._world_blank.set_figure(self.fig)
        self.ax_world = self.fig.add_axes(box(_LEFT, world_y, _WORLD, _WORLD))
        cax = self.fig.add_axes(box(_LEFT + _WORLD + _CBAR_GAP, world_y, _CBAR_W, 0.45 * _WORLD))
        grid_h = rows * (cam_h + _CAM_TITLE + _CAM_PAD)
        grid_top = _LEGEND_H + (avail + grid_h) / 2
        self.ax_cams = []
        for fi in range(core.n_followers):
            r, c = divmod(fi, cols)
            y = grid_top - (r + 1) * (cam_h + _CAM_TITLE + _CAM_PAD) + _CAM_PAD
            self.ax_cams.append(
                self.fig.add_axes(box(cam_x0 + c * (cam_w + _CAM_GAP), y, cam_w, cam_h))
            )
        self._build_world(cax)
        for fi, ax in enumerate(self.ax_cams):
            self._build_camera(fi, ax)
        handles = [
            Line2D([], [], ls="", marker="o", mfc="0.3", mec="0.3", ms=7),
            Line2D([], [], ls="", marker="o", mfc="none", mec="0.3", mew=1.5, ms=9),
            Line2D([], [], ls="--", color="0.45", lw=1.2),
        ]
        labels = ["measured", "true", f"barrier h = 0 (k = {core.k})"]
        self.fig.legend(
            handles,
            labels,
            loc="center",
            ncol=3,
            fontsize=8,
            frameon=False,
            bbox_to_anchor=box(cam_x0, 0.0, W - cam_x0 - _RIGHT, _LEGEND_H),
            handletextpad=0.4,
            columnspacing=1.2,
        )

        world = [
            Line2D([], [], color=LEADER, lw=1.8, alpha=0.85),
            Line2D([], [], color="0.6", ls=":", lw=1.0),
            Line2D([], [], color=follower_color(0), lw=1.1, alpha=0.45),
            Patch(fc=follower_color(0), ec=follower_color(0), alpha=0.15, lw=0.8),
        ]
        self.fig.legend(
            world,
            [f"{core.names[core.leader]} path", "planned", "follower\npath", "camera\nFOV"],
            loc="upper left",
            fontsize=7,
            frameon=False,
            bbox_to_anchor=box(_LEFT + _WORLD + _CBAR_GAP / 2, _BOTTOM, 1.0, _WORLD),
            borderaxespad=0.0,
            handlelength=1.6,
            handletextpad=0.4,
            labelspacing=0.8,
        )

    def _anim(self, artist):
        artist.set_animated(True)
        self._animated.append(artist)
        return artist

    def _build_world(self, cax) -> None:
        core, ax = self.core, self.ax_world
        ax.set_aspect("auto")  # the axes box is square and so are the limits
        ax.tick_params(labelsize=8)
        ax.set_xlabel("x (m)", fontsize=9, labelpad=2)
        ax.set_ylabel("y (m)", fontsize=9, labelpad=2)
        ax.grid(True, color="0.92", lw=0.8, zorder=0)
        ax.set_axisbelow(True)
        ax.plot(*self._planned.T, ls=":", color="0.6", lw=1.0, zorder=1)
        self._unit_shape = np.array([[0.6, 0.0], [-0.4, 0.38], [-0.25, 0.0], [-0.4, -0.38]])
        self._fov = math.radians(core.config.camera.fov_deg)
        self._fov_radius = 1.3 * self._d_max
        self._fov_patches = []
        fov_alpha = 0.09 if core.n_followers <= 3 else 0.05  # many wedges overlap
        for i in core.followers:
            colour = self._colours[i]
            p = Polygon(
                np.zeros((3, 2)),
                closed=True,
                fc=colour,
                ec=colour,
                alpha=fov_alpha,
                lw=0.8,
                zorder=2,
            )
            ax.add_patch(p)
            self._fov_patches.append(self._anim(p))
        self._trails = []
        for i in range(core.n_robots):
            lead = i == core.leader
            (line,) = ax.plot(
                [],
                [],
                color=self._colours[i],
                lw=1.8 if lead else 1.1,
                alpha=0.85 if lead else 0.45,
                zorder=3,
            )
            self._trails.append(self._anim(line))
        self.norm = Normalize(0.0, ERROR_SCALE)
        self.cmap = mpl.colormaps[ERROR_CMAP]
        fol, lead = np.nonzero(core.slot_mask)
        self._edge_follower = core.followers[fol]
        self._edge_leader = core.slot_leaders[fol, lead]
        self._edge_slot = (fol, lead)
        self._edges = self._anim(LineCollection([], linewidths=2.6, capstyle="round", zorder=4))
        self._edges.set_cmap(self.cmap)
        self._edges.set_norm(self.norm)
        ax.add_collection(self._edges)
        self._robots, self._labels, self._bodies = [], [], []
        halo = [patheffects.withStroke(linewidth=2.5, foreground="white")]
        for i, name in enumerate(core.names):
            colour = self._colours[i]
            # the body to scale ([bodies]); its outline turns red while it overlaps another
            body = Circle((0.0, 0.0), core.radius[i], fc=colour, ec=colour, alpha=0.35, lw=1.0,
                          zorder=5)  # fmt: skip
            ax.add_patch(body)
            self._bodies.append(self._anim(body))
            p = Polygon(self._unit_shape, closed=True, fc=colour, ec="white", lw=0.8, zorder=6)
            ax.add_patch(p)
            self._robots.append(self._anim(p))
            label = _Label(ax, name, fontsize=9, color=colour, fontweight="bold", path_effects=halo)
            self._labels.append(self._anim(label))
        self._title = self._anim(
            ax.text(0.0, 1.015, "", transform=ax.transAxes, fontsize=11, ha="left", va="bottom")
        )
        cb = self.fig.colorbar(ScalarMappable(self.norm, self.cmap), cax=cax, extend="max")
        cb.set_label("|formation error| (m)", fontsize=8, labelpad=3)
        cb.ax.tick_params(labelsize=7)

    def _build_camera(self, fi: int, ax) -> None:
        core = self.core
        intr = core.intr_true
        a, b = intr.a, intr.b
        i = core.followers[fi]
        colour = self._colours[i]
        ax.set_xlim(-_IMAGE_MARGIN * a, _IMAGE_MARGIN * a)
        ax.set_ylim(_IMAGE_MARGIN * b, -_IMAGE_MARGIN * b)  # n points down
        ax.set_aspect("auto")
        ax.set_axis_off()
        ax.add_patch(Rectangle((-a, -b), 2 * a, 2 * b, fc=IMAGE_PLANE, ec=colour, lw=2.0, zorder=0))
        ax.plot([-a, a], [0, 0], color="0.85", lw=0.6, zorder=1)
        ax.plot([0, 0], [-b, b], color="0.85", lw=0.6, zorder=1)
        ax.plot(*_superellipse(a, b, core.k).T, ls="--", color="0.45", lw=1.2, zorder=2)
        slots = []
        for s in range(2):
            if not core.slot_mask[fi, s]:
                slots.append(None)
                continue
            j = core.slot_leaders[fi, s]
            lc = self._colours[j]
            (meas,) = ax.plot(
                [],
                [],
                ls="",
                marker="o",
                ms=8,
                mfc=lc,
                mec="white",
                mew=0.8,
                zorder=5,
                clip_on=False,
            )
            (true,) = ax.plot(
                [],
                [],
                ls="",
                marker="o",
                ms=12,
                mfc="none",
                mec=lc,
                mew=1.6,
                zorder=4,
                clip_on=False,
            )
            label = _Label(ax, core.names[j], fontsize=8, color=lc, fontweight="bold")
            note = ax.text(
                0,
                0.45 * b + 0.22 * b * s,
                "",
                fontsize=8,
                color=ALERT,
                ha="center",
                va="center",
                zorder=6,
            )
            slots.append(tuple(self._anim(x) for x in (meas, true, label, note)))
        bbox = ax.get_position()
        pad = 0.05 * _CAM_TITLE / self.fig.get_figheight()
        wide = self._grid()[0] == 1
        name = f"{core.names[i]} camera" if wide else core.names[i]
        self.fig.text(
            bbox.x0,
            bbox.y1 + pad,
            name,
            fontsize=10,
            color=colour,
            fontweight="bold",
            ha="left",
            va="bottom",
        )
        title = self.fig.text(
            bbox.x1, bbox.y1 + pad, "", fontsize=9 if wide else 8, ha="right", va="bottom"
        )
        self._cam_artists.append((slots, self._anim(title)))

    # ------------------------------------------------------------------ world limits

    def _margin(self) -> float:
        return _VIEW_MARGIN * self._d_max + 0.5

    def fix_view(self, points: np.ndarray | None) -> None:
        """Pin the world view to the square box around ``points`` (``(..., 2)`` world
        positions, e.g. every pose of an episode) for every later frame; ``None`` lets it
        follow the robots again."""
        if points is None:
            self._fixed = None
            return
        pts = np.asarray(points, dtype=float)
        if pts.ndim < 2 or pts.shape[-1] != 2 or pts.size == 0:
            raise ValueError(f"points: expected world positions of shape (..., 2), got {pts.shape}")
        pts = pts.reshape(-1, 2)
        if not np.all(np.isfinite(pts)):
            raise ValueError("points: expected finite world positions, got NaN or inf")
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        self._fixed = np.array([*(lo + hi) / 2, np.max(hi - lo) / 2 + self._margin()])

    def _update_view(self, pos: np.ndarray, ahead: np.ndarray, reset: bool) -> bool:
        """Move the world view towards a square box around the robots and the leader's whole
        path when that is compact, else around the robots and ``ahead``, where the leader is
        heading (or to the view ``fix_view`` pinned). Returns whether the limits changed."""
        margin = self._margin()
        lo, hi = pos.min(axis=0), pos.max(axis=0)
        path_lo, path_hi = self._planned.min(axis=0), self._planned.max(axis=0)
        if np.max(path_hi - path_lo) <= 4.0 * self._d_max + 2.0:
            lo, hi = np.minimum(lo, path_lo), np.maximum(hi, path_hi)
        else:
            lo, hi = np.minimum(lo, ahead), np.maximum(hi, ahead)
        target = np.array([*(lo + hi) / 2, np.max(hi - lo) / 2 + margin])
        view = self._view
        if self._fixed is not None:
            new = self._fixed
        elif view is None or reset:
            new = target
        else:
            inner = view[2] - _VIEW_INNER * margin
            outside = np.any(np.abs(pos - view[:2]) > inner)
            off = np.max(np.abs(target - view)) / view[2]
            if not (outside or target[2] < 0.7 * view[2] or (self._moving and off > _VIEW_TOL)):
                self._moving = False
                return False
            self._moving = True
            new = view + _VIEW_RATE * (target - view)
            # never let a robot leave the view while the limits catch up
            need = np.max(np.abs(pos - new[:2])) + 0.5 * margin
            new[2] = max(new[2], need)
            if off <= _VIEW_TOL:
                new, self._moving = target, False
        if self._view is not None and np.allclose(new, self._view, rtol=0, atol=1e-9):
            return False
        self._view = new
        cx, cy, half = new
        self.ax_world.set_xlim(cx - half, cx + half)
        self.ax_world.set_ylim(cy - half, cy + half)
        return True

    # ------------------------------------------------------------------ drawing

    def draw(self, state: SimState, trail: np.ndarray, index: int = 0) -> np.ndarray:
        """Render copy ``index`` of ``state``; ``trail`` ``(T, R, 3)`` are its world poses so far
        (oldest first). Returns the frame, ``(H, W, 3)`` uint8."""
        core = self.core
        if not 0 <= index < state.num_envs:
            raise ValueError(f"index: expected 0 <= index < {state.num_envs}, got {index}")
        trail = np.asarray(trail, dtype=float)
        if trail.ndim != 3 or trail.shape[1:] != (core.n_robots, 3):
            raise ValueError(
                f"trail: expected shape (T, {core.n_robots}, 3) of world poses, got {trail.shape}"
            )
        poses = state.poses[index]
        reset = trail.shape[0] <= 1 or state.steps[index] == 0
        lead = core.leader
        ahead = poses[lead, :2] + _VIEW_LOOKAHEAD * state.vel_world[index, lead]
        if self._background is None:
            self._update_view(poses[:, :2], ahead, reset=True)
            self.canvas.draw()  # animated artists are skipped: this is the static background
            self._background = self.canvas.copy_from_bbox(self.fig.bbox)
        elif self._update_view(poses[:, :2], ahead, reset):
            # only the world view's limits changed: redraw its part of the background
            renderer = self.canvas.get_renderer()
            self.canvas.restore_region(self._background)
            self._world_blank.draw(renderer)
            self.ax_world.draw(renderer)
            self._background = self.canvas.copy_from_bbox(self.fig.bbox)
        self._update_world(state, trail, index)
        self._update_cameras(state, index)
        self.canvas.restore_region(self._background)
        renderer = self.canvas.get_renderer()
        for artist in self._animated:
            if artist.get_visible():
                artist.draw(renderer)
        frame = np.asarray(self.canvas.buffer_rgba())[..., :3].copy()
        if self.human and self._plt is not None:
            self._show(frame)
        return frame

    def _update_world(self, state: SimState, trail: np.ndarray, index: int) -> None:
        core = self.core
        poses = state.poses[index]
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        rot = np.stack((np.stack((c, -s), -1), np.stack((s, c), -1)), -2)  # (R, 2, 2)
        # robots a fixed fraction of the view, but never smaller than the formation suggests
        length = max(0.12 * self._d_max, 0.05 * self._view[2])
        shapes = np.einsum("rij,pj->rpi", rot, length * self._unit_shape) + poses[:, None, :2]
        offset = 0.55 * length
        overlap = robot_gaps(poses, core.radius).min(axis=-1) < 0.0
        for i in range(core.n_robots):
            self._bodies[i].set_center(poses[i, :2])
            self._bodies[i].set_edgecolor(ALERT if overlap[i] else self._colours[i])
            self._robots[i].set_xy(shapes[i])
            x, y = poses[i, :2]
            self._labels[i].set_position((x + offset, y + offset))
            if trail.shape[0]:
                self._trails[i].set_data(trail[:, i, 0], trail[:, i, 1])
            else:
                self._trails[i].set_data([], [])
        ang = np.linspace(-self._fov, self._fov, 25)
        for fi, i in enumerate(core.followers):
            x, y, th = poses[i]
            arc = np.stack((np.cos(th + ang), np.sin(th + ang)), 1) * self._fov_radius
            self._fov_patches[fi].set_xy(np.vstack(([x, y], arc + [x, y])))
        seg = np.stack((poses[self._edge_follower, :2], poses[self._edge_leader, :2]), 1)
        self._edges.set_segments(seg)
        self._edges.set_array(np.abs(state.formation_error[index][self._edge_slot]))
        self._title.set_text(f"{core.config.name}    t = {state.t[index]:.2f} s")

    def _update_cameras(self, state: SimState, index: int) -> None:
        core = self.core
        intr = core.intr_true
        a, b = intr.a, intr.b
        meas, seen = core.measurement(state)
        meas, seen = meas[index], seen[index]
        true_px, in_front = project(state.rel_body[index], intr)
        visible = state.visible[index]
        for fi, (slots, title) in enumerate(self._cam_artists):
            parts, bad = [], False
            for s, arts in enumerate(slots):
                if arts is None:
                    continue
                m_art, t_art, label, note = arts
                name = core.names[core.slot_leaders[fi, s]]
                h = float(state.barrier[index, fi, s])
                bad |= h < 0
                parts.append(f"h({name}) {_fmt_barrier(h, bool(in_front[fi, s]))}")
                anchor = None  # the name goes by the measured point, else by the true one
                if in_front[fi, s]:
                    px = true_px[fi, s]
                    anchor = px / max(abs(px[0]) / a, abs(px[1]) / b, 1.0)
                    t_art.set_data(anchor[:1], anchor[1:])
                if seen[fi, s]:
                    anchor = meas[fi, s]
                    m_art.set_data(anchor[:1], anchor[1:])
                m_art.set_visible(bool(seen[fi, s]))
                t_art.set_visible(bool(in_front[fi, s]))
                label.set_visible(anchor is not None)
                if anchor is not None:
                    # above right of the point, flipped where it would leave the panel
                    right = anchor[0] > 0.55 * a
                    below = anchor[1] < -0.75 * b
                    label.set_alignment("right" if right else "left", "top" if below else "bottom")
                    dx = -0.06 * a if right else 0.06 * a
                    dy = 0.06 * b if below else -0.06 * b
                    label.set_position((anchor[0] + dx, anchor[1] + dy))
                if seen[fi, s]:
                    note.set_visible(False)
                else:
                    if visible[fi, s] and state.occluded[index, fi, s]:
                        text = f"{name} occluded"
                    elif visible[fi, s]:
                        text = f"{name} not detected"
                    elif in_front[fi, s]:
                        text = f"{name} out of view"
                    else:
                        text = f"{name} out of view (behind)"
                    note.set_text(text)
                    note.set_visible(True)
            title.set_text("   ".join(parts))
            title.set_color(ALERT if bad else "black")

    def _show(self, frame: np.ndarray) -> None:
        plt = self._plt
        if self._window is None:
            h, w = frame.shape[:2]
            fig = plt.figure(figsize=(w / self.dpi, h / self.dpi), dpi=self.dpi)
            ax = fig.add_axes([0, 0, 1, 1])
            ax.set_axis_off()
            self._window = (fig, ax.imshow(frame, interpolation="nearest"))
            plt.show(block=False)
        fig, image = self._window
        if not plt.fignum_exists(fig.number):  # the user closed the window
            return
        image.set_data(frame)
        fig.canvas.draw_idle()
        plt.pause(1e-3)

    def close(self) -> None:
        """Close the window (human mode); a later ``draw`` starts from a fresh background."""
        if self._window is not None and self._plt is not None:
            self._plt.close(self._window[0])
        self._window = None
        self._background = None


def save_gif(frames: Sequence[np.ndarray], path: str | Path, fps: int = 20) -> Path:
    """Write ``frames`` (each ``(H, W, 3)`` uint8, all one shape) as a GIF looping forever.

    Atomic: the GIF is written to a temporary file beside ``path`` and renamed over it, so an
    existing file is replaced only by a complete one. Pillow merges consecutive identical
    frames into one longer frame. Returns the path.
    """
    from PIL import Image

    path = Path(path)
    if isinstance(fps, bool) or not isinstance(fps, (int, np.integer)) or not 1 <= fps <= 100:
        raise ValueError(f"fps: expected an integer in [1, 100], got {fps!r}")
    frames = list(frames)
    if not frames:
        raise ValueError("frames: expected at least one frame, got none")
    shape = None
    images = []
    for k, f in enumerate(frames):
        arr = np.asarray(f)
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
            raise ValueError(
                f"frames[{k}]: expected an (H, W, 3) uint8 image, got shape {arr.shape} "
                f"dtype {arr.dtype}"
            )
        if shape is not None and arr.shape != shape:
            raise ValueError(f"frames[{k}]: shape {arr.shape} differs from frames[0] {shape}")
        shape = arr.shape
        images.append(Image.fromarray(arr))
    if not path.parent.is_dir():
        raise ValueError(f"path: directory {str(path.parent)!r} does not exist")
    return atomic_write(
        path,
        lambda fh: images[0].save(
            fh,
            format="GIF",
            save_all=True,
            append_images=images[1:],
            duration=round(1000 / fps),
            loop=0,
        ),
        mode="wb",
    )
