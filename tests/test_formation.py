"""Formation graphs: Proposition 1 validation, realisation, from_points, named shapes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from visform_env.formation import Formation, FormationError
from visform_env.shapes import SHAPES, shape_points

PAPER = [("R2", "R1", 2.8), ("R3", "R1", 3.6), ("R3", "R2", 2.1)]
# R2 follows R1, R3 {R1, R2}, R4 {R2, R3}, R5 {R1, R4}: R5's leaders R1, R4 share no edge
FIVE = [
    ("R2", "R1", 1.0),
    ("R3", "R1", 1.0),
    ("R3", "R2", 1.0),
    ("R4", "R2", 1.5),
    ("R4", "R3", 1.5),
    ("R5", "R1", 1.2),
    ("R5", "R4", 1.2),
]


def edge_lengths(f: Formation, pos: np.ndarray) -> np.ndarray:
    i, j = np.array(f.edges).T
    return np.hypot(*(pos[i] - pos[j]).T)


def bearings_deg(f: Formation) -> np.ndarray:
    """Bearing of each edge's leader seen from its follower, relative to +x."""
    i, j = np.array(f.edges).T
    d = f.positions[j] - f.positions[i]
    return np.degrees(np.arctan2(d[:, 1], d[:, 0]))


def check_invariants(f: Formation) -> None:
    n = len(f.names)
    assert sorted((f.leader,) + f.followers) == list(range(n))
    assert f.followers[0] == f.first_follower
    # topological order: every follower after all its leaders
    rank = {v: r for r, v in enumerate((f.leader,) + f.followers)}
    for i, j in f.edges:
        assert rank[j] < rank[i]
    # slot arrays mirror the edges
    assert f.slot_leaders.shape == f.slot_mask.shape == f.slot_distance.shape == (n - 1, 2)
    assert f.slot_leaders[0].tolist() == [f.leader, -1]
    assert f.slot_mask[0].tolist() == [True, False] and f.slot_mask[1:].all()
    assert f.slot_distance[0, 1] == 0.0
    lookup = {edge: d for edge, d in zip(f.edges, f.distances, strict=True)}
    for row, v in enumerate(f.followers):
        leaders = [j for j in f.slot_leaders[row] if j >= 0]
        assert leaders == sorted(leaders)
        assert sorted(leaders) == sorted(j for i, j in f.edges if i == v)
        for s, j in enumerate(leaders):
            assert f.slot_distance[row, s] == lookup[v, j]
            assert f.edges[f.slot_edge[row, s]] == (v, j)
    np.testing.assert_allclose(edge_lengths(f, f.positions), f.distances, rtol=1e-9)
    np.testing.assert_allclose(edge_lengths(f, f.realize()), f.distances, rtol=1e-9)


# ---------------------------------------------------------------------- the paper's triangle
def test_paper_triangle_accepted():
    f = Formation.from_edges(PAPER)
    assert f.names == ("R1", "R2", "R3")
    assert (f.leader, f.first_follower, f.followers) == (0, 1, (1, 2))
    assert f.distances == (2.8, 3.6, 2.1)
    assert f.slot_leaders.tolist() == [[0, -1], [0, 1]]
    assert f.slot_distance.tolist() == [[2.8, 0.0], [3.6, 2.1]]
    assert [f.edge_name(e) for e in range(3)] == ["e(R2->R1)", "e(R3->R1)", "e(R3->R2)"]
    check_invariants(f)


def test_realisation_convention():
    f = Formation.from_edges(PAPER)
    p = f.realize()
    np.testing.assert_array_equal(p[0], [0.0, 0.0])
    np.testing.assert_allclose(p[1], [-2.8, 0.0])
    # R3 on the left of the directed line R1 -> R2 (lower to higher leader index)
    u, w = p[1] - p[0], p[2] - p[0]
    assert u[0] * w[1] - u[1] * w[0] > 0
    np.testing.assert_array_equal(f.positions, p)


def test_triangle_shape_has_the_paper_distances_exactly():
    f = Formation.from_points(shape_points("triangle"))
    assert f.edges == ((1, 0), (2, 0), (2, 1))
    assert f.distances == (2.8, 3.6, 2.1)
    assert f == Formation.from_edges(PAPER)


def test_arrays_are_read_only():
    f = Formation.from_edges(PAPER)
    for a in (f.positions, f.slot_leaders, f.slot_mask, f.slot_distance, f.slot_edge):
        with pytest.raises(ValueError):
            a[0, 0] = 1
    with pytest.raises(AttributeError):
        f.leader = 2


# ---------------------------------------------------------------------- Proposition 1 rules
def test_rule_self_loop():
    with pytest.raises(FormationError, match=r"self-loop e\(R2->R2\)"):
        Formation.from_edges([("R2", "R1", 1.0), ("R2", "R2", 1.0)])


def test_rule_duplicate_edge():
    with pytest.raises(FormationError, match=r"duplicate edge e\(R3->R1\)"):
        Formation.from_edges(PAPER + [("R3", "R1", 3.6)])


def test_rule_two_cycle():
    with pytest.raises(FormationError, match=r"cycle R2 -> R3 -> R2"):
        Formation.from_edges(PAPER + [("R2", "R3", 2.1)])


def test_rule_acyclic():
    edges = [
        ("R2", "R1", 1),
        ("R3", "R2", 1),
        ("R3", "R5", 1),
        ("R4", "R1", 1),
        ("R4", "R3", 1),
        ("R5", "R1", 1),
        ("R5", "R4", 1),
    ]
    with pytest.raises(FormationError, match=r"cycle R3 -> R5 -> R4 -> R3: .*acyclic"):
        Formation.from_edges(edges)


def test_rule_one_leader():
    with pytest.raises(FormationError, match=r"several leaders \(out-degree 0\): R1, R4"):
        Formation.from_edges([("R2", "R1", 1.0), ("R3", "R4", 1.0)])


def test_rule_one_first_follower():
    with pytest.raises(FormationError, match=r"several first followers \(out-degree 1\): R2, R3"):
        Formation.from_edges([("R2", "R1", 1.0), ("R3", "R1", 1.0)])


def test_rule_out_degree_two():
    edges = PAPER + [("R4", "R1", 3.0), ("R4", "R2", 2.0), ("R4", "R3", 2.0)]
    with pytest.raises(FormationError, match=r"robot R4 has out-degree 3 \(e\(R4->R1\)"):
        Formation.from_edges(edges)


@pytest.mark.parametrize("bad", [0.0, -2.1, math.inf, math.nan])
def test_rule_positive_finite_distance(bad):
    edges = PAPER[:2] + [("R3", "R2", bad)]
    with pytest.raises(FormationError, match=r"edge e\(R3->R2\): distance must be positive"):
        Formation.from_edges(edges)


def test_rule_every_robot_in_an_edge():
    with pytest.raises(FormationError, match=r"R4 appear in no edge"):
        Formation.from_edges(PAPER, names=["R1", "R2", "R3", "R4"])


@pytest.mark.parametrize("d32", [0.5, 0.8, 6.4, 7.0])
def test_rule_realisable_from_edge(d32):
    # leaders R1, R2 are 2.8 apart: need |3.6 - d32| < 2.8 < 3.6 + d32, 0.8 and 6.4 are tangent
    edges = PAPER[:2] + [("R3", "R2", d32)]
    with pytest.raises(
        FormationError,
        match=r"robot R3 cannot be realised: its leaders R1 and "
        r"R2 are L = 2\.8 apart \(edge e\(R2->R1\)\).*e\(R3->R1\) = 3\.6.*"
        r"strict triangle inequality",
    ):
        Formation.from_edges(edges)


def test_rule_realisable_from_realisation():
    Formation.from_edges(FIVE)  # fine as given
    edges = FIVE[:5] + [("R5", "R1", 0.1), ("R5", "R4", 0.1)]
    with pytest.raises(
        FormationError,
        match=r"robot R5 cannot be realised: its leaders R1 and "
        r"R4 are L = .* \(in the realisation\).*every mirror choice",
    ):
        Formation.from_edges(edges)


def test_realisation_mirrors_when_left_fails():
    # all-left puts R4 on R1 (two unit triangles): R4 goes right instead
    edges = [(a, b, 1.0) for a, b, _ in FIVE[:5]] + [("R5", "R1", 1.2), ("R5", "R4", 1.2)]
    f = Formation.from_edges(edges)
    assert np.linalg.norm(f.positions[3] - f.positions[0]) == pytest.approx(math.sqrt(3))
    check_invariants(f)
    # from points: all-left leaves R5's leaders R2, R4 exactly d52 + d54 apart
    f = Formation.from_points([(0, 1), (-2, 1), (1, 0), (0, 0), (-2, 0)])
    check_invariants(f)


def test_names_validated():
    with pytest.raises(FormationError, match="at least 2 robots"):
        Formation(("R1",), (), ())
    with pytest.raises(FormationError, match="'R2' is used twice"):
        Formation(("R1", "R2", "R2"), ((1, 0),), (1.0,))
    with pytest.raises(FormationError, match="non-empty string"):
        Formation(("R1", ""), ((1, 0),), (1.0,))
    with pytest.raises(FormationError, match="unknown robot 'R9'"):
        Formation.from_edges(PAPER + [("R9", "R1", 1.0)], names=["R1", "R2", "R3"])


def test_edge_and_distance_shapes_validated():
    with pytest.raises(FormationError, match=r"edge #0 \(1, 5\) names a vertex outside 0\.\.1"):
        Formation(("R1", "R2"), ((1, 5),), (1.0,))
    with pytest.raises(FormationError, match="1 edges but 2 distances"):
        Formation(("R1", "R2"), ((1, 0),), (1.0, 2.0))
    with pytest.raises(FormationError, match=r"edge #0 must be \(follower, leader, distance\)"):
        Formation.from_edges([("R2", "R1")])


def test_given_positions_must_fit():
    with pytest.raises(FormationError, match=r"positions do not fit edge e\(R3->R2\)"):
        Formation.from_edges(PAPER, positions=[[0, 0], [-2.8, 0], [-3.6, 0]])
    with pytest.raises(FormationError, match=r"shape \(3, 2\)"):
        Formation.from_edges(PAPER, positions=np.zeros((2, 2)))


# ---------------------------------------------------------------------- constructors
def test_from_edges_round_trip():
    f = Formation.from_points(shape_points("wedge"))
    triples = [(f.names[i], f.names[j], d) for (i, j), d in zip(f.edges, f.distances, strict=True)]
    g = Formation.from_edges(triples[::-1])  # default names: natural order R1, ..., R10
    assert g.names == tuple(f"R{v}" for v in range(1, 11))
    assert set(zip(g.edges, g.distances, strict=True)) == set(
        zip(f.edges, f.distances, strict=True)
    )
    h = Formation.from_edges(triples, names=f.names)
    assert h == f
    np.testing.assert_array_equal(h.realize(), f.realize())


def test_from_edges_any_names():
    f = Formation.from_edges(
        [("wing", "lead", 2.0), ("tail", "lead", 2.0), ("tail", "wing", 2.0)],
        names=["lead", "wing", "tail"],
    )
    assert f.names[f.leader] == "lead" and f.names[f.first_follower] == "wing"
    assert f.index("tail") == 2
    with pytest.raises(FormationError, match="unknown robot 'nose'"):
        f.index("nose")


def test_from_points_rejects_bad_points():
    with pytest.raises(FormationError, match=r"points 1 and 3 \(R2, R4\) coincide"):
        Formation.from_points([[0, 0], [-1, 0.5], [-2, -0.5], [-1, 0.5]])
    with pytest.raises(FormationError, match=r"point 2 \(R3\) must be finite"):
        Formation.from_points([[0, 0], [-1, 0.5], [np.nan, 0]])
    with pytest.raises(FormationError, match=r"shape \(N, 2\) with N >= 2"):
        Formation.from_points([[0, 0]])


def test_from_points_no_admissible_pair():
    # R3 on the line R1 R2: the angle at R3 is 0
    with pytest.raises(
        FormationError,
        match=r"robot R3 has no pair .* within \[20, 100\] deg; "
        r"angles found \(deg\): \(R1, R2\) 0\.0",
    ):
        Formation.from_points([[0, 0], [-1, 0], [-2, 0]])
    # R3 beside R2: the angle at R3 is 135 deg, too wide for one camera
    with pytest.raises(FormationError, match=r"\(R1, R2\) 135\.0"):
        Formation.from_points([[0, 0], [-2, 1], [-1, 0]])


def test_from_points_prefers_the_shortest_admissible_pair():
    # R4 could follow (R1, R2) at 26.6 deg or (R2, R3) (shorter, 90 deg) or (R1, R3) (too wide)
    pts = [[0, 0], [-2, 1], [-2, -1], [-3, 0]]
    f = Formation.from_points(pts)
    assert f.slot_leaders[-1].tolist() == [1, 2]
    g = Formation.from_points(pts, max_angle_deg=80)
    assert g.slot_leaders[-1].tolist() == [0, 1]


# ---------------------------------------------------------------------- named shapes
SIZES = {"triangle": 3, "diamond": 4, "v": 5, "hexagon": 6, "hexagon_centred": 7, "wedge": 10}


def test_shape_catalogue():
    assert {name: len(shape_points(name)) for name in SHAPES} == SIZES


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_shape_is_a_valid_formation_in_view(name):
    pts = shape_points(name)
    f = Formation.from_points(pts)
    check_invariants(f)
    np.testing.assert_array_equal(f.positions, pts)
    np.testing.assert_allclose(edge_lengths(f, pts), f.distances, rtol=1e-12)
    assert f.leader == 0 and f.first_follower == 1
    # followers trail: every leader ahead in x, and within +-50 deg of a follower heading +x
    for i, j in f.edges:
        assert pts[j, 0] > pts[i, 0]
    assert np.abs(bearings_deg(f)).max() <= 50.0
    # scaling scales the distances, not the graph
    g = Formation.from_points(shape_points(name, 2.0))
    assert g.edges == f.edges
    np.testing.assert_allclose(g.distances, 2 * np.array(f.distances), rtol=1e-12)


def test_unknown_shape_lists_known_ones():
    with pytest.raises(FormationError, match=r"unknown shape 'star'; known shapes: triangle, "):
        shape_points("star")
    with pytest.raises(FormationError, match="scale must be a positive"):
        shape_points("v", 0.0)


# ---------------------------------------------------------------------- properties
coords = st.floats(-10, 10, allow_nan=False, allow_infinity=False, allow_subnormal=False)
point_sets = st.lists(st.tuples(coords, coords), min_size=2, max_size=7)


@pytest.mark.slow
@settings(max_examples=150, deadline=None)
@given(point_sets)
def test_from_points_builds_valid_formations(points):
    pts = np.array(points)
    gaps = np.linalg.norm(pts[:, None] - pts[None], axis=-1)[np.triu_indices(len(pts), 1)]
    # metre-scale formations, no robot pair 1e4 times closer than another: rounding stays well
    # inside the tolerances
    assume(gaps.max() > 1e-3 and gaps.min() > 1e-4 * gaps.max())
    try:
        f = Formation.from_points(points)
    except FormationError:
        assume(False)
    check_invariants(f)
    np.testing.assert_allclose(edge_lengths(f, pts), f.distances, rtol=1e-12)
    for row in range(1, len(f.followers)):
        i = f.followers[row]
        a, b = pts[f.slot_leaders[row]] - pts[i]
        angle = math.degrees(math.atan2(abs(a[0] * b[1] - a[1] * b[0]), a @ b))
        assert 20.0 <= angle <= 100.0
        assert max(f.slot_leaders[row]) < i
    # the graph alone (no positions) realises the same distances
    g = Formation(f.names, f.edges, f.distances)
    assert g == f
    np.testing.assert_allclose(edge_lengths(g, g.positions), f.distances, rtol=1e-9)
