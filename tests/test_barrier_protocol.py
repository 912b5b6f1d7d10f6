"""The barrier protocol (visform.safety.barriers.protocol): the registry, the composition in
``[barriers] priority`` order in both shields, the row budget, and bad ``[barriers]`` input named
before any step."""

from __future__ import annotations

import numpy as np
import pytest

import visform_env as ve
from visform.safety.barriers import compose, registry
from visform.safety.barriers.protocol import BarrierSet, box_implies, fit_budget
from visform.safety.collision import CollisionRows
from visform.safety.shield import BatchedSafetyShield, SafetyShield
from visform_env.batched import BatchedFormationEnv
from visform_env.config import ConfigError
from visform_env.scenario import load_scenario


def test_every_barrier_module_is_registered():
    assert set(registry()) == {"collision", "line_of_sight", "user", "visibility"}


@pytest.mark.parametrize(("sets", "match"), [
    ({"barriers.priority": ["collision", "sight", "visibility"]},
     r"barriers.priority: unknown barrier 'sight'; barriers are collision, line_of_sight"),
    ({"barriers.priority": ["collision", "user"]}, "expected 'visibility' in the list"),
    ({"barriers.sight.margin": 0.1}, "barriers.sight: unknown barrier"),
    ({"barriers.line_of_sight.marginn": 0.1},
     "barriers.line_of_sight.marginn: unknown field; .* has enabled, margin"),
    ({"barriers.line_of_sight.margin": float("nan")}, "barriers.line_of_sight.margin"),
    ({"barriers.line_of_sight.margin": float("inf")}, "barriers.line_of_sight.margin"),
    ({"barriers.collision.margin": 0.1}, r"barriers.collision: .*\[collision\]"),
])  # fmt: skip
@pytest.mark.parametrize("batched", [False, True])
def test_bad_barriers_are_named_before_any_step(sets, match, batched):
    cfg = load_scenario("dense10", sets)  # the section loads: the barriers check it
    with pytest.raises(ConfigError, match=match):
        if batched:
            BatchedSafetyShield(BatchedFormationEnv(cfg, 2))
        else:
            SafetyShield(ve.parallel_env(cfg))


def test_repeated_priority_is_refused_at_load():
    with pytest.raises(ConfigError, match="barriers.priority: .*repeated: collision"):
        load_scenario("dense10", {"barriers.priority": ["collision", "collision", "visibility"]})


def test_a_callers_rows_need_user_in_the_priority():
    cfg = load_scenario("dense10", {"barriers.priority": ["collision", "visibility"]})
    with pytest.raises(ConfigError, match="extra_rows was given but the list has no 'user'"):
        SafetyShield(ve.parallel_env(cfg), extra_rows=lambda env: None)


def test_collision_alone_gives_collision_rows_unchanged():
    """With line_of_sight off the composed rows are CollisionRows' arrays themselves (the
    visibility results before the protocol, bit for bit: scripts/barrier_hashes.py)."""
    cfg = load_scenario("dense10", ["barriers.line_of_sight.enabled=false"])
    env = BatchedFormationEnv(cfg, 3)
    env.reset(seed=4)
    got = compose(cfg).rows(env)
    want = CollisionRows(cfg)(env)
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype and np.array_equal(g, w)


def test_priority_orders_the_rows():
    """The caller's row first when ``user`` leads the list, last by default (crossing: its
    collision rows fit the budget with the caller's, so the rows are concatenated as listed)."""
    n = len(load_scenario("crossing").formation_graph.followers)

    def cap(env):
        return (np.tile([-1.0, 0.0], (n, 1, 1)), np.full((n, 1), -1.0), np.ones((n, 1), bool))

    first = load_scenario("crossing", {"barriers.priority": ["user", "collision", "visibility"]})
    env = ve.parallel_env(first)
    env.reset(seed=0)
    A, b, active = SafetyShield(env, extra_rows=cap).extra_rows(env.unwrapped)
    assert np.array_equal(A[:, 0], np.tile([-1.0, 0.0], (n, 1))) and np.all(b[:, 0] == -1.0)
    last = load_scenario("crossing", ["barriers.line_of_sight.enabled=false"])
    env = ve.parallel_env(last)
    env.reset(seed=0)
    A, b, active = SafetyShield(env, extra_rows=cap).extra_rows(env.unwrapped)
    assert np.array_equal(A[:, -1], np.tile([-1.0, 0.0], (n, 1))) and np.all(b[:, -1] == -1.0)


def test_single_and_batched_shields_compose_the_same_rows():
    cfg = load_scenario("dense10", ["barriers.line_of_sight.enabled=true"])
    single = SafetyShield(ve.parallel_env(cfg))
    single.reset(seed=3)
    batched = BatchedSafetyShield(BatchedFormationEnv(cfg, 1))
    batched.reset(seed=3)
    one = single.extra_rows(single.unwrapped)
    many = batched.extra_rows(batched.unwrapped)
    assert single.extra_rows.names == ("collision", "line_of_sight")
    for a, b in zip(one, many, strict=True):
        assert np.array_equal(a, b[0])


def test_budget_drops_box_implied_rows_first_then_the_last():
    lower, upper = np.array([-1.5, -2.0]), np.array([1.5, 2.0])
    A = np.array([[[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]])
    b = np.array([[-2.0, 0.5, 1.0, 0.1]])  # row 0: v >= -2 holds on the whole box
    active = np.ones((1, 4), bool)
    assert box_implies(A, b, lower, upper).tolist() == [[True, False, False, False]]
    A2, b2, act2, dropped, _ = fit_budget(A, b, active, lower, upper, 2)
    assert act2.tolist() == [[True, True]] and b2.tolist() == [[0.5, 1.0]]
    assert dropped.tolist() == [1]  # the last row that mattered


YIELDING = {"barriers.priority": ["collision", "user", "visibility", "line_of_sight"],
            "barriers.line_of_sight.enabled": True}


@pytest.mark.parametrize("batched", [False, True])
def test_barriers_after_visibility_yield(batched):
    """``line_of_sight`` after ``visibility`` yields; before it (the default) nothing does,
    and the shield hands the filter the three arrays it always did."""
    for sets, want in ((YIELDING, {"line_of_sight"}), ({"barriers.line_of_sight.enabled": True},
                                                       set())):  # fmt: skip
        cfg = load_scenario("dense10", sets)
        env = (BatchedSafetyShield(BatchedFormationEnv(cfg, 2)) if batched
               else SafetyShield(ve.parallel_env(cfg)))  # fmt: skip
        assert env.extra_rows.yielding == want
        env.reset(seed=1)
        env.extra_rows(env.unwrapped)
        if not want:
            assert env.extra_rows.yields_for(env.unwrapped) is None


class _Fixed:
    """A barrier giving the same rows every step."""

    def __init__(self, name, K, act):
        self.name, self.K, self.act = name, K, act

    def rows(self, env):
        shape = (1, 2, self.K)
        return np.zeros(shape + (2,)) + [1.0, 0.0], np.full(shape, 0.5), np.full(shape, self.act)


@pytest.mark.parametrize("batched", [False, True])
def test_yields_mark_the_rows_of_the_barriers_after_visibility(batched):
    cfg = load_scenario("dense10")
    env = BatchedFormationEnv(cfg, 1) if batched else ve.parallel_env(cfg)
    box = (np.array([-1.5, -2.0]), np.array([1.5, 2.0]))
    both = BarrierSet([_Fixed("collision", 3, True), _Fixed("line_of_sight", 2, True)], *box,
                      yielding=("line_of_sight",))  # fmt: skip
    A, b, active = both(env)
    yields = both.yields_for(env)
    assert yields.shape == b.shape
    assert yields[..., :3].sum() == 0 and yields[..., 3:].all()
    idle = BarrierSet([_Fixed("collision", 3, True), _Fixed("line_of_sight", 2, False)], *box,
                      yielding=("line_of_sight",))  # fmt: skip
    idle(env)
    assert idle.yields_for(env) is not None  # inactive rows keep their mark; none is active
    none = BarrierSet([_Fixed("collision", 3, True)], *box, yielding=("line_of_sight",))
    none(env)
    assert none.yields_for(env) is None


def test_budget_keeps_yields_with_their_rows():
    lower, upper = np.array([-1.5, -2.0]), np.array([1.5, 2.0])
    A = np.array([[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [-1.0, 0.0]]])
    b = np.array([[-2.0, 1.0, 0.1, -1.0]])  # row 0 holds on the whole box: dropped first
    active = np.ones((1, 4), bool)
    yields = np.array([[False, False, True, True]])
    _, b2, act2, dropped, y2 = fit_budget(A, b, active, lower, upper, 2, yields)
    assert b2.tolist() == [[1.0, 0.1]] and y2.tolist() == [[False, True]]
    assert dropped.tolist() == [1]
