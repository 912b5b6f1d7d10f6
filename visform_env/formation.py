"""Formation graphs: acyclic minimally persistent graphs (Sec. 2.1-2.2, Proposition 1).

An edge ``(i, j)`` is e_ij: robot i (the follower) tracks robot j (its leader) at the desired
distance d_ij = ||p_i - p_j||. Proposition 1: an acyclic graph with more than one vertex is
minimally persistent iff one vertex (the leader) has out-degree 0, one vertex (the first
follower) has out-degree 1 with its edge to the leader, and every other vertex has out-degree 2.
``Formation`` checks that, plus what the paper assumes in Sec. 2.1 (no self-loops, no multiple
edges) and that the distances can be realised in the plane, and precomputes the per-follower
"slot" arrays (leaders, mask, desired distances) the controllers and the env index with.

Realisation convention (``Formation.realize``): vertices are placed in topological order, the
leader at the origin and the first follower at ``(-d, 0)``, straight behind it (formations move
in +x, followers trail). A vertex with leaders j < k (vertex indices) goes to an intersection of
the circles of radii d_ij about p_j and d_ik about p_k: the one on the LEFT of the directed line
p_j -> p_k, unless that choice makes a later vertex unrealisable (leaders not joined by an
edge may end up too far apart or too close) or puts two robots on one spot; then the right one
(depth-first, left before right). Persistence fixes the shape only locally: this picks one of
the finitely many equivalent realisations, not necessarily the one a point set came from.

One job, one file (about 600 lines): Proposition 1's checks (one error per rule, naming the
vertex), the realisation and ``from_points``' choice of leaders all read the same slot arrays
and private helpers; the named shapes and the scenario hook live in ``visform_env.shapes``.
"""

from __future__ import annotations

import heapq
import math
import operator
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

#: Largest coordinate of a formation point (m): far beyond any robot formation, small enough
#: that distances and their squares stay exact to many digits.
MAX_COORDINATE = 1e6

# d_ij must match ||p_i - p_j|| to this relative tolerance when positions are given
POSITION_RTOL = 1e-9
# Relative margin of the strict triangle inequality: tighter than this is a degenerate
# (collinear) triple, whose follower position is not locally unique to first order.
TRIANGLE_RTOL = 1e-12


class FormationError(ValueError):
    """A formation graph that is not acyclic minimally persistent (Proposition 1) or cannot be
    realised; the message names the robot or edge concerned and the rule it breaks."""


def _natural_key(name: str) -> list[str | int]:
    # "R2" < "R10"; re.split with a capture group alternates str, int, str, ... so keys compare
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _ro(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _fmt(x: float) -> str:
    return f"{x:.6g}"


@dataclass(frozen=True)
class Formation:
    """A validated acyclic minimally persistent formation graph with its distances.

    ``names[v]`` is vertex v's robot name; ``edges[e] = (i, j)`` is e_ij (i follows j) with
    desired distance ``distances[e]`` (m). ``positions`` is an optional ``(N, 2)`` realisation;
    when given it must fit the distances, otherwise ``realize()`` fills it in. Derived,
    read-only attributes:

    - ``leader`` (out-degree 0), ``first_follower`` (out-degree 1, edge to the leader);
    - ``followers``: all non-leader vertices in topological order (every follower after its
      leaders; ties by vertex index), so ``followers[0] == first_follower``;
    - ``slot_leaders`` ``(F, 2)`` int: per follower (``followers`` order) its leaders, lower
      vertex index first, ``-1`` in the first follower's second slot; ``slot_mask`` ``(F, 2)``
      bool; ``slot_distance`` ``(F, 2)`` desired distances (0 where masked); ``slot_edge``
      ``(F, 2)`` the edge index of each slot (-1 where masked).
    """

    names: tuple[str, ...]
    edges: tuple[tuple[int, int], ...]
    distances: tuple[float, ...]
    positions: np.ndarray | None = field(default=None, compare=False)
    leader: int = field(init=False, compare=False)
    first_follower: int = field(init=False, compare=False)
    followers: tuple[int, ...] = field(init=False, compare=False)
    slot_leaders: np.ndarray = field(init=False, compare=False, repr=False)
    slot_mask: np.ndarray = field(init=False, compare=False, repr=False)
    slot_distance: np.ndarray = field(init=False, compare=False, repr=False)
    slot_edge: np.ndarray = field(init=False, compare=False, repr=False)

    # ------------------------------------------------------------------ validation
    def __post_init__(self) -> None:
        names = _check_names(self.names)
        n = len(names)
        edges = _check_edge_indices(self.edges, n)
        set_ = object.__setattr__
        set_(self, "names", names)
        set_(self, "edges", edges)
        distances = self._check_distances()
        set_(self, "distances", distances)
        self._check_simple()
        out = self._out_edges()
        self._check_covered(out)
        self._check_acyclic(out)
        leader, first = self._check_degrees(out)
        order = self._topological_order(out, leader)
        set_(self, "leader", leader)
        set_(self, "first_follower", first)
        set_(self, "followers", tuple(order[1:]))

        slots = np.full((n - 1, 2), -1, dtype=int)
        slot_edge = np.full((n - 1, 2), -1, dtype=int)
        for row, v in enumerate(order[1:]):
            es = sorted(out[v], key=lambda e: edges[e][1])
            for s, e in enumerate(es):
                slots[row, s] = edges[e][1]
                slot_edge[row, s] = e
        mask = slots >= 0
        dist = np.where(mask, np.asarray(distances)[np.maximum(slot_edge, 0)], 0.0)
        set_(self, "slot_leaders", _ro(slots))
        set_(self, "slot_mask", _ro(mask))
        set_(self, "slot_distance", _ro(dist.astype(float)))
        set_(self, "slot_edge", _ro(slot_edge))

        if self.positions is None:
            pos = self._construct()
        else:
            pos = self._check_positions(self.positions)
        set_(self, "positions", _ro(pos))

    def _check_distances(self) -> tuple[float, ...]:
        if not _is_sequence(self.distances):
            raise FormationError(
                f"distances must be a sequence of numbers, got {type(self.distances).__name__}"
            )
        if len(self.distances) != len(self.edges):
            raise FormationError(
                f"{len(self.edges)} edges but {len(self.distances)} distances; "
                "expected one desired distance per edge"
            )
        out = []
        for e, d in enumerate(self.distances):
            try:
                if isinstance(d, (bool, str, bytes)):
                    raise TypeError
                x = float(d)
            except (TypeError, ValueError):
                raise FormationError(
                    f"edge {self.edge_name(e)}: distance must be a number, got {d!r}"
                ) from None
            if not (math.isfinite(x) and x > 0):
                raise FormationError(
                    f"edge {self.edge_name(e)}: distance must be positive and "
                    f"finite (d_ij in R_+), got {d!r}"
                )
            out.append(x)
        return tuple(out)

    def _check_simple(self) -> None:
        """Sec. 2.1: no self-loops, no multiple edges (a 2-cycle is reported as a cycle)."""
        seen: dict[tuple[int, int], int] = {}
        for e, (i, j) in enumerate(self.edges):
            if i == j:
                raise FormationError(
                    f"self-loop {self.edge_name(e)}: a robot cannot follow "
                    "itself (no self-loops, Sec. 2.1)"
                )
            if (i, j) in seen:
                raise FormationError(
                    f"duplicate edge {self.edge_name(e)} (edges {seen[i, j]} "
                    f"and {e}): no multiple edges between two robots (Sec. 2.1)"
                )
            if (j, i) in seen:
                a, b = self.names[i], self.names[j]
                raise FormationError(
                    f"cycle {a} -> {b} -> {a}: edges {self.edge_name(seen[j, i])} and "
                    f"{self.edge_name(e)} join the same two robots both ways; the graph must be "
                    "acyclic with no multiple edges (Sec. 2.1)"
                )
            seen[i, j] = e

    def _out_edges(self) -> list[list[int]]:
        out: list[list[int]] = [[] for _ in self.names]
        for e, (i, _) in enumerate(self.edges):
            out[i].append(e)
        return out

    def _check_covered(self, out: list[list[int]]) -> None:
        touched = {v for edge in self.edges for v in edge}
        lonely = [self.names[v] for v in range(len(self.names)) if v not in touched]
        if lonely:
            raise FormationError(
                f"robot(s) {', '.join(lonely)} appear in no edge; every robot "
                "must belong to the (connected) formation graph"
            )

    def _check_acyclic(self, out: list[list[int]]) -> None:
        # iterative DFS; grey = on the current path, so an edge to a grey vertex closes a cycle
        white, grey, black = 0, 1, 2
        colour = [white] * len(self.names)
        for root in range(len(self.names)):
            if colour[root] != white:
                continue
            path = [root]
            stack = [iter(out[root])]
            colour[root] = grey
            while stack:
                e = next(stack[-1], None)
                if e is None:
                    colour[path.pop()] = black
                    stack.pop()
                    continue
                j = self.edges[e][1]
                if colour[j] == grey:
                    cyc = path[path.index(j) :] + [j]
                    raise FormationError(
                        f"cycle {' -> '.join(self.names[v] for v in cyc)}: the formation graph "
                        "must be acyclic (Sec. 2.1, Proposition 1)"
                    )
                if colour[j] == white:
                    colour[j] = grey
                    path.append(j)
                    stack.append(iter(out[j]))

    def _check_degrees(self, out: list[list[int]]) -> tuple[int, int]:
        """Proposition 1's three degree conditions; returns (leader, first follower)."""
        deg = [len(es) for es in out]
        sinks = [v for v, d in enumerate(deg) if d == 0]
        if len(sinks) != 1:
            # an acyclic graph always has a sink, so this is "several"
            raise FormationError(
                f"several leaders (out-degree 0): {', '.join(self.names[v] for v in sinks)}; "
                "exactly one robot may follow nobody (Proposition 1)"
            )
        leader = sinks[0]
        ones = [v for v, d in enumerate(deg) if d == 1]
        if len(ones) != 1:
            raise FormationError(
                f"several first followers (out-degree 1): "
                f"{', '.join(self.names[v] for v in ones) or 'none'}; exactly one robot may "
                "follow a single leader (Proposition 1)"
            )
        first = ones[0]
        e = out[first][0]
        if self.edges[e][1] != leader:
            raise FormationError(
                f"first follower {self.names[first]}'s edge {self.edge_name(e)} must go to the "
                f"leader {self.names[leader]} (Proposition 1)"
            )
        for v, d in enumerate(deg):
            if d > 2:
                raise FormationError(
                    f"robot {self.names[v]} has out-degree {d} "
                    f"({', '.join(self.edge_name(e) for e in out[v])}); every robot other than "
                    "the leader and the first follower must follow exactly 2 (Proposition 1)"
                )
        return leader, first

    def _topological_order(self, out: list[list[int]], leader: int) -> list[int]:
        # Kahn's algorithm from the leader, smallest ready index first: deterministic
        waiting = [len(es) for es in out]
        fans: list[list[int]] = [[] for _ in self.names]
        for i, j in self.edges:
            fans[j].append(i)
        ready, order = [leader], []
        while ready:
            v = heapq.heappop(ready)
            order.append(v)
            for f in fans[v]:
                waiting[f] -= 1
                if waiting[f] == 0:
                    heapq.heappush(ready, f)
        assert len(order) == len(self.names), "acyclic single-sink graph reaches every vertex"
        return order

    def _triangle_violation(self, row: int, pos: np.ndarray, where: str) -> str | None:
        """Rule 9: a follower with leaders j, k needs |d_ij - d_ik| < L_jk < d_ij + d_ik, L_jk
        from the edge between j and k if there is one, else from ``pos`` (``where``)."""
        if not self.slot_mask[row, 1]:
            return None
        i = self.followers[row]
        (j, k), (ej, ek) = self.slot_leaders[row], self.slot_edge[row]
        dj, dk = self.distances[ej], self.distances[ek]
        between = self._edge_between(j, k)
        if between is not None:
            L, source = self.distances[between], f"edge {self.edge_name(between)}"
        else:
            L, source = float(np.hypot(*(pos[k] - pos[j]))), where
        margin = TRIANGLE_RTOL * (dj + dk)
        if abs(dj - dk) + margin < L < dj + dk - margin:
            return None
        return (
            f"robot {self.names[i]} cannot be realised: its leaders {self.names[j]} and "
            f"{self.names[k]} are L = {_fmt(L)} apart ({source}) but edges "
            f"{self.edge_name(ej)} = {_fmt(dj)} and {self.edge_name(ek)} = {_fmt(dk)} need "
            f"|d1 - d2| = {_fmt(abs(dj - dk))} < L < d1 + d2 = {_fmt(dj + dk)} "
            "(strict triangle inequality)"
        )

    def _edge_between(self, j: int, k: int) -> int | None:
        for e, (a, b) in enumerate(self.edges):
            if {a, b} == {j, k}:
                return e
        return None

    def _clash(self, i: int, placed: Sequence[int], pos: np.ndarray) -> int | None:
        """A placed robot that robot i would sit on (robots need distinct places)."""
        tol = POSITION_RTOL * max(self.distances)
        for v in placed:
            if v != i and float(np.hypot(*(pos[i] - pos[v]))) <= tol:
                return v
        return None

    def _construct(self) -> np.ndarray:
        """The realisation of ``realize``: depth-first over the mirror choice of each two-leader
        robot, left first, so the result is the lexicographically first (left < right) choice
        sequence, in topological order, that fits every distance with distinct robots."""
        # leaders joined by an edge: rule 9 does not depend on the mirror choices
        for row in range(len(self.followers)):
            if self.slot_mask[row, 1] and self._edge_between(*self.slot_leaders[row]) is not None:
                msg = self._triangle_violation(row, np.zeros((0, 2)), "")
                if msg:
                    raise FormationError(msg)
        pos = np.zeros((len(self.names), 2))
        order = (self.leader, *self.followers)
        failure: list[tuple[int, str]] = []  # the failure of the deepest robot reached

        def fail(row: int, msg: str) -> bool:
            if not failure or row > failure[0][0]:
                failure[:] = [(row, msg)]
            return False

        def place(row: int) -> bool:
            if row == len(self.followers):
                return True
            i = self.followers[row]
            (j, k), (dj, dk) = self.slot_leaders[row], self.slot_distance[row]
            if not self.slot_mask[row, 1]:
                pos[i] = pos[j] + (-dj, 0.0)  # straight behind the leader
                return place(row + 1)
            msg = self._triangle_violation(row, pos, "in the realisation")
            if msg:
                return fail(row, msg)
            for side in (1.0, -1.0):
                pos[i] = _circle_intersection(pos[j], pos[k], dj, dk, side)
                other = self._clash(i, order[: row + 1], pos)
                if other is None and place(row + 1):
                    return True
                if other is not None:
                    fail(
                        row,
                        f"robot {self.names[i]} cannot be realised: the places that fit "
                        f"its edges put it on robot {self.names[other]}; robots need "
                        "distinct places",
                    )
            return False

        if not place(0):
            row, msg = failure[0]
            if any(self.slot_mask[:row, 1]):
                msg += " (with every mirror choice of the robots placed before it)"
            raise FormationError(msg)
        return pos

    def _check_positions(self, positions: ArrayLike) -> np.ndarray:
        n = len(self.names)
        try:
            pos = np.array(positions, dtype=float)
        except (TypeError, ValueError):
            raise FormationError(f"positions must be an ({n}, 2) array of numbers") from None
        if pos.shape != (n, 2):
            raise FormationError(f"positions must have shape ({n}, 2), got {pos.shape}")
        bad = ~np.isfinite(pos).all(axis=1)
        if bad.any():
            raise FormationError(
                f"position of robot {self.names[int(np.argmax(bad))]} must be "
                f"finite, got {pos[int(np.argmax(bad))].tolist()}"
            )
        for e, (i, j) in enumerate(self.edges):
            actual = float(np.hypot(*(pos[i] - pos[j])))
            if abs(actual - self.distances[e]) > POSITION_RTOL * self.distances[e]:
                raise FormationError(
                    f"positions do not fit edge {self.edge_name(e)}: ||p_i - p_j|| = "
                    f"{actual!r} but d_ij = {self.distances[e]!r}"
                )
        for v in range(n):
            other = self._clash(v, range(v), pos)
            if other is not None:
                raise FormationError(
                    f"positions put robots {self.names[other]} and "
                    f"{self.names[v]} at the same place {pos[v].tolist()}"
                )
        for row in range(len(self.followers)):
            msg = self._triangle_violation(row, pos, "in the positions")
            if msg:
                raise FormationError(msg)
        return pos

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_edges(
        cls,
        edges: Sequence[tuple[str, str, float]],
        names: Sequence[str] | None = None,
        *,
        positions: ArrayLike | None = None,
    ) -> Formation:
        """Build from ``(follower, leader, distance)`` triples of robot names.

        ``names`` fixes the vertex order; by default it is every name in the edges in natural
        order (R1, R2, ..., R10). ``positions`` (optional, in ``names`` order) must fit the
        distances.
        """
        triples = []
        for t, item in enumerate(edges):
            if not _is_sequence(item) or len(item) != 3:
                raise FormationError(
                    f"edge #{t} must be (follower, leader, distance), got {item!r}"
                )
            f, ld, d = item
            for who in (f, ld):
                if not isinstance(who, str):
                    raise FormationError(
                        f"edge #{t} {item!r}: robot names must be strings, got {who!r}"
                    )
            triples.append((f, ld, d))
        if names is None:
            names = sorted({v for f, ld, _ in triples for v in (f, ld)}, key=_natural_key)
        names = _check_names(names)
        index = {name: v for v, name in enumerate(names)}
        idx_edges = []
        for t, (f, ld, _) in enumerate(triples):
            for who in (f, ld):
                if who not in index:
                    raise FormationError(
                        f"edge #{t} ({f} -> {ld}) names unknown robot {who!r}; "
                        f"known robots: {', '.join(names)}"
                    )
            idx_edges.append((index[f], index[ld]))
        return cls(names, tuple(idx_edges), tuple(d for *_, d in triples), positions)

    @classmethod
    def from_points(
        cls,
        points: ArrayLike,
        names: Sequence[str] | None = None,
        *,
        min_angle_deg: float = 20.0,
        max_angle_deg: float = 100.0,
    ) -> Formation:
        """An acyclic minimally persistent graph over a point set (the shape).

        Vertex 0 is the leader and vertex 1 the first follower (attached to 0); every vertex
        i >= 2 follows two earlier vertices j < k whose directions seen from i make an angle
        in ``[min_angle_deg, max_angle_deg]`` (the lower bound keeps the triple away from
        collinear, the upper bound lets a camera with a ~110 deg FOV see both leaders) and,
        among those, the pair with the smallest d_ij + d_ik (ties: lowest (j, k)). Distances
        are the point distances; the points become ``positions``. Names default to R1..RN.
        Headings play no part: for leaders to be ahead of a formation moving in +x, list the
        points front (largest x) to back, as ``SHAPES`` do.
        """
        pts = _check_points(points)
        n = len(pts)
        if names is None:
            names = tuple(f"R{v + 1}" for v in range(n))
        names = _check_names(names)
        if len(names) != n:
            raise FormationError(f"{n} points but {len(names)} names")
        bounds = (min_angle_deg, max_angle_deg)
        numbers = all(isinstance(v, (int, float, np.integer, np.floating))
                      and not isinstance(v, bool) for v in bounds)  # fmt: skip
        lo, hi = (float(min_angle_deg), float(max_angle_deg)) if numbers else (math.nan, math.nan)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi <= 180):
            raise FormationError(
                f"angle bounds must be numbers with 0 < min_angle_deg < max_angle_deg "
                f"<= 180, got [{min_angle_deg!r}, {max_angle_deg!r}]"
            )
        edges: list[tuple[int, int]] = [(1, 0)]
        for i in range(2, n):
            j, k = _pick_leaders(pts, i, lo, hi, names)
            edges += [(i, j), (i, k)]
        dist = tuple(float(np.hypot(*(pts[i] - pts[j]))) for i, j in edges)
        return cls(names, tuple(edges), dist, pts)

    # ------------------------------------------------------------------ queries
    def edge_name(self, e: int) -> str:
        """``e(R2->R1)`` for e_21: follower, then leader."""
        i, j = self.edges[e]
        return f"e({self.names[i]}->{self.names[j]})"

    def index(self, name: str) -> int:
        """The vertex index of robot ``name``."""
        try:
            return self.names.index(name)
        except ValueError:
            raise FormationError(
                f"unknown robot {name!r}; known robots: {', '.join(self.names)}"
            ) from None

    def realize(self) -> np.ndarray:
        """A new ``(N, 2)`` realisation fitting every distance, by the module's convention
        (leader at the origin, first follower at ``(-d, 0)``, others on the left of their
        leaders' line where possible). It ignores ``positions``: equivalent to them (same edge
        lengths), not necessarily congruent."""
        return self._construct()


def _is_sequence(x: object) -> bool:
    return isinstance(x, (Sequence, np.ndarray)) and not isinstance(x, (str, bytes))


def _check_names(names: Sequence[str]) -> tuple[str, ...]:
    if not _is_sequence(names):
        raise FormationError(f"names must be a sequence of strings, got {names!r}")
    names = tuple(str(v) if isinstance(v, np.str_) else v for v in names)
    if len(names) < 2:
        raise FormationError(
            f"a formation needs at least 2 robots, got {len(names)}: {list(names)}"
        )
    seen: set[str] = set()
    for v, name in enumerate(names):
        if not isinstance(name, str) or not name.strip():
            raise FormationError(f"robot name #{v} must be a non-empty string, got {name!r}")
        if name in seen:
            raise FormationError(f"robot name {name!r} is used twice; names must be unique")
        seen.add(name)
    return names


def _check_edge_indices(edges: Sequence[tuple[int, int]], n: int) -> tuple[tuple[int, int], ...]:
    if not _is_sequence(edges):
        raise FormationError(
            f"edges must be a sequence of (follower, leader) index pairs, got {edges!r}"
        )
    out = []
    for e, pair in enumerate(edges):
        try:
            if len(pair) != 2 or any(isinstance(v, bool) for v in pair):
                raise TypeError
            i, j = (operator.index(v) for v in pair)
        except TypeError:
            raise FormationError(
                f"edge #{e} must be a (follower, leader) pair of vertex indices, got {pair!r}"
            ) from None
        if not (0 <= i < n and 0 <= j < n):
            raise FormationError(f"edge #{e} ({i}, {j}) names a vertex outside 0..{n - 1}")
        out.append((i, j))
    return tuple(out)


def _check_points(points: ArrayLike) -> np.ndarray:
    try:
        pts = np.array(points, dtype=float)
    except (TypeError, ValueError):
        raise FormationError("points must be an (N, 2) array of numbers") from None
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
        raise FormationError(f"points must have shape (N, 2) with N >= 2, got {pts.shape}")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        v = int(np.argmax(bad))
        raise FormationError(f"point {v} (R{v + 1}) must be finite, got {pts[v].tolist()}")
    far = np.abs(pts).max(axis=1) > MAX_COORDINATE
    if far.any():  # beyond it the squared distances below overflow and every pair "coincides"
        v = int(np.argmax(far))
        raise FormationError(
            f"point {v} (R{v + 1}) must lie within +-{MAX_COORDINATE:g} m of the origin, got "
            f"{pts[v].tolist()}"
        )
    gap = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    size = gap.max()
    i, j = np.triu_indices(len(pts), 1)
    close = gap[i, j] <= 1e-9 * size
    if close.any():
        a, b = int(i[np.argmax(close)]), int(j[np.argmax(close)])
        raise FormationError(
            f"points {a} and {b} (R{a + 1}, R{b + 1}) coincide at "
            f"{pts[a].tolist()}; robots need distinct places"
        )
    return pts


def _pick_leaders(
    pts: np.ndarray, i: int, lo: float, hi: float, names: tuple[str, ...]
) -> tuple[int, int]:
    """The admissible pair j < k < i with the smallest d_ij + d_ik (see ``from_points``)."""
    j, k = np.triu_indices(i, 1)
    a, b = pts[j] - pts[i], pts[k] - pts[i]
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    dot = (a * b).sum(axis=1)
    angle = np.degrees(np.arctan2(np.abs(cross), dot))
    cost = np.hypot(*a.T) + np.hypot(*b.T)
    ok = (angle >= lo) & (angle <= hi)
    if not ok.any():
        found = ", ".join(
            f"({names[p]}, {names[q]}) {g:.1f}"
            for p, q, g in zip(j[:12], k[:12], angle[:12], strict=True)
        )
        more = f", ... ({len(j)} pairs)" if len(j) > 12 else ""
        raise FormationError(
            f"robot {names[i]} has no pair of earlier robots to follow at an angle within "
            f"[{lo:g}, {hi:g}] deg; angles found (deg): {found}{more}"
        )
    best = cost[ok].min()
    # ties (symmetric shapes) within rounding go to the lowest (j, k): triu order is lexicographic
    pick = int(np.flatnonzero(ok & (cost <= best * (1 + 1e-9)))[0])
    return int(j[pick]), int(k[pick])


def _circle_intersection(
    pj: np.ndarray, pk: np.ndarray, dj: float, dk: float, side: float
) -> np.ndarray:
    """The intersection of the circles (pj, dj) and (pk, dk) on the left (``side = 1``) or the
    right (``-1``) of the directed line pj -> pk."""
    u = pk - pj
    L = float(np.hypot(*u))
    u = u / L
    # height over the line from the triangle's area, Kahan's stable Heron (a >= b >= c); the
    # foot measured from the nearer leader, so thin triangles keep the short edge accurate
    a, b, c = sorted((L, dj, dk), reverse=True)
    area4 = math.sqrt(max((a + (b + c)) * (c - (a - b)) * (c + (a - b)) * (a + (b - c)), 0.0))
    h = area4 / (2 * L)
    shift = (dj - dk) * (dj + dk) / L
    foot = pj + 0.5 * (L + shift) * u if dj <= dk else pk - 0.5 * (L - shift) * u
    return foot + side * h * np.array([-u[1], u[0]])
