"""The one palette of every figure and animation: robots, policies, alerts.

A robot keeps its colour everywhere (the static plots of ``visform_env.plots``, the animation
of ``visform_env.rendering``): the leader near-black, follower ``f`` the ``f``-th entry of
``FOLLOWERS``. Followers avoid green and red because those mean something: the renderer's
formation-error scale runs green to red, and red (``ALERT``) marks a leader out of view or the
barrier's zero level. Series that are not robots (the benchmark's policies) take tab10 in order.

Every colour written as a hex value lives here (``tests/test_layers.py`` checks it); neutral
greys (``"0.6"``), white, black and ``"none"`` for grids, axes and outlines are written by name
where they are drawn.
"""

from __future__ import annotations

from collections.abc import Sequence

#: matplotlib's tab10, as hex.
TAB10 = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)
LEADER = "#222222"
#: tab10 without green and red, then two dark tab20b shades: ten distinct follower colours.
FOLLOWERS = (
    "#1f77b4",
    "#ff7f0e",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#17becf",
    "#bcbd22",
    "#7f7f7f",
    "#393b79",
    "#7b4173",
)
#: A leader out of view, the barrier's zero level, a warning.
ALERT = "#d62728"
#: A camera cone with every leader in view.
IN_VIEW = "#1f77b4"
#: The image plane's background in the renderer's camera panel (a near-white blue-grey).
IMAGE_PLANE = "#f5f6f8"
#: A sweep report's bars of a grid point's mean, its seeds' dots, its barrier's zero level.
SWEEP_MEAN = "#9ab"
SWEEP_SEED = "#234"
SWEEP_ZERO = "#c33"


def follower_color(f: int) -> str:
    """Follower ``f``'s colour (0-based follower index; the palette repeats after ten)."""
    return FOLLOWERS[f % len(FOLLOWERS)]


def robot_colors(n: int) -> list[str]:
    """Robot 0 (the leader R1) near-black, robots 1..n-1 the follower colours in order."""
    return [LEADER] + [follower_color(i) for i in range(n - 1)]


def series_colors(names: Sequence[str]) -> dict[str, str]:
    """One tab10 colour per name, in order (repeating after ten)."""
    return {n: TAB10[i % len(TAB10)] for i, n in enumerate(names)}
