"""The collision barrier as an instance of the protocol: ``visform.safety.collision.CollisionRows``
(C1 to C3 there: a barrier on the distance between two robots' reference points, linear in the
input, split reciprocally between followers), configured by the scenario's ``[collision]``
section (``visform_env.config_bodies.CollisionConfig``), on where ``collision.enabled``.

``CollisionRows(config)`` keeps its call shape, ``rows(env) -> (A, b, active)`` in the env's
shape; this module only adds the copy axis the protocol uses."""

from __future__ import annotations

from typing import Any

from visform.safety.barriers.protocol import BarrierSpec, Rows, as_batched, register
from visform.safety.collision import CollisionRows
from visform_env.config import ScenarioConfig


class CollisionBarrier:
    """``CollisionRows`` with the copy axis."""

    name = "collision"

    def __init__(self, config: ScenarioConfig):
        self.collision_rows = CollisionRows(config)

    def rows(self, env: Any) -> Rows | None:
        return as_batched(env, self.collision_rows(env))

    def attach(self, source: Any) -> None:
        self.collision_rows.attach(source)  # range sensing: the shield's leader tracks

    def get_state(self) -> dict | None:
        return self.collision_rows.get_state()

    def set_state(self, state: dict) -> None:
        self.collision_rows.set_state(state)


def build(config: ScenarioConfig, table: None) -> CollisionBarrier | None:
    return CollisionBarrier(config) if config.collision.enabled else None


SPEC = register(BarrierSpec(
    name="collision",
    build=build,
    section=None,
    summary="configured by the scenario's [collision] section",
))  # fmt: skip
