"""Rendering: rgb_array frames, human mode without a display, GIF export, PettingZoo's render
test."""

from __future__ import annotations

import copy
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageSequence

import visform_env
from visform_env.core import FormationCore
from visform_env.rendering import Renderer, save_gif

ROOT = Path(__file__).resolve().parents[1]


def _rollout(env, steps: int, seed: int = 0) -> list[np.ndarray]:
    """Frames after reset and after each of ``steps`` random steps."""
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    frames = [env.render()]
    for _ in range(steps):
        if not env.agents:
            break
        env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
        frames.append(env.render())
    return frames


def _check_frames(frames: list) -> None:
    shape = frames[0].shape
    for f in frames:
        assert isinstance(f, np.ndarray)
        assert f.dtype == np.uint8
        assert f.ndim == 3 and f.shape[2] == 3
        assert f.shape == shape
        assert f.min() < f.max()  # not a constant image


@pytest.fixture(scope="module")
def triangle_frames() -> list[np.ndarray]:
    env = visform_env.parallel_env("paper_triangle", render_mode="rgb_array")
    try:
        return _rollout(env, 8)
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["paper_single", "paper_triangle"])
def test_rgb_array_frames(scenario, triangle_frames):
    if scenario == "paper_triangle":
        frames = triangle_frames
    else:
        env = visform_env.parallel_env(scenario, render_mode="rgb_array")
        frames = _rollout(env, 5)
        env.close()
    _check_frames(frames)
    # the time in the title and the moving robots change the picture every step
    assert not np.array_equal(frames[0], frames[-1])
    assert frames[0].shape[0] % 2 == 0 and frames[0].shape[1] % 2 == 0


def test_frames_after_reset_match():
    """The same seed gives the same frames, also after an episode on the same renderer."""
    env = visform_env.parallel_env("paper_triangle", render_mode="rgb_array")
    first = _rollout(env, 3, seed=1)
    _rollout(env, 12, seed=2)
    again = _rollout(env, 3, seed=1)
    env.close()
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)


def test_renderer_batched_copy_and_lost_leader():
    """A copy other than 0 of a batched state, with leaders out of view and dropped frames."""
    env = visform_env.parallel_env(
        "paper_triangle", overrides={"noise.dropout": 0.5, "noise.pixel_std": 1.0}
    )
    core = FormationCore(env.config)
    state = core.new_state(3)
    rngs = [np.random.default_rng(s) for s in range(3)]
    core.reset(state, rngs)
    trail = [state.poses.copy()]
    turn = np.zeros((3, core.n_followers, 2))
    turn[..., 1] = 1.0  # spin: leaders leave the field of view
    for _ in range(15):
        core.step(state, turn, rngs)
        trail.append(state.poses.copy())
    assert not state.visible[2][core.slot_mask].all()
    renderer = Renderer(core)
    frame = renderer.draw(state, np.asarray(trail)[:, 2], index=2)
    _check_frames([frame, renderer.draw(state, np.asarray(trail)[:, 1], index=1)])
    with pytest.raises(ValueError, match="index"):
        renderer.draw(state, np.asarray(trail)[:, 0], index=3)
    with pytest.raises(ValueError, match="trail"):
        renderer.draw(state, np.asarray(trail), index=0)
    renderer.close()


def test_human_mode_headless_returns_none_without_warning():
    env = visform_env.parallel_env("paper_single", render_mode="human")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env.reset(seed=0)
        assert env.render() is None
        env.step({a: np.zeros(2) for a in env.agents})  # renders in human mode
        assert env.render() is None
        env.close()
    assert not caught, [str(w.message) for w in caught]


def test_human_mode_updates_an_interactive_window():
    """With an interactive pyplot the frame is shown and updated (a stand-in for pyplot)."""

    class FakePyplot:
        def __init__(self):
            from matplotlib.figure import Figure

            class NumberedFigure(Figure):
                number = 1  # what pyplot gives its figures

            self.fig = NumberedFigure()
            self.calls: list[str] = []

        def figure(self, **kwargs):
            self.calls.append("figure")
            return self.fig

        def show(self, block=True):
            self.calls.append("show")

        def fignum_exists(self, num):
            return True

        def pause(self, interval):
            self.calls.append("pause")

        def close(self, fig):
            self.calls.append("close")

    env = visform_env.parallel_env("paper_single")
    env.reset(seed=0)
    renderer = Renderer(env.core, human=True)
    fake = FakePyplot()
    renderer._plt = fake
    for _ in range(2):
        frame = renderer.draw(env.state_, env.state_.poses[:1])
    image = fake.fig.axes[0].images[0]
    np.testing.assert_array_equal(np.asarray(image.get_array()), frame)
    renderer.close()
    assert fake.calls == ["figure", "show", "pause", "pause", "close"]


@pytest.mark.slow
def test_rgb_array_leaves_pyplot_alone():
    code = (
        "import sys, visform_env\n"
        "e = visform_env.parallel_env('paper_single', render_mode='rgb_array')\n"
        "e.reset(seed=0); e.render(); e.close()\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60)


@pytest.mark.slow
def test_save_gif_round_trip(tmp_path, triangle_frames):
    path = save_gif(triangle_frames, tmp_path / "episode.gif", fps=10)
    assert path == tmp_path / "episode.gif"
    with Image.open(path) as im:
        assert im.format == "GIF"
        assert im.size == triangle_frames[0].shape[1::-1]
        assert im.info.get("loop") == 0
        assert im.info.get("duration") == 100
        assert sum(1 for _ in ImageSequence.Iterator(im)) == len(triangle_frames)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode.gif"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not the temp file's private mode


@pytest.mark.slow
def test_save_gif_is_atomic(tmp_path, monkeypatch, triangle_frames):
    path = tmp_path / "episode.gif"
    path.write_bytes(b"previous")

    def fail(self, fp, *args, **kwargs):
        fp.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(Image.Image, "save", fail)
    with pytest.raises(OSError, match="disk full"):
        save_gif(triangle_frames, path)
    assert path.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode.gif"]
    monkeypatch.undo()
    save_gif(triangle_frames[:3], path)
    with Image.open(path) as im:
        assert sum(1 for _ in ImageSequence.Iterator(im)) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode.gif"]


def test_save_gif_rejects_bad_input(tmp_path):
    frame = np.zeros((4, 6, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="at least one"):
        save_gif([], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="uint8"):
        save_gif([frame.astype(float)], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="differs"):
        save_gif([frame, np.zeros((4, 8, 3), dtype=np.uint8)], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="fps"):
        save_gif([frame], tmp_path / "a.gif", fps=0)
    with pytest.raises(ValueError, match="directory"):
        save_gif([frame], tmp_path / "missing" / "a.gif")
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_pettingzoo_render_test():
    with warnings.catch_warnings():
        # pettingzoo.test imports old-API classic envs, which warn on import
        warnings.simplefilter("ignore", DeprecationWarning)
        from pettingzoo.test.render_test import render_test
    # render_test drives the env with agent_iter/last: it needs the AEC form
    render_test(lambda render_mode=None: visform_env.env("paper_triangle", render_mode=render_mode))


def test_fix_view_pins_the_world_limits_over_an_episode():
    """An animation's axes must not move between frames: with ``fix_view`` every frame has
    the limits of the box around the points given, which holds every robot."""
    env = visform_env.parallel_env("paper_triangle")
    env.reset(seed=0)
    start = copy.deepcopy(env.state_)
    states, trail = [], [env.state_.poses[0].copy()]
    for k in range(120):
        env.step({a: np.array([1.0, 0.3 if k < 60 else -0.3], np.float32) for a in env.agents})
        trail.append(env.state_.poses[0].copy())
        if k % 30 == 0:
            states.append((copy.deepcopy(env.state_), len(trail)))
    poses = np.asarray(trail)
    free, pinned = Renderer(env.core), Renderer(env.core)
    pinned.fix_view(poses[..., :2])
    limits_free, limits_pinned = set(), set()
    for state, n in states:
        free.draw(state, poses[:n])
        pinned.draw(state, poses[:n])
        limits_free.add(free.ax_world.get_xlim() + free.ax_world.get_ylim())
        limits_pinned.add(pinned.ax_world.get_xlim() + pinned.ax_world.get_ylim())
    assert len(limits_free) > 1  # the robots drive off: a following view moves
    assert len(limits_pinned) == 1
    x0, x1, y0, y1 = limits_pinned.pop()
    assert x0 < poses[..., 0].min() and poses[..., 0].max() < x1
    assert y0 < poses[..., 1].min() and poses[..., 1].max() < y1
    assert x1 - x0 == pytest.approx(y1 - y0)  # square, as the following view
    pinned.fix_view(None)  # and back to following
    pinned.draw(start, poses[:1])
    assert pinned.ax_world.get_xlim() + pinned.ax_world.get_ylim() != (x0, x1, y0, y1)
    for bad in (np.zeros((0, 2)), np.zeros(3), np.full((2, 2), np.nan)):
        with pytest.raises(ValueError, match="points"):
            pinned.fix_view(bad)
    free.close()
    pinned.close()
