"""The PettingZoo parallel environment: followers that see their leaders only through a camera.

Agents are the followers (``R2``, ``R3``, ...); the leader ``R1`` is scripted. Each step every
follower receives its camera's view of its (one or two) leaders and its own odometry, and
chooses a normalised (v, omega). The physics lives in ``FormationCore``; this class converts
between its arrays and PettingZoo's dictionaries, validates actions and renders.

Observation (float32, 10 values, the same space for every agent and every scenario):
for each of two leader slots ``(m/a, n/b, seen, d)`` — normalised centred pixel coordinates of
the leader's feature point, whether it was detected, and the slot's desired distance in metres
(pixels zero when not detected; the first follower's second slot is all zeros) — then the
follower's last applied ``(v, omega)`` rescaled to [-1, 1].

Action: ``Box(-1, 1, (2,), float32)``, rescaled linearly to ``[v_min, v_max] x [-w_max, w_max]``;
finite values outside [-1, 1] are clipped.

Reward per follower: ``-formation * sum_j |e_j| - visibility * (leaders out of view) - effort *
|a|^2``, ``e_j = ||r_j|| - d_j`` (weights in ``[reward]``).

Infos, per agent: numbers only, with the same keys, shapes and dtypes at ``reset()`` and every
``step()`` (what TorchRL, RLlib and SuperSuit need). Ground truth, for evaluation; one entry per
leader, in slot order:

- ``barrier`` float64 ``(n,)``: h of eq. (12) with the true camera;
- ``formation_error`` float64 ``(n,)``: ``||r|| - d``;
- ``visible`` bool ``(n,)``: the leader is in front of the camera and inside the image;
- ``leaders`` int64 ``(n,)``: the leaders' indices into ``core.names`` (their names:
  ``env.leader_names(agent)``);
- ``pose`` float64 ``(3,)``: the follower's world ``(x, y, theta)``;
- ``cost`` int: the safe-RL cost of the state just reached, the number of the follower's
  leaders out of its image (0 while it sees them all);
- ``TimeLimit.truncated`` bool.

Per-leader shapes differ between followers with one leader and with two;
``visform_env.slot_infos.SlotInfos`` pads them to the observation's two slots for tools that
stack all agents into one batch.

``get_state()`` / ``set_state()`` snapshot and restore the whole simulation (``copy.deepcopy``
uses them).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle, seeding
from pettingzoo import ParallelEnv

from visform_env.config import ScenarioConfig, load_scenario
from visform_env.core import FormationCore
from visform_env.snapshot import EnvSnapshot, check_snapshot


class FormationEnv(ParallelEnv, EzPickle):
    metadata = {
        "name": "visform_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 20,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: str | ScenarioConfig = "paper_single",
        render_mode: str | None = None,
        max_cycles: int | None = None,
        overrides: Mapping[str, Any] | tuple[str, ...] = (),
        **sections: Mapping[str, Any],
    ):
        EzPickle.__init__(self, scenario, render_mode, max_cycles, overrides, **sections)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: expected one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        config = load_scenario(scenario, overrides, **sections)
        if max_cycles is not None:
            config = load_scenario(config, {"episode.max_cycles": _max_cycles(max_cycles)})
        self.config = config
        self.core = FormationCore(config)
        self.render_mode = render_mode
        self.possible_agents = list(self.core.agents)
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._slots = [np.flatnonzero(m) for m in self.core.slot_mask]  # each agent's leaders
        low, high = self.core.obs_low, self.core.obs_high
        # one space object per agent (each seeds its own sampler), built once, the same object
        # on every call
        self.observation_spaces = {
            a: spaces.Box(low, high, dtype=np.float32) for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32) for a in self.possible_agents
        }
        self.state_ = self.core.new_state(1)
        self.np_random, _ = seeding.np_random()
        self._was_reset = False
        self._renderer = None
        self._trail: list[np.ndarray] = []

    # ----------------------------------------------------------------- spaces

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[self._agent(agent)]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[self._agent(agent)]

    def _agent(self, agent: str) -> str:
        if agent not in self._index:
            raise KeyError(f"unknown agent {agent!r}; agents are {self.possible_agents}")
        return agent

    @property
    def max_cycles(self) -> int:
        return self.core.max_steps

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self.core.max_steps = _max_cycles(value)

    @property
    def time(self) -> float:
        return float(self.state_.t[0])

    # ----------------------------------------------------------------- API

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.np_random, _ = seeding.np_random(seed)
        self.core.reset(self.state_, [self.np_random])
        self._was_reset = True
        self.agents = list(self.possible_agents)
        self._trail = [self.state_.poses[0].copy()]
        obs = self._observations()
        return obs, self._infos(truncated=False)

    def step(self, actions: Mapping[str, Any]):
        if not self._was_reset:
            raise RuntimeError("step() called before reset()")
        if not self.agents:
            raise RuntimeError(
                "step() called after the episode ended (all agents are done); call reset()"
            )
        return self._step_array(self.validate_actions(actions))

    def _step_array(self, action: np.ndarray):
        """``step`` for an already validated ``(F, 2)`` action array."""
        rewards, terminated, truncated = self.core.step(self.state_, action[None], [self.np_random])
        term, trunc = bool(terminated[0]), bool(truncated[0])
        if self.render_mode is not None:  # the path drawn by render()
            self._trail.append(self.state_.poses[0].copy())
        obs = self._observations()
        infos = self._infos(truncated=trunc)
        agents = self.agents
        rew = dict(zip(agents, rewards[0, [self._index[a] for a in agents]].tolist(), strict=True))
        terms = dict.fromkeys(agents, term)
        truncs = dict.fromkeys(agents, trunc)
        if term or trunc:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rew, terms, truncs, infos

    def validate_actions(self, actions: Mapping[str, Any]) -> np.ndarray:
        """Check an action dict and return it as ``(F, 2)`` in ``possible_agents`` order."""
        if not isinstance(actions, Mapping):
            raise TypeError(f"actions: expected a dict agent -> action, got {type(actions)}")
        unknown = [a for a in actions if a not in self._index]
        if unknown:
            raise ValueError(f"actions for unknown agent(s) {unknown}; agents are {self.agents}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for agent(s) {missing}; every live agent must act")
        out = np.zeros((len(self.possible_agents), 2))
        for agent, act in actions.items():
            try:
                arr = np.asarray(act)
            except (ValueError, TypeError) as e:
                raise ValueError(f"action for {agent}: not an array of 2 numbers ({e})") from None
            if arr.dtype.kind not in "fiu":
                raise ValueError(
                    f"action for {agent}: expected real numbers, got dtype {arr.dtype}"
                )
            if arr.shape != (2,):
                raise ValueError(f"action for {agent}: expected shape (2,), got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"action for {agent}: expected finite values, got {arr.tolist()}")
            out[self._index[agent]] = arr
        return out

    def _observations(self) -> dict[str, np.ndarray]:
        obs = self.core.observe(self.state_)[0]
        return {a: obs[self._index[a]] for a in self.agents}

    def _infos(self, truncated: bool) -> dict[str, dict[str, Any]]:
        # numbers only, the same keys, shapes and dtypes at reset and every step (see the module
        # docstring): TorchRL builds its specs from the reset's infos
        s, core = self.state_, self.core
        cost = core.cost(s)[0].tolist()
        out = {}
        for a in self.agents:
            i = self._index[a]
            slots = self._slots[i]  # integer indexing copies: fresh arrays every step
            out[a] = {
                "barrier": s.barrier[0, i, slots],
                "formation_error": s.formation_error[0, i, slots],
                "visible": s.visible[0, i, slots],
                "leaders": core.leader_index[i].copy(),
                "pose": s.poses[0, core.followers[i]].copy(),
                "cost": cost[i],
                "TimeLimit.truncated": truncated,
            }
        return out

    def leader_names(self, agent: str) -> tuple[str, ...]:
        """The names of ``agent``'s leaders, in the order of its per-leader info entries
        (``info["leaders"]`` holds their indices into ``core.names``)."""
        return self.core.leader_names[self._index[self._agent(agent)]]

    # ----------------------------------------------------------------- snapshots

    def get_state(self) -> EnvSnapshot:
        """A copy of the whole simulation (robots, camera delay line, loss timers, step count,
        random generator, live agents) that ``set_state`` restores, so a planner can branch:
        after ``set_state(s)`` the same actions give the same future as from where ``s`` was
        taken. Not PettingZoo's ``state()`` (a global observation array, not provided)."""
        return EnvSnapshot.capture(self)

    def set_state(self, snapshot: EnvSnapshot) -> None:
        """Restore a ``get_state()`` snapshot of an env of the same scenario (copied in, so one
        snapshot can seed many branches)."""
        check_snapshot(snapshot).restore(self)

    def __deepcopy__(self, memo: dict) -> FormationEnv:
        # EzPickle alone would rebuild a fresh, un-reset env: copy the simulation as well
        args, kwargs = self._ezpickle_args, self._ezpickle_kwargs
        new = type(self)(*copy.deepcopy(args, memo), **copy.deepcopy(kwargs, memo))
        new.set_state(self.get_state())
        memo[id(self)] = new
        return new

    # ----------------------------------------------------------------- rendering

    def render(self):
        if self.render_mode is None:
            import gymnasium

            gymnasium.logger.warn("render() called without a render_mode; nothing to render")
            return None
        from visform_env.rendering import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.core, human=self.render_mode == "human")
        frame = self._renderer.draw(self.state_, np.asarray(self._trail))
        return frame if self.render_mode == "rgb_array" else None

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _max_cycles(value: object) -> int:
    """PettingZoo's episode length, as the constructor and the property setter take it."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"max_cycles: expected an integer >= 1, got {value!r}")
    return value
