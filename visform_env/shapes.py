"""Named formation shapes, and the ``Formation`` a scenario's ``[formation]`` table describes.

The shapes are point sets that ``Formation.from_points`` (``visform_env.formation``) turns into
acyclic minimally persistent graphs; ``build_formation`` is what ``config.FormationConfig``
calls: explicit edges, or a shape or points, scaled.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from visform_env.formation import Formation, FormationError

# ---------------------------------------------------------------------- named shapes
# Every shape trails its leader (vertex 0, at the origin) in -x, vertices in decreasing x, so
# that from_points (default angles) gives each follower heading +x both leaders within +-50 deg
# of its optical axis (a +-55 deg camera). That rules out robots abreast: two robots side by
# side cannot see each other, and Proposition 1 needs every robot but the first follower to
# follow two robots ahead of it. So rows are swept back ("echelon"): each robot ``stagger``
# behind its left neighbour, rows ``row_step`` apart, lateral spacing 1 m. The shapes come out
# long and narrow; a wider V or wedge leaves an outer robot with one leader in view, or makes
# from_points pick a nearer robot beside it. Largest bearing from a follower to a leader:
# triangle 43.3, diamond 41.0, v / hexagon / hexagon_centred 39.8, wedge 45.0 deg.

# The paper's triangle (Sec. 3.3): ||e21|| = 2.8, ||e31|| = 3.6, ||e32|| = 2.1. R2 sits behind
# R1 and R3 behind both, turned so the largest bearing (43.27 deg) is as small as it can be;
# the digits make np.hypot / math.hypot / np.linalg.norm return the paper's values exactly.
_TRIANGLE = (
    (0.0, 0.0),
    (-2.038802401602802, 1.91918857),
    (-3.5678863370164144, 0.47977816345848096),
)


def _echelon(cells: Sequence[tuple[int, int]], row_step: float, stagger: float) -> np.ndarray:
    """Cell (r, m), row r and place m from the left, at ``(-(r row_step + m stagger), r/2 - m)``:
    an affine (swept-back) triangular lattice; returned in decreasing x, the first at 0."""
    pts = np.array([(-(r * row_step + m * stagger), r / 2 - m) for r, m in cells], dtype=float)
    pts = pts[np.argsort(-pts[:, 0], kind="stable")]
    return pts - pts[0]


def _shape(make: Callable[[], np.ndarray]) -> Callable[..., np.ndarray]:
    def points(scale: float = 1.0) -> np.ndarray:
        return np.asarray(make(), dtype=float) * scale

    points.__doc__ = make.__doc__
    return points


def _triangle() -> np.ndarray:
    """3 robots, the paper's second simulation: R2 follows R1, R3 follows R1 and R2."""
    return np.array(_TRIANGLE)


def _diamond() -> np.ndarray:
    """4 robots: a kite, R1 and R4 on the axis, R2 (left) ahead of R3 (right)."""
    return _echelon([(0, 0), (1, 0), (1, 1), (2, 1)], 1.5, 1.15)


def _v() -> np.ndarray:
    """5 robots: a chevron, two per arm, the right arm trailing the left."""
    return _echelon([(0, 0), (1, 0), (1, 1), (2, 0), (2, 2)], 3.0, 1.2)


def _hexagon() -> np.ndarray:
    """6 robots on a (swept) hexagon's corners."""
    return _echelon([(1, 0), (1, 1), (2, 0), (2, 2), (3, 1), (3, 2)], 3.0, 1.2)


def _hexagon_centred() -> np.ndarray:
    """7 robots: the hexagon plus its centre."""
    return _echelon([(1, 0), (1, 1), (2, 0), (2, 1), (2, 2), (3, 1), (3, 2)], 3.0, 1.2)


def _wedge() -> np.ndarray:
    """10 robots: triangular lattice rows of 1 + 2 + 3 + 4 behind the leader."""
    return _echelon([(r, m) for r in range(4) for m in range(r + 1)], 2.5, 1.0)


SHAPES: dict[str, Callable[..., np.ndarray]] = {
    "triangle": _shape(_triangle),
    "diamond": _shape(_diamond),
    "v": _shape(_v),
    "hexagon": _shape(_hexagon),
    "hexagon_centred": _shape(_hexagon_centred),
    "wedge": _shape(_wedge),
}


def shape_points(name: str, scale: float = 1.0) -> np.ndarray:
    """The ``(N, 2)`` points (m) of a named shape, leader first, scaled by ``scale``."""
    if name not in SHAPES:
        raise FormationError(f"unknown shape {name!r}; known shapes: {', '.join(SHAPES)}")
    if (
        isinstance(scale, bool)
        or not isinstance(scale, (int, float))
        or not (math.isfinite(scale) and scale > 0)
    ):
        raise FormationError(
            f"shape {name!r}: scale must be a positive finite number, got {scale!r}"
        )
    return SHAPES[name](scale)


def build_formation(spec) -> Formation:
    """The ``Formation`` a ``[formation]`` table describes (``config.FormationConfig``): explicit
    ``edges``, or a named ``shape`` or explicit ``points`` scaled by ``scale`` and given leaders
    within the bearing limits ``min_angle_deg``/``max_angle_deg``."""
    if spec.edges:
        return Formation.from_edges(spec.edges)
    pts = shape_points(spec.shape) if spec.shape else spec.points
    return Formation.from_points(
        [(spec.scale * x, spec.scale * y) for x, y in pts],
        min_angle_deg=spec.min_angle_deg,
        max_angle_deg=spec.max_angle_deg,
    )
