"""Static figures of recorded episodes (visform_env/plots.py): each writes a real PNG."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest
from PIL import Image

from visform.baselines.nominal import NominalController
from visform.baselines.rollout import rollout
from visform_env.plots import (
    BARRIER_PLOT_FLOOR,
    plot_barrier,
    plot_formation_error,
    plot_trajectory,
    robot_colors,
)
from visform_env.scenario import load_scenario


@pytest.fixture(scope="module")
def recordings():
    """A shielded triangle (short) and the nominal-only single run, whose barrier falls to
    the floor (the clipped-values branch of plot_barrier)."""
    tri = rollout(
        load_scenario("paper_triangle", {"episode.max_cycles": 60}),
        NominalController.for_env,
        [0],
        shield=True,
    )
    single = rollout(load_scenario("paper_single"), NominalController.for_env, [0], shield=False)
    assert single.barrier.min() < BARRIER_PLOT_FLOOR
    return {"triangle": tri, "single_nominal": single}


def _check_png(path):
    data = path.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 5000
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        w, h = im.size
        assert w > 300 and h > 200
        px = np.asarray(im.convert("L"))
        assert px.std() > 1  # not a blank canvas


CASES = [
    ("plot_trajectory", {"snapshots": (0.0, 1.0, 2.5), "title": "triangle"}),
    ("plot_trajectory", {}),
    ("plot_barrier", {}),
    ("plot_barrier", {"title": "custom"}),
    ("plot_formation_error", {}),
]
FUNCS = {
    "plot_trajectory": plot_trajectory,
    "plot_barrier": plot_barrier,
    "plot_formation_error": plot_formation_error,
}


@pytest.mark.parametrize("which", ["triangle", "single_nominal"])
@pytest.mark.parametrize(("func", "kwargs"), CASES)
def test_plot_writes_a_png(recordings, tmp_path, which, func, kwargs):
    path = tmp_path / "figs" / f"{func}.png"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # matplotlib layout/legend warnings would show here
        out = FUNCS[func](recordings[which], path, **kwargs)
    assert out == path
    _check_png(path)
    assert os.listdir(path.parent) == [path.name]  # written atomically, nothing left over


def test_snapshot_times_beyond_the_episode_are_clamped(recordings, tmp_path):
    path = plot_trajectory(recordings["triangle"], tmp_path / "t.png", snapshots=(-5.0, 1e6))
    _check_png(path)


def test_robot_colors():
    cols = robot_colors(12)
    assert len(cols) == 12 and cols[0] == "#222222"
    assert len(set(cols[1:11])) == 10
