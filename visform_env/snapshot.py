"""Snapshots of a PettingZoo env's whole simulation, so planners and MPC baselines can branch
(and ``BatchedSnapshot``, the batched env's: every copy at once).

``FormationEnv.get_state()`` returns an ``EnvSnapshot``; ``set_state(snapshot)`` puts it back.
A snapshot owns copies of everything the future depends on: every array of ``SimState``
(poses, velocities, last inputs, loss timers, the camera's delay line of captured frames, time
and step count), the env's random generator (camera noise, dropout, random starts), the live
agents and the episode length. It is an ordinary frozen dataclass of numpy arrays and plain
values: ``copy.deepcopy`` and ``pickle`` work on it, and restoring copies it in again, so one
snapshot can seed any number of branches.

``copy.deepcopy(env)`` copies the state through a snapshot. Pickling the env itself still
rebuilds a fresh, un-reset env from its constructor arguments (``EzPickle``: what vectorisers
that ship env constructors to worker processes expect); pickle a snapshot to carry a state.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from visform_env.core import SimState

if TYPE_CHECKING:  # pragma: no cover
    from visform_env.batched import BatchedFormationEnv
    from visform_env.parallel import FormationEnv


def _copy_sim(sim: SimState) -> SimState:
    return SimState(**{f.name: getattr(sim, f.name).copy() for f in dataclasses.fields(sim)})


@dataclass(frozen=True)
class EnvSnapshot:
    """The state of one ``FormationEnv`` (see the module docstring)."""

    scenario: str  # the scenario's name, for error messages
    agents: tuple[str, ...]  # the possible agents: a snapshot fits only the same formation
    sim: SimState
    rng: dict[str, Any]  # ``np_random.bit_generator.state``
    live: tuple[str, ...]  # ``env.agents``
    was_reset: bool
    max_steps: int
    trail: tuple[np.ndarray, ...]  # the path ``render()`` draws

    @classmethod
    def capture(cls, env: FormationEnv) -> EnvSnapshot:
        return cls(
            scenario=env.config.name,
            agents=tuple(env.possible_agents),
            sim=_copy_sim(env.state_),
            rng=copy.deepcopy(env.np_random.bit_generator.state),
            live=tuple(env.agents),
            was_reset=env.was_reset,
            max_steps=env.core.max_steps,
            trail=tuple(p.copy() for p in env.trail),
        )

    def restore(self, env: FormationEnv) -> None:
        """Copy this snapshot into ``env`` (which must run the same formation and camera)."""
        if tuple(env.possible_agents) != self.agents:
            raise ValueError(
                f"set_state: the snapshot is of scenario {self.scenario!r} with agents "
                f"{list(self.agents)}; this env ({env.config.name!r}) has {env.possible_agents}"
            )
        _check_sim(env.state_, self.sim, self.scenario, env.config.name)
        for f in dataclasses.fields(SimState):
            np.copyto(getattr(env.state_, f.name), getattr(self.sim, f.name))
        bit_gen = env.np_random.bit_generator
        if type(bit_gen).__name__ != self.rng.get("bit_generator"):
            env.np_random = np.random.Generator(getattr(np.random, self.rng["bit_generator"])())
        env.np_random.bit_generator.state = copy.deepcopy(self.rng)
        env.agents = list(self.live)
        env.was_reset = self.was_reset
        env.core.max_steps = self.max_steps
        env.trail = [p.copy() for p in self.trail]


@dataclass(frozen=True)
class BatchedSnapshot:
    """The state of one ``BatchedFormationEnv``: every copy's simulation and random generator,
    the last observation, which copies ended (``autoreset=False``) and the episode length."""

    scenario: str
    agents: tuple[str, ...]
    sim: SimState  # (B, ...) arrays
    rngs: tuple[dict[str, Any], ...]  # each copy's ``bit_generator.state``
    obs: np.ndarray | None
    done: np.ndarray  # (B,) ended, with how: (terminated, truncated)
    ended: tuple[np.ndarray, np.ndarray]
    max_steps: int

    @classmethod
    def capture(cls, env: BatchedFormationEnv) -> BatchedSnapshot:
        obs, done, ended = env.episode_flags()
        return cls(
            scenario=env.config.name,
            agents=tuple(env.possible_agents),
            sim=_copy_sim(env.state),
            rngs=tuple(copy.deepcopy(r.bit_generator.state) for r in env.rngs),
            obs=obs,
            done=done,
            ended=ended,
            max_steps=env.core.max_steps,
        )

    def restore(self, env: BatchedFormationEnv) -> None:
        """Copy this snapshot into ``env`` (the same formation, camera delay and ``num_envs``)."""
        if tuple(env.possible_agents) != self.agents or env.num_envs != len(self.rngs):
            raise ValueError(
                f"set_state: the snapshot is of {len(self.rngs)} copies of {self.scenario!r} "
                f"with agents {list(self.agents)}; this env has {env.num_envs} copies of "
                f"{env.config.name!r} with {env.possible_agents}"
            )
        _check_sim(env.state, self.sim, self.scenario, env.config.name)
        for f in dataclasses.fields(SimState):
            np.copyto(getattr(env.state, f.name), getattr(self.sim, f.name))
        env.rngs = [_generator(st) for st in self.rngs]
        env.set_episode_flags(self.obs, self.done, self.ended)
        env.core.max_steps = self.max_steps


def _check_sim(have: SimState, want: SimState, scenario: str, other: str) -> None:
    """Every array of a snapshot's ``SimState`` has this env's shape, else a ``ValueError``
    naming the field."""
    for f in dataclasses.fields(SimState):
        a, b = getattr(have, f.name), getattr(want, f.name)
        if a.shape != b.shape:
            raise ValueError(
                f"set_state: snapshot field {f.name} has shape {b.shape}, this env's "
                f"{a.shape} (scenario {scenario!r} vs {other!r}: a different formation or "
                "camera delay)"
            )


def _generator(state: dict[str, Any]) -> np.random.Generator:
    """A generator in the bit-generator state ``state`` (a copy)."""
    gen = np.random.Generator(getattr(np.random, state["bit_generator"])())
    gen.bit_generator.state = copy.deepcopy(state)
    return gen


def check_snapshot(value: object) -> EnvSnapshot:
    """``set_state``'s argument check: a clear error for anything but a snapshot."""
    if isinstance(value, EnvSnapshot):
        return value
    hint = ""
    if isinstance(value, np.ndarray):
        hint = " (an array is what PettingZoo's state() returns: the global state, not a snapshot)"
    raise TypeError(
        f"set_state: expected the EnvSnapshot that get_state() returns, got "
        f"{type(value).__name__}{hint}"
    )
