"""The PettingZoo parallel environment: followers that see their leaders only through a camera.

``FormationEnv``'s docstring is the environment's card (observation, action, reward, infos,
start, end, versions). Users pin a version through ``visform_env.visform_v0``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle, seeding
from pettingzoo import ParallelEnv

from visform_env.config import ScenarioConfig
from visform_env.core import FormationCore, SimState, check_seed
from visform_env.global_state import global_state, state_dim
from visform_env.scenario import load_scenario
from visform_env.snapshot import EnvSnapshot, check_snapshot


class FormationEnv(ParallelEnv, EzPickle):
    r"""## Description

    Unicycle robots keep a distance-based formation behind a scripted leader ``R1``, each
    seeing its leaders only through a forward camera with a limited field of view. The agents
    are the followers ``R2, R3, ...``; each has one or two leaders (its formation graph is
    acyclic and minimally persistent: ``R2`` follows ``R1`` alone, every later follower two
    earlier robots). A follower observes its leaders' feature points in its image and its
    own last input, and chooses a normalised ``(v, omega)``. It must reach its desired
    distances without letting a leader leave the image: the visibility barrier
    ``h = 1 - (m/a)^k - (n/b)^k`` (eq. 12) must stay >= 0. ``visform.safety.shield.SafetyShield``
    wraps this env with the paper's CBF-QP (eq. 13) that enforces it.

    The physics is ``visform_env.core.FormationCore`` at one copy: exact unicycle steps
    (eq. 1) of ``episode.dt`` s with the action held (zero-order hold), the leader on its
    ``[leader]`` trajectory, pixels by eq. (6) through ``[camera]``, perturbed by ``[noise]``.
    Scenarios: ``visform_env.list_scenarios()`` (``paper_single``, ``paper_triangle``, ...).

    ## Arguments

    | argument | default | meaning |
    |---|---|---|
    | ``scenario`` | ``"paper_single"`` | scenario name, TOML path or ``ScenarioConfig`` |
    | ``render_mode`` | ``None`` | ``None``, ``"human"`` (a window) or ``"rgb_array"`` (frames) |
    | ``max_cycles`` | ``None`` | episode length in steps (>= 1), as ``episode.max_cycles`` |
    | ``overrides`` | ``()`` | dotted: ``{"leader.speed": 1.2}`` or ``["leader.speed=1.2"]`` |
    | ``agent_names`` | ``"robots"`` | ``R2, R3, ...``; ``"pettingzoo"``: ``follower_0, ...`` |
    | ``padded_infos`` | ``False`` | per-leader infos padded to two slots, plus ``leader_mask`` |
    | ``**sections`` | | whole tables: ``leader={"speed": 1.2}``, ``noise={"pixel_std": 1.0}`` |

    Every value is validated (``visform_env.config``); a bad one raises ``ConfigError``
    naming ``section.field``.

    ## Observation space

    ``Box(low, high, (10,), float32)``, the same for every agent and every scenario
    (``visform_env.core.observation_bounds``). Two leader slots of four values, the agent's
    leaders in increasing robot index; an agent with one leader has its second slot all
    zeros.

    | index | value | range | meaning |
    |---|---|---|---|
    | 0 | ``m / a`` | [-1, 1] | leader 1's horizontal pixel (eq. 6, centred) over the half-width |
    | 1 | ``n / b`` | [-1, 1] | leader 1's vertical pixel over the half-height (< 0 when seen) |
    | 2 | seen | {0, 1} | 1 if leader 1 was detected in this frame |
    | 3 | ``d_1`` | [0, 100] | desired distance to leader 1 (m) |
    | 4-7 | | | the same for leader 2 |
    | 8 | ``v`` | [-1, 1] | own last applied linear speed, in the action's scale |
    | 9 | ``omega`` | [-1, 1] | own last applied turn rate, in the action's scale |

    Pixels are 0 where the leader was not detected (out of the image, behind the camera,
    dropped by ``noise.dropout``, or hidden by another robot's body with ``camera.occlusion``).
    They are the frame of ``noise.delay_frames`` steps ago, with ``noise.pixel_std`` px
    Gaussian noise and optional rounding; the last input is exact.

    (A policy trained with ``--hp observe=velocity`` appends six values of its own, its
    tracker's leader-velocity estimates; ``train.observe``. This space does not change.)

    ## Action space

    ``Box(-1, 1, (2,), float32)`` per agent, mapped linearly onto
    ``[v_min, v_max] x [-omega_max, omega_max]`` (``[robot]``, m/s and rad/s); finite values
    outside [-1, 1] are clipped. Every live agent must act each step; a missing, unknown,
    misshaped or non-finite action raises ``ValueError`` naming the agent.

    ## Rewards

    Per agent and step, with ``e_j = ||r_j|| - d_j`` the true distance error to each leader
    and ``a`` the clipped action (weights from ``[reward]``, defaults 1, 1, 0.01)::

        r = -formation * sum_j |e_j| - visibility * (leaders truly out of view) - effort * |a|^2

    ## Infos

    Numbers only, with the same keys, shapes and dtypes at ``reset()`` and at every ``step()``
    (TorchRL builds its specs from the reset's), bare and behind the shield. Ground truth for
    evaluation, per agent; arrays have one entry per leader (``n_j`` = 1 or 2) in slot order,
    fresh every step:

    | key | type, shape | meaning |
    |---|---|---|
    | ``barrier`` | float64 ``(n_j,)`` | true ``h``, eq. (12), floored at -100 (behind the camera) |
    | ``formation_error`` | float64 ``(n_j,)`` | ``||r_j|| - d_j`` (m) |
    | ``visible`` | bool ``(n_j,)`` | leader in front of the camera and inside the image |
    | ``leaders`` | int64 ``(n_j,)`` | the leaders' indices into ``core.names`` (see below) |
    | ``pose`` | float64 ``(3,)`` | own world pose ``(x, y, theta)``, m and rad |
    | ``cost`` | int | the safe-RL cost: how many of its leaders are out of its image now |
    | ``occluded`` | bool ``(n_j,)`` | another robot's body hides it (``camera.occlusion``) |
    | ``min_separation`` | float | the least gap between its body and another robot's (m) |
    | ``collisions`` | int | how many robots' bodies its body overlaps now |
    | ``TimeLimit.truncated`` | bool | the episode was cut by its length |

    ``leader_names(agent)`` gives the leaders' names (``("R1", "R2")``) in the same order.
    ``cost`` counts what the reward's visibility term weighs; it is 0 at every step where the
    follower sees all its leaders (``metrics.json``'s ``episode_cost`` sums it per follower).

    Behind ``SafetyShield`` each agent's info gains (neutral values at ``reset()``, where the
    shield has not acted: zeros, False, status 0): ``shield_active`` (bool: the shield changed
    the input or its QP was not plainly optimal), ``action_nominal`` and ``action_safe``
    (float32 ``(2,)``, normalised), ``shield_delta`` (float, ``||u* - u_hat||`` in physical
    units), ``qp_status`` (int, a ``visform.safety.qp.QPStatus`` code: 0 optimal, 1 relaxed, 2
    invalid, 3 coasting, 4 lost), ``slack`` (float64 ``(n_j,)``), ``shield_rows`` and
    ``leaders_out_of_view`` (bool ``(n_j,)``: the leader did / did not give a CBF row; at
    reset, not detected in the first frame), ``barrier_estimate`` and ``barrier_predicted``
    (float64 ``(n_j,)``: ``h`` as the follower believes it now, and predicted after the step;
    0 without a row).

    Per-leader shapes differ between agents with one leader and with two. With
    ``padded_infos=True`` every per-leader entry (the env's and the shield's) has the two
    observation slots, ``(2,)``, for every agent, and each info gains ``leader_mask`` (bool
    ``(2,)``, True for a real leader): one shape across agents, as tools that stack all
    agents into one batch (a TorchRL group, a shared policy) need. An empty slot reads 0,
    False, and -1 for ``leaders``. (``visform_env.slot_infos.SlotInfos`` pads an env built
    without the option, from outside.)

    With ``agent_names="pettingzoo"`` the agents are ``follower_0, follower_1, ...`` (the
    followers ``R2, R3, ...`` in that order); the robots keep their names everywhere else
    (``leader_names``, ``core.names``, the state's entries, the renders).

    ## Global state

    ``state()`` is PettingZoo's global state for a centralised critic: one float32 vector of
    ground truth within ``state_space`` (``Box(-inf, inf, (1 + 5 R + 10 F,))`` for ``R``
    robots, ``F`` followers; 21 entries on ``paper_single``, 36 on ``paper_triangle``).
    ``visform_env.global_state.state_names(env.core)`` names each entry, in this order:

    | entries | value | frame, units |
    |---|---|---|
    | 1 | ``steps / max_steps`` | the episode's elapsed fraction (1 at truncation) |
    | 5 per robot, ``R1`` first | ``x, y, theta, vx, vy`` | world frame; m, rad in [-pi, pi), m/s |
    | 2 per follower | last applied ``v, omega`` | physical units, m/s and rad/s |
    | 4 per follower and slot | ``rel_x, rel_y, h, real`` | see below |

    ``rel_x, rel_y``: the slot's leader in its follower's body frame (x forward, y left, m);
    ``h``: the true barrier (eq. 12); ``real``: 1 for a real leader, and all four are 0 in a
    follower's empty slot.
    The leader's velocity is its current one on its trajectory, a follower's its velocity over
    the last step. Behind ``SafetyShield``, ``state()`` and ``state_space`` also carry the
    filter's per-leader estimates (what each follower believes: ``visform.safety.shield``).

    ## Snapshots

    ``get_state()`` returns a copy of the whole simulation (poses, velocities, last inputs,
    loss timers, the camera's delay line, time, step count, the random generator, the live
    agents) and ``set_state(s)`` restores it, so a planner can branch from a state; behind
    ``SafetyShield`` the snapshot also holds the filter's leader tracks. ``copy.deepcopy``
    copies the state. (``state()`` is the global-state vector above, not a snapshot.)

    ## Starting state

    The leader starts on its trajectory at t = 0. Followers stand in the ``[formation]``
    shape turned to the leader's heading, each facing the mean of its leaders, unless
    ``[initial].poses`` places them; fixed poses that leave a leader out of view raise
    ``ValueError`` at construction. With ``initial.random`` each follower's position gets
    Gaussian noise of ``position_std`` m and its heading ``heading_std_deg``, redrawn until
    every true barrier is >= 0.1 (at most ``max_tries`` draws, else ``RuntimeError``). Last
    inputs start at zero. ``reset(seed=s)`` seeds the generator of the random start and noise.

    ## Episode end

    All agents end together. Truncation after ``episode.steps`` steps (``max_cycles`` if
    given, else ``round(duration / dt)``; 400 on ``paper_single``, 600 on
    ``paper_triangle``). Termination when some follower has had a leader out of view for
    longer than ``episode.lost_timeout`` s (default infinite: never). ``agents`` is then
    empty and ``step`` raises ``RuntimeError`` until ``reset``.

    ## Version history

    - v0 (``visform_v0``, visform 0.1.0): the initial release.
    """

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
        *,
        agent_names: str = "robots",
        padded_infos: bool = False,
        **sections: Mapping[str, Any],
    ):
        EzPickle.__init__(
            self, scenario, render_mode, max_cycles, overrides, agent_names=agent_names,
            padded_infos=padded_infos, **sections,
        )  # fmt: skip
        if agent_names not in AGENT_NAMES:
            raise ValueError(f"agent_names: expected one of {AGENT_NAMES}, got {agent_names!r}")
        if not isinstance(padded_infos, bool):
            raise ValueError(f"padded_infos: expected True or False, got {padded_infos!r}")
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
        if agent_names == "pettingzoo":
            self.possible_agents = [f"follower_{i}" for i in range(self.core.n_followers)]
        else:
            self.possible_agents = list(self.core.agents)
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.padded_infos = padded_infos
        # each agent's leaders' slots: its real ones, or both slots when the infos are padded
        mask = self.core.slot_mask
        self._slots = [np.arange(2) if padded_infos else np.flatnonzero(m) for m in mask]
        # the infos' per-leader entries of all agents in one gather per array (a fresh copy
        # every step, ``_infos``): every agent's leader slots as flat indices into the state's
        # ``(1, F, 2)`` arrays, and each agent's span of the gathered entries
        self._slot_flat = np.concatenate([2 * i + s for i, s in enumerate(self._slots)])
        ends = np.cumsum([len(s) for s in self._slots]).tolist()
        self._slot_span = [slice(e - len(s), e) for e, s in zip(ends, self._slots, strict=True)]
        # per gathered entry: a real leader (False only in a padded slot), its robot index
        self._slot_real = mask.ravel().take(self._slot_flat)
        self._leaders_flat = np.where(self._slot_real, self.core.slot_leaders.ravel(), -1).take(
            self._slot_flat
        ) if padded_infos else np.concatenate(self.core.leader_index)
        low, high = self.core.obs_low, self.core.obs_high
        # one space object per agent (each seeds its own sampler), built once, the same object
        # on every call
        self.observation_spaces = {
            a: spaces.Box(0, 255, self.core.image_shape, dtype=np.uint8) if self.core.image_obs
            else spaces.Box(low, high, dtype=np.float32)
            for a in self.possible_agents
        }  # fmt: skip
        self.action_spaces = {
            a: spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32) for a in self.possible_agents
        }
        self.state_space = spaces.Box(-np.inf, np.inf, (state_dim(self.core),), np.float32)
        self.state_ = self.core.new_state(1)
        self.np_random, _ = seeding.np_random()
        self._was_reset = False
        self._last_obs: np.ndarray | None = None  # _observations' array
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

    @property
    def was_reset(self) -> bool:
        """Whether ``reset()`` has run (``step()`` refuses before it); a snapshot carries it."""
        return self._was_reset

    @was_reset.setter
    def was_reset(self, value: bool) -> None:
        self._was_reset = bool(value)

    @property
    def trail(self) -> list[np.ndarray]:
        """The leader's poses since the reset, the path ``render()`` draws (a snapshot carries
        it)."""
        return self._trail

    @trail.setter
    def trail(self, poses: list[np.ndarray]) -> None:
        self._trail = list(poses)

    # ----------------------------------------------------------------- arrays
    # The env as arrays over all agents at once, for code that filters or records every agent
    # in one pass (``visform.safety.shield.SafetyShield``, ``visform_env.slot_infos``): read them,
    # do not write them. ``BatchedFormationEnv`` has ``sim_state`` and ``step_array`` too.

    @property
    def sim_state(self) -> SimState:
        """The simulation state, one copy (``FormationCore``'s ``(1, ...)`` arrays); the same
        object as ``state_``, under the name ``BatchedFormationEnv`` gives its ``B`` copies."""
        return self.state_

    @property
    def agent_index(self) -> Mapping[str, int]:
        """Each agent's row in the ``(F, ...)`` arrays (``possible_agents`` order)."""
        return self._index

    @property
    def slot_flat(self) -> np.ndarray:
        """Every agent's leader slots as flat indices into the state's ``(1, F, 2)`` per-slot
        arrays, agent after agent: one ``take`` gathers all agents' per-leader entries."""
        return self._slot_flat

    @property
    def slot_span(self) -> list[slice]:
        """Per agent (by ``agent_index``), its span of a ``take(slot_flat)`` gather."""
        return self._slot_span

    @property
    def slot_real(self) -> np.ndarray:
        """Per entry of a ``take(slot_flat)`` gather, whether it is a real leader (False: a
        padded slot, ``padded_infos=True``)."""
        return self._slot_real

    @property
    def obs_array(self) -> np.ndarray | None:
        """The last observations as the shield reads them, one ``(F, OBS_DIM)`` float32 array of
        the camera's coordinates: the returned observation dict's rows are views of it (with
        image observations the dict holds images and this the coordinates behind them); None
        before the first reset."""
        return self._last_obs

    # ----------------------------------------------------------------- API

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.np_random, _ = seeding.np_random(check_seed(seed))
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
        return self.step_array(self.validate_actions(actions))

    def step_array(self, action: np.ndarray):
        """``step`` for an ``(F, 2)`` action array ``validate_actions`` already passed (the
        shield's: it checks the caller's actions, then applies its own)."""
        rewards, terminated, truncated = self.core.step(self.state_, action[None], [self.np_random])
        term, trunc = bool(terminated[0]), bool(truncated[0])
        if self.render_mode is not None:  # the path drawn by render()
            self._trail.append(self.state_.poses[0].copy())
        obs = self._observations()
        infos = self._infos(truncated=trunc)
        agents, index = self.agents, self._index
        reward = rewards[0].tolist()
        rew = {a: reward[index[a]] for a in agents}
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
        fast = self._validate_fast(actions)
        if fast is not None:
            return fast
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

    def _validate_fast(self, actions: Mapping[str, Any]) -> np.ndarray | None:
        """``validate_actions`` for the common case, checked in one pass: a numpy array of two
        finite reals for every agent. None when anything differs; the full check then names
        what is wrong."""
        order = self.possible_agents
        if len(actions) != len(order):
            return None
        try:
            acts = [actions[a] for a in order]
        except KeyError:
            return None
        for act in acts:
            if type(act) is not np.ndarray or act.shape != (2,) or act.dtype.kind not in "fiu":
                return None
        out = np.array(acts, dtype=np.float64)
        # any NaN or inf makes the sum non-finite (finite actions whose sum overflows only take
        # the full check): one reduction instead of isfinite and all
        return out if math.isfinite(out.sum()) else None

    def _observations(self) -> dict[str, np.ndarray]:
        # the (F, OBS_DIM) array the returned rows are views of, for the shield to copy
        obs = self._last_obs = self.core.observe(self.state_)[0]
        if self.core.image_obs:  # each follower's camera image; the shield still reads obs
            obs = self.core.observation(self.state_)[0]
        return {a: obs[self._index[a]] for a in self.agents}

    def _infos(self, truncated: bool) -> dict[str, dict[str, Any]]:
        # numbers only, the same keys, shapes and dtypes at reset and every step (see the module
        # docstring): TorchRL builds its specs from the reset's infos
        s, core = self.state_, self.core
        cost = core.cost(s)[0].tolist()
        sep, hits = (x[0].tolist() for x in core.separation(s))
        # one gather (a copy: fresh arrays every step) per array for all agents; each agent's
        # entries are its span of it
        flat, span = self._slot_flat, self._slot_span
        barrier, error = s.barrier.take(flat), s.formation_error.take(flat)
        visible, occluded = s.visible.take(flat), s.occluded.take(flat)
        leaders, poses = self._leaders_flat.copy(), s.poses[0].take(core.followers, axis=0)
        real = self._slot_real.copy()
        out = {}
        for a in self.agents:
            i = self._index[a]
            j = span[i]
            out[a] = {
                "barrier": barrier[j],
                "formation_error": error[j],
                "visible": visible[j],
                "leaders": leaders[j],
                "pose": poses[i],
                "cost": cost[i],
                "occluded": occluded[j],
                "min_separation": sep[i],
                "collisions": hits[i],
                "TimeLimit.truncated": truncated,
            }
            if self.padded_infos:
                out[a]["leader_mask"] = real[j]
        return out

    def state(self) -> np.ndarray:
        """The global state ``(state_dim,)`` float32 (``visform_env.global_state``'s layout:
        every robot's world pose and velocity, the followers' last inputs, each leader in its
        follower's body frame and the true barriers), a fresh array, for a centralised
        critic; within ``state_space``."""
        if not self._was_reset:
            raise RuntimeError("state() called before reset()")
        return global_state(self.core, self.state_)[0]

    def leader_names(self, agent: str) -> tuple[str, ...]:
        """The names of ``agent``'s leaders, in the order of its per-leader info entries
        (``info["leaders"]`` holds their indices into ``core.names``)."""
        return self.core.leader_names[self._index[self._agent(agent)]]

    # ----------------------------------------------------------------- snapshots

    def get_state(self) -> EnvSnapshot:
        """A copy of the whole simulation (robots, camera delay line, loss timers, step count,
        random generator, live agents) that ``set_state`` restores, so a planner can branch:
        after ``set_state(s)`` the same actions give the same future as from where ``s`` was
        taken. Not PettingZoo's ``state()`` (the global-state vector a critic reads)."""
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


#: ``agent_names``: the robots' names (``R2, R3, ...``, the default) or PettingZoo's style
#: (``follower_0, follower_1, ...``, in the same order).
AGENT_NAMES = ("robots", "pettingzoo")


def _max_cycles(value: object) -> int:
    """PettingZoo's episode length, as the constructor and the property setter take it."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"max_cycles: expected an integer >= 1, got {value!r}")
    return value
