"""The paper's safety filter as a wrapper: ``SafetyShield`` around the PettingZoo env,
``GymSafetyShield`` around its single-follower Gymnasium form, ``BatchedSafetyShield`` around
``BatchedFormationEnv``.

Each agent's proposed action is projected onto the visibility-safe set (``SafetyFilter``,
whose ``filter(obs, proposed) -> FilterResult`` is the one contract both wrappers drive)
before the env applies it. Two classes, not one that accepts either env: the envs' step
contracts differ (dicts of agents, PettingZoo's wrapper protocol vs. arrays over copies), and
one class branching on the env's kind at every call would be two wrappers in one. What they
share, the option handling and the filter call, is written once below.

``SafetyShield``: the spaces are the env's. Every agent's info gains these entries,
numbers only, present with the same shapes and dtypes at ``reset()`` (where the shield has not
acted yet: the neutral values in brackets) and every ``step()``; per-leader arrays follow the
env's ``leaders`` order:

- ``shield_active`` bool: the shield changed the action or its QP was not plainly optimal
  [False];
- ``action_nominal``, ``action_safe`` float32 ``(2,)``: the proposed (clipped) and the applied
  normalised action [zeros];
- ``shield_delta`` float: ``||u* - u_hat||`` in physical units [0.0];
- ``qp_status`` int: a ``visform.safety.qp.QPStatus`` code, 0 optimal, 1 relaxed (the CBF rows were
  softened), 2 invalid (non-finite input, braking), 3 coasting (a leader's row rests on dead
  reckoning), 4 lost (a leader that should be tracked gave no row; the recovery runs) [0];
- ``slack`` float64 ``(n,)``: the softening of each leader's row [zeros];
- ``shield_rows`` bool ``(n,)``: the leader gave a CBF row [False];
- ``leaders_out_of_view`` bool ``(n,)``: the leader gave no row, not being tracked [at reset:
  not detected in the first frame];
- ``barrier_estimate`` float64 ``(n,)``: h as the follower believes it (0 without a row) [zeros];
- ``barrier_predicted`` float64 ``(n,)``: h predicted after the step (0 without a row) [zeros];
- ``leaders_coasting``, ``leaders_lost`` int: how many leaders coast / are lost [0];
- ``assumption_violated`` int: 1 when an innovation left ``[contract]`` or a leader that is
  itself a follower broke its acceleration bound on the step, so the shield's
  guarantee did not apply to the step [0].

Extra rows (both wrappers; ``SafetyFilter.filter``'s ``extra``): ``extra_rows``, given at
construction or set later as the attribute, is None or a callable ``extra_rows(env) -> (A, b,
active)`` or None, called with the unwrapped env before every step's filter, so it reads the
state the step starts from. It returns rows ``A . u >= b`` on each follower's input ``u = (v,
omega)`` where ``active``: ``A (F, K, 2)``, ``b (F, K)``, ``active (F, K)`` bool for
``SafetyShield`` (per agent in the env's ``possible_agents`` order) and ``(B, F, K, 2)``,
``(B, F, K)``, ``(B, F, K)`` for ``BatchedSafetyShield``, ``K <=
visform.safety.filter.MAX_EXTRA_ROWS``. Each follower's QP then holds them with its visibility rows,
and the applied input meets them whenever its status is OPTIMAL, COASTING or LOST.

Barriers (``visform.safety.barriers``). At construction ``extra_rows`` becomes a
``BarrierSet``: the scenario's barriers that give linear rows (``collision`` with
``[collision]`` on, ``line_of_sight`` where the camera's occlusion is) and the caller's callable
as the ``user`` barrier, composed in ``[barriers] priority`` order (collision, line_of_sight,
user by default, then the visibility rows, the compiled kernel's; a barrier listed after
``visibility`` yields to the leaders' rows when a QP is infeasible), checked before any
step: an unknown barrier or field is a ``ConfigError`` naming it. ``extra_rows`` is None when
no barrier gives rows; a callable set as the attribute later replaces the whole set.

``get_state()`` / ``set_state()`` extend the env's snapshot with the filter's leader tracks
(and its recovery state).

``SafetyShield.state()`` is the env's global state (``visform_env.global_state``) followed by
what each follower's filter believes, ``SHIELD_STATE`` per follower and leader slot, slot 1
then 2, followers in ``possible_agents`` order: ``h_estimate`` (the barrier the follower
estimates from its camera and tracker, as ``barrier_estimate``; 0 without a row) and
``tracked`` (1 when the leader gave a CBF row), both from the last step's filter (0 at
reset and in an empty slot); ``state_space`` is the env's with ``4 F`` more entries.

``GymSafetyShield``: the same around the single-follower Gymnasium env.

``BatchedSafetyShield``: the same ``reset``/``step`` as the batched env, whose ``info`` gains
``"shield"``, the step's ``FilterResult`` (arrays over ``(B, F)``); copies the env resets
inside ``step`` (``autoreset``) start their leader tracks afresh.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from typing import Any

import gymnasium
import numpy as np
from pettingzoo.utils import BaseParallelWrapper

from visform.safety.barriers import compose
from visform.safety.filter import FilterResult, SafetyFilter
from visform.safety.qp import QPStatus
from visform_env.batched import BatchedFormationEnv
from visform_env.config import ConfigError, ScenarioConfig, ShieldConfig
from visform_env.global_state import state_names
from visform_env.gym_env import FormationGymEnv
from visform_env.parallel import FormationEnv
from visform_env.scenario import load_scenario

#: ``extra_rows(env) -> (A, b, active)`` or None: the step's extra QP rows (module docstring)
ExtraRows = Callable[[Any], "tuple[np.ndarray, np.ndarray, np.ndarray] | None"]
#: ``SafetyShield.state()``'s entries per follower and leader slot, after the env's (docstring)
SHIELD_STATE = ("h_estimate", "tracked")


class SafetyShield(BaseParallelWrapper):
    """Wrap a visform parallel env; ``options`` override fields of the scenario's ``[shield]``
    (``cbf_rate``, ``margin``, ``condition``, ``iterations``, ``solver``, ``slack_weight``,
    ``observe``); the leader tracking follows the scenario's ``[estimator]``."""

    def __init__(self, env, extra_rows: ExtraRows | None = None, **options: Any):
        super().__init__(env)
        base = getattr(env, "unwrapped", env)
        if not isinstance(base, FormationEnv):
            raise TypeError(f"SafetyShield wraps visform envs, got {type(base).__name__}")
        # the scenario's barriers and the caller's rows, in [barriers] priority (docstring)
        self.extra_rows = compose(base.config, extra_rows)
        self.options = shield_options(base.config, options, "SafetyShield")
        self.filter = SafetyFilter(base.config, (1, base.core.n_followers), self.options)
        _attach(self.extra_rows, self.filter)
        self._obs: np.ndarray | None = None
        self.last_result: FilterResult | None = None
        n = base.core.n_followers
        self._estimate = np.zeros((n, 2, len(SHIELD_STATE)), dtype=np.float32)
        inner = env.state_space
        self.state_space = gymnasium.spaces.Box(
            -np.inf, np.inf, (inner.shape[0] + self._estimate.size,), np.float32
        )

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        self.on_reset(obs, infos)
        return obs, infos

    def on_reset(self, obs: dict, infos: dict) -> None:
        """After the env's reset: fresh leader tracks, the first observation the filter will
        read and the reset's neutral info entries (also ``GymSafetyShield``'s reset)."""
        self.filter.reset()
        self._obs = self._stack(obs)
        self._estimate[:] = 0.0
        self._add_reset_infos(self.env.unwrapped, infos)

    def get_state(self) -> ShieldSnapshot:
        """The env's ``get_state()`` plus the filter's leader tracks and last observation."""
        return _capture(self, self._obs, self._estimate.copy())

    def set_state(self, snapshot: ShieldSnapshot) -> None:
        self._obs = _restore(self, snapshot)
        np.copyto(self._estimate, snapshot.estimate)

    def step(self, actions):
        base = self.env.unwrapped
        res = self.propose(actions)
        if self.env is base:  # validated already: straight to the physics
            obs, rewards, terms, truncs, infos = base.step_array(res.action[0].astype(np.float64))
        else:
            safe = {a: res.action[0, base.agent_index[a]] for a in actions}
            obs, rewards, terms, truncs, infos = self.env.step(safe)
        self.on_step(res, obs, infos)
        return obs, rewards, terms, truncs, infos

    def propose(self, actions: Mapping[str, Any]) -> FilterResult:
        """The filter's answer to the caller's ``actions`` (checked first), from the state the
        step starts from; the caller then steps the env with ``res.action`` and hands what
        it returned to ``on_step``. The three hooks ``on_reset``, ``propose`` and ``on_step``
        are public for a wrapper that steps the env itself (``GymSafetyShield``)."""
        base = self.env.unwrapped
        if self._obs is None:
            raise RuntimeError("step() called before reset()")
        if not base.agents:
            raise RuntimeError(
                "step() called after the episode ended (all agents are done); call reset()"
            )
        proposed = base.validate_actions(actions)
        # called by the filter once this frame is in its tracks (rows may read them)
        extra = partial(_extra, self.extra_rows, base, (1,))
        res = _filter(self.filter, base.core, base.sim_state, self._obs, proposed[None], extra)
        self.last_result = res
        return res

    def on_step(self, res: FilterResult, obs: dict, infos: dict) -> None:
        self._add_infos(res, self.env.unwrapped, infos)
        self._obs = self._stack(obs)
        self._estimate[..., 0] = res.barrier_est[0]
        self._estimate[..., 1] = res.rows[0]

    def state(self) -> np.ndarray:
        """The env's global state, then the filter's per-leader estimates (module docstring)."""
        return np.concatenate([self.env.state(), self._estimate.ravel()])

    def state_names(self) -> tuple[str, ...]:
        """The name of every entry of ``state()``, e.g. ``"R3.slot2.h_estimate"``."""
        core = self.env.unwrapped.core
        agents = [core.names[i] for i in core.followers]
        own = [f"{a}.slot{s + 1}.{k}" for a in agents for s in range(2) for k in SHIELD_STATE]
        return state_names(core) + tuple(own)

    def _stack(self, obs: dict) -> np.ndarray:
        """The observations as the filter takes them, ``(1, F, OBS_DIM)``, a copy (the caller
        may write into what it got)."""
        base = self.env.unwrapped
        if base.core.image_obs:  # the policy sees images; the filter the camera's coordinates
            return base.obs_array[None].copy()
        if self.env is base and len(obs) == base.core.n_followers:  # every row of obs_array
            return base.obs_array[None].copy()
        out = np.zeros((1, base.core.n_followers, base.core.obs_low.shape[0]), dtype=np.float32)
        for agent, o in obs.items():
            out[0, base.agent_index[agent]] = o
        return out

    def _add_infos(self, res: FilterResult, base, infos: dict) -> None:
        """The shield's per-agent entries (see the module docstring). The result's arrays are
        fresh every step, so the entries may be views of them; the per-leader ones are each
        agent's span of one gather over all agents (``FormationEnv.slot_flat``)."""
        flat, span, index = base.slot_flat, base.slot_span, base.agent_index
        active = res.active[0].tolist()
        delta = res.delta[0].tolist()
        status = res.status[0].tolist()
        nominal, action = res.action_nominal[0], res.action[0]
        slack, rows = res.slack.take(flat), res.rows.take(flat)
        out_of_view = base.slot_real > rows  # a real leader without a row (not a padded slot)
        h_est, h_pred = res.barrier_est.take(flat), res.barrier_pred.take(flat)
        # per follower, how many of its two slots coast / are lost (bools add up to ints)
        coasting = [a + b for a, b in res.coasting[0].tolist()]
        lost = [a + b for a, b in res.lost[0].tolist()]
        violated = res.assumption_violated[0].tolist()
        for agent, info in infos.items():
            i = index[agent]
            j = span[i]
            info.update({
                "shield_active": active[i],
                "action_nominal": nominal[i],
                "action_safe": action[i],
                "shield_delta": delta[i],
                "qp_status": status[i],
                "slack": slack[j],
                "shield_rows": rows[j],
                "leaders_out_of_view": out_of_view[j],
                "barrier_estimate": h_est[j],
                "barrier_predicted": h_pred[j],
                "leaders_coasting": coasting[i],
                "leaders_lost": lost[i],
                "assumption_violated": int(violated[i]),
            })  # fmt: skip

    def _add_reset_infos(self, base, infos: dict) -> None:
        """The same keys at reset, with the neutral values of a shield that has not acted."""
        seen = base.core.measurement(base.sim_state)[1][0].take(base.slot_flat)
        out_of_view = base.slot_real > seen  # a real leader not detected (not a padded slot)
        for agent, info in infos.items():
            i = base.agent_index[agent]
            j = base.slot_span[i]
            n = j.stop - j.start
            info.update({
                "shield_active": False,
                "action_nominal": np.zeros(2, dtype=np.float32),
                "action_safe": np.zeros(2, dtype=np.float32),
                "shield_delta": 0.0,
                "qp_status": int(QPStatus.OPTIMAL),
                "slack": np.zeros(n),
                "shield_rows": np.zeros(n, dtype=bool),
                "leaders_out_of_view": out_of_view[j],
                "barrier_estimate": np.zeros(n),
                "barrier_predicted": np.zeros(n),
                "leaders_coasting": 0,
                "leaders_lost": 0,
                "assumption_violated": 0,
            })  # fmt: skip


@dataclass(frozen=True)
class ShieldSnapshot:
    """``SafetyShield.get_state()``: the env's snapshot, the filter's tracker, the last
    observation the filter will read, the filter's recovery and contract state."""

    env: Any
    tracker: Any
    obs: np.ndarray | None
    contract_state: dict[str, np.ndarray]  # SafetyFilter.contract_state()
    # the filter's per-leader estimates in ``state()``, (F, 2, 2); None for the batched shield
    estimate: np.ndarray | None = None
    # what the barriers keep between steps (``BarrierSet.get_state``; range scans), or None
    barriers: Any = None


def _capture(shield, obs: np.ndarray | None, estimate: np.ndarray | None = None) -> ShieldSnapshot:
    """Either shield's snapshot: its env's, the filter's tracks and contract state, ``obs``
    (the last observation the filter will read)."""
    return ShieldSnapshot(
        shield.env.get_state(),
        copy.deepcopy(shield.filter.tracker),
        None if obs is None else obs.copy(),
        shield.filter.contract_state(),
        estimate,
        getattr(shield.extra_rows, "get_state", lambda: None)(),
    )


def _restore(shield, snapshot: ShieldSnapshot) -> np.ndarray | None:
    """Put ``snapshot`` back into either shield's env and filter; returns the observation the
    filter reads next (a copy), for the shield to keep."""
    if not isinstance(snapshot, ShieldSnapshot):
        raise TypeError(
            f"{type(shield).__name__}.set_state: expected the snapshot its get_state() returns, "
            f"got {type(snapshot).__name__}"
        )
    shield.env.set_state(snapshot.env)
    shield.filter.tracker = copy.deepcopy(snapshot.tracker)
    shield.filter.set_contract_state(snapshot.contract_state)
    if snapshot.barriers is not None:
        shield.extra_rows.set_state(snapshot.barriers)
    return None if snapshot.obs is None else snapshot.obs.copy()


class BatchedSafetyShield:
    """Wrap a ``BatchedFormationEnv``: every step's actions ``(B, F, 2)`` pass the filter first.

    ``options`` override fields of the scenario's ``[shield]``, as for ``SafetyShield``. Other
    attributes (``config``, ``core``, ``state``, ``num_envs``, ``n_followers``, ...) are the
    wrapped env's; ``info["shield"]`` is the step's ``FilterResult``."""

    def __init__(
        self, env: BatchedFormationEnv, extra_rows: ExtraRows | None = None, **options: Any
    ):
        base = getattr(env, "unwrapped", None)
        if not isinstance(base, BatchedFormationEnv):
            raise TypeError(
                f"BatchedSafetyShield wraps visform's BatchedFormationEnv, got {type(env).__name__}"
            )
        self.env = env
        self.extra_rows = compose(base.config, extra_rows)  # module docstring
        self.options = shield_options(base.config, options, "BatchedSafetyShield")
        self.filter = SafetyFilter(base.config, (base.num_envs, base.n_followers), self.options)
        _attach(self.extra_rows, self.filter)
        self._obs: np.ndarray | None = None

    @property
    def shielded(self) -> bool:
        return True

    @property
    def unwrapped(self) -> BatchedFormationEnv:
        return self.env.unwrapped

    def __getattr__(self, name: str) -> Any:
        # only reached for names the shield does not define: the env's (never private ones,
        # which would hide typos behind the env's internals)
        if name.startswith("_"):
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        return getattr(self.env, name)

    def reset(
        self, seed: int | Any = None, mask: np.ndarray | None = None
    ) -> tuple[np.ndarray, dict]:
        """The env's ``reset`` (``mask``: only those copies), and fresh leader tracks for the
        copies it reset."""
        if mask is None:
            obs, info = self.env.reset(seed=seed)
        else:
            obs, info = self.env.reset(seed=seed, mask=mask)
        self.filter.reset(None if mask is None else np.asarray(mask))
        self._obs = self._measured(obs)
        return obs, info

    def _measured(self, obs: np.ndarray) -> np.ndarray:
        """The filter's input: the env's observations, or with image observations the camera's
        coordinates (``FormationCore.observe``), never what the policy sees."""
        base = self.env.unwrapped
        return base.core.observe(base.state) if base.core.image_obs else obs

    def get_state(self) -> ShieldSnapshot:
        """The env's ``get_state()`` plus the filter's leader tracks, contract state and the
        last observation, for every copy: ``set_state`` continues bit for bit."""
        return _capture(self, self._obs)

    def set_state(self, snapshot: ShieldSnapshot) -> None:
        self._obs = _restore(self, snapshot)

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        base = self.env.unwrapped
        proposed = base.validate_actions(actions)  # the caller's actions, before the filter's
        # called by the filter once this frame is in its tracks (rows may read them)
        extra = partial(_extra, self.extra_rows, base, ())
        res = _filter(self.filter, base.core, base.sim_state, self._obs, proposed, extra)
        if not np.isfinite(res.action.sum()):  # the filter promises finite actions: a bug
            b, f = np.argwhere(~np.isfinite(res.action))[0][:2]
            raise RuntimeError(f"shield: a non-finite action {res.action[b, f]} for copy {b}, "
                               f"follower {base.possible_agents[f]} (a bug in the filter)")
        if self.env is base and type(base).step is BatchedFormationEnv.step:
            # the caller's actions validated already, the filter's finite: to the physics
            obs, rewards, terminated, truncated, info = base.step_array(res.action)
        else:
            obs, rewards, terminated, truncated, info = self.env.step(res.action)
        info["shield"] = res
        if base.autoreset:
            done = terminated | truncated
            if done.any():  # the env reset these copies: so do their leader tracks
                self.filter.reset(done)
        self._obs = self._measured(obs)
        return obs, rewards, terminated, truncated, info


class GymSafetyShield(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """The safety filter on the single-follower Gymnasium env (``visform/PaperSingle-v0``):

        env = GymSafetyShield(gymnasium.make("visform/PaperSingle-v0"))

    An ordinary Gymnasium wrapper: every step it filters the caller's action (a
    ``SafetyShield``'s filter, ``options`` as there, reading the PettingZoo env inside
    ``env.unwrapped``) and passes the safe action on through ``env`` and every wrapper
    ``gymnasium.make`` added, which stay in place; the env it is given is not changed. The
    infos gain the shield's entries. It records its constructor arguments, so ``env.spec``
    rebuilds it and Gymnasium's ``check_env`` runs on it. ``get_state()`` / ``set_state()``
    are the shield's (the env's snapshot and the leader tracks); reach them through outer
    wrappers with ``env.get_wrapper_attr("get_state")``."""

    def __init__(self, env: gymnasium.Env, **options: Any):
        inner = env.unwrapped
        if not isinstance(inner, FormationGymEnv):
            raise TypeError(
                f"GymSafetyShield wraps visform's Gymnasium env, got {type(inner).__name__}"
            )
        if _gym_shielded(env):
            raise ValueError("GymSafetyShield: this env is behind a shield already")
        gymnasium.utils.RecordConstructorArgs.__init__(self, **options)
        gymnasium.Wrapper.__init__(self, env)
        # the filter's own view of the PettingZoo env; the steps go through ``env``
        self.shield = SafetyShield(inner.parallel_env, **options)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.shield.on_reset(self._agent_dict(obs), self._agent_dict(info))
        return obs, info

    def step(self, action):
        agent = self.env.unwrapped.agent
        res = self.shield.propose({agent: np.asarray(action)})
        safe = res.action[0, 0]  # float32 (2,), within the action space
        obs, reward, terminated, truncated, info = self.env.step(safe)
        self.shield.on_step(res, self._agent_dict(obs), self._agent_dict(info))
        return obs, reward, terminated, truncated, info

    def _agent_dict(self, value: Any) -> dict:
        return {self.env.unwrapped.agent: value}

    def get_state(self) -> ShieldSnapshot:
        """The shield's snapshot (``SafetyShield.get_state``)."""
        return self.shield.get_state()

    def set_state(self, snapshot: ShieldSnapshot) -> None:
        self.shield.set_state(snapshot)
        inner = self.env.unwrapped
        inner.np_random = inner.parallel_env.unwrapped.np_random


def _gym_shielded(env: gymnasium.Env) -> bool:
    """Whether a ``GymSafetyShield`` is in ``env``'s wrapper chain already."""
    while isinstance(env, gymnasium.Wrapper):
        if isinstance(env, GymSafetyShield):
            return True
        env = env.env
    return False


def with_shield(
    env: BatchedFormationEnv, shield: bool | Mapping[str, Any]
) -> BatchedFormationEnv | BatchedSafetyShield:
    """``env`` behind a ``BatchedSafetyShield`` when ``shield`` is True or a mapping of options
    (as ``rollout(..., shield=...)`` and the CLI's ``--shield`` take it), else ``env``."""
    if isinstance(shield, Mapping):
        return BatchedSafetyShield(env, **shield)
    if not isinstance(shield, bool):
        raise TypeError(f"shield: expected True, False or a mapping of options, got {shield!r}")
    return BatchedSafetyShield(env) if shield else env


def shield_options(config: ScenarioConfig, options: Mapping[str, Any], who: str) -> ShieldConfig:
    """The scenario's ``[shield]`` with ``options`` applied (and validated) as TOML would be."""
    names = [f.name for f in dataclasses.fields(ShieldConfig)]
    unknown = sorted(set(options) - set(names))
    if unknown:
        raise ConfigError(f"{who}: unknown option(s) {unknown}; options are {sorted(names)}")
    return load_scenario(config, shield=dict(options)).shield if options else config.shield


def _attach(extra_rows: ExtraRows | None, flt: SafetyFilter) -> None:
    """Give the composed barriers the shield's filter (``BarrierSet.attach``): rows that read its
    leader tracks or QP boxes (range-sensed collision rows, line of sight) read them there."""
    if hasattr(extra_rows, "attach"):
        extra_rows.attach(flt)


def _extra(extra_rows: ExtraRows | None, env, lead: tuple[int, ...]):
    """The step's extra rows from the wrapper's callable (``lead``: the filter's batch axes the
    callable leaves out), or None."""
    rows = None if extra_rows is None else extra_rows(env)
    if rows is None:
        return None
    if not isinstance(rows, (tuple, list)) or len(rows) != 3:
        raise ValueError(
            f"extra_rows must return (A, b, active) or None, got {type(rows).__name__}"
        )
    # the composed barriers' rows below the leaders' in the softening order (BarrierSet.yields)
    yields = getattr(extra_rows, "yields_for", lambda _: None)(env)
    rows = tuple(rows) if yields is None else (*rows, yields)
    return tuple(np.reshape(x, lead + np.shape(x)) for x in rows)


def _filter(flt: SafetyFilter, core, state, obs: np.ndarray, proposed: np.ndarray, extra=None):
    """One filter call for every copy in ``state``; with ``observe = "ground_truth"`` the filter
    also gets their true relative state (an ablation). ``extra``: the step's extra rows."""
    truth = visible = None
    if flt.options.observe == "ground_truth":
        truth = core.ground_truth(state)
        visible = state.visible
    return flt.filter(obs, proposed, truth, visible, extra)
