"""An SB3 ``VecEnv`` over the batched env: every follower of every copy is one slot.

All followers share one observation and action space, so one policy serves them all (parameter
sharing). ``num_envs = copies x followers``; slot ``b * F + f`` is follower ``f`` of copy ``b``.
The copies step together in numpy (``BatchedFormationEnv``), optionally behind the batched
safety filter, and reset themselves when their episode ends. Each slot's info carries what SB3
needs: ``TimeLimit.truncated`` (so a truncated episode is bootstrapped) and
``terminal_observation``; plus ``applied_action``, the action the env actually applied (the
shield's output), which ``visform.train.ppo`` feeds to the learner in place of the proposed one, and
``cost``, the follower's leaders out of view (the PettingZoo env's ``info["cost"]``).
``VelocityObsVecEnv`` appends the followers' own leader-velocity estimates to the observations
(``TrainConfig.observe = "velocity"``, ``train.observe``).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from visform.baselines.rollout import CONTRACT_STATUSES, steps_in_contract
from visform.safety.qp import QPStatus
from visform.safety.shield import with_shield
from visform.train.observe import VelocityObserver, bounds
from visform_env.batched import BatchedFormationEnv
from visform_env.config import ScenarioConfig
from visform_env.core import OBS_DIM


def late_reward_weights(late: tuple[float, float]) -> tuple[float, float]:
    """``(late_weight, late_window)`` checked: a weight >= 0, a window > 0 s."""
    weight, window = late
    if not 0 <= weight < np.inf:
        raise ValueError(f"train.late_weight: expected a finite number >= 0, got {weight!r}")
    if not 0 < window < np.inf:
        raise ValueError(f"train.late_window: expected a finite number of seconds > 0, got "
                         f"{window!r}")  # fmt: skip
    return float(weight), float(window)


def late_start(config: ScenarioConfig, window: float) -> float:
    """The time (s) from which a step counts as late: ``window`` before the episode's end."""
    return config.episode.steps * config.drive().dt - window


def late_error_reward(config: ScenarioConfig, info: dict[str, Any], start: float) -> np.ndarray:
    """``(B, F)``: each follower's formation-error term of the reward (``reward.formation *
    sum_j |e_j|``) on steps that end at or after ``start`` (``late_start``: the episode's last
    ``late_window`` seconds, the window's start included as in the metric), else 0: what
    ``late_weight`` adds to the penalty, so training weighs the windowed late error the
    evaluation reports (``late_formation_error``). The observation has no clock, so the
    policy cannot tell a late step from an early one in the same state: the weight shifts
    the objective toward the states the formation is in late (converged ones), it does not
    make the reward depend on time the policy sees."""
    late = info["t"] >= start - 1e-9  # (B,)
    err = np.abs(info["formation_error"]).sum(axis=-1)  # (B, F), 0 in empty slots
    return np.where(late[:, None], config.reward.formation * err, 0.0)


class SlotVecEnv(VecEnv):
    """What ``FormationVecEnv`` and the speed bench's
    ``visform.train.bench.vecenv.PettingZooVecEnv`` share: one slot per follower per copy, SB3's
    seeding convention, the end-of-episode entries of a slot's info, and no per-slot attribute
    access."""

    def _start_counters(self) -> None:
        self.episode_returns = np.zeros(self.num_envs)
        self.episode_lengths = np.zeros(self.num_envs, dtype=np.int64)

    def _end_episode(self, i: int, info: dict, truncated: bool, terminal_obs) -> None:
        """Slot ``i``'s episode ended: what SB3 reads from its info; the counters restart."""
        info["TimeLimit.truncated"] = truncated
        info["terminal_observation"] = terminal_obs
        info["episode"] = {"r": float(self.episode_returns[i]), "l": int(self.episode_lengths[i])}
        self.episode_returns[i] = 0.0
        self.episode_lengths[i] = 0

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        self._base_seed = seed
        return [None if seed is None else seed + i for i in range(self.num_envs)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        raise AttributeError(f"{type(self).__name__} does not support set_attr({attr_name!r})")

    def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list[Any]:
        raise AttributeError(f"{type(self).__name__} does not support env_method({method_name!r})")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """``render_mode`` (None: SB3 asks) and whatever ``_attr`` gives, the same per slot."""
        idx = self._get_indices(indices)
        value = None if attr_name == "render_mode" else self._attr(attr_name)
        return [value for _ in idx]

    def _attr(self, attr_name: str) -> Any:
        raise AttributeError(f"{type(self).__name__} does not support get_attr({attr_name!r})")


class PicklableWrapper(VecEnvWrapper):
    """A ``VecEnvWrapper`` that pickles with what it wraps (for copies and Ray; a checkpoint
    records its values instead, ``visform.train.envstate``): SB3's wrapper keeps its class's members
    (a mappingproxy, not picklable), rebuilt on load."""

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("class_attributes", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        import inspect

        self.__dict__.update(state)
        self.class_attributes = dict(inspect.getmembers(self.__class__))


class FormationVecEnv(SlotVecEnv):
    def __init__(
        self,
        config: ScenarioConfig,
        num_copies: int,
        *,
        shield: bool | dict[str, Any] = False,
        shield_penalty: float = 0.0,
        late: tuple[float, float] = (0.0, 5.0),
        seed: int | None = None,
    ):
        if shield_penalty < 0:
            raise ValueError(f"shield_penalty: expected >= 0, got {shield_penalty!r}")
        self.late_weight, self.late_window = late_reward_weights(late)
        self.env = with_shield(BatchedFormationEnv(config, num_copies, autoreset=True), shield)
        self.config = self.env.config
        self._late_start = late_start(self.config, self.late_window)
        self.copies = num_copies
        self.followers = self.env.n_followers
        self.shield_penalty = shield_penalty
        low, high = self.env.core.obs_low, self.env.core.obs_high
        obs_space = spaces.Box(low, high, dtype=np.float32)
        act_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        super().__init__(num_copies * self.followers, obs_space, act_space)
        self._base_seed = seed
        self._actions: np.ndarray | None = None
        self._start_counters()
        self.violations = 0  # follower-steps with a true barrier < 0, since construction
        # of them, the steps within the shield's contract (its promise broke: 0 is what it
        # promises; 0 without the shield, which promises nothing), and the first few of all
        self.contract_violations = 0
        # of those, on a camera without pixel noise, where the promise is a certainty (with
        # noise it holds with a probability: docs/contract.md, "With which probability")
        self.exact_contract_violations = 0
        self.violation_log: list[dict[str, Any]] = []
        self.steps = 0  # follower-steps since construction
        self.cost = 0.0  # summed info["cost"] (leaders out of view) since construction

    # -- SB3 VecEnv API -----------------------------------------------------------------

    def reset(self) -> np.ndarray:
        seed = self._base_seed
        obs, _ = self.env.reset(seed=seed)
        self._base_seed = None  # like gymnasium: a seed applies to the next reset only
        self.episode_returns[:] = 0.0
        self.episode_lengths[:] = 0
        return obs.reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(
            self.copies, self.followers, 2
        )

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        proposed = np.clip(self._actions, -1.0, 1.0)
        obs, rew, term, trunc, info = self.env.step(proposed)
        self._actions = None
        applied = proposed
        if "shield" in info:
            applied = info["shield"].action.astype(np.float64)
            if self.shield_penalty:
                rew = rew - self.shield_penalty * np.linalg.norm(applied - proposed, axis=-1)
        if self.late_weight:
            rew = rew - self.late_weight * late_error_reward(self.config, info, self._late_start)
        n, F = self.num_envs, self.followers
        h = info["barrier"]
        mask = self.env.core.slot_mask
        violated = np.any((h < 0) & mask, axis=-1)  # (copies, followers)
        if violated.any():  # rare behind the shield: say which steps, in contract or not
            self._log_violations(violated, h, info)
        self.steps += n
        rewards = rew.reshape(n).astype(np.float32)
        done_copy = term | trunc
        dones = np.repeat(done_copy, F)
        self.episode_returns += rewards
        self.episode_lengths += 1
        flat_applied = applied.reshape(n, 2).astype(np.float32)
        infos: list[dict[str, Any]] = []
        self.cost += float(info["cost"].sum())
        cost = info["cost"].reshape(n).tolist()
        final = info.get("final_observation")
        for i in range(n):
            b = i // F
            d = {"applied_action": flat_applied[i], "violation": bool(violated.flat[i]),
                 "cost": cost[i]}  # fmt: skip
            if done_copy[b]:
                self._end_episode(i, d, bool(trunc[b] and not term[b]), final[b, i % F].copy())
            infos.append(d)
        return obs.reshape(n, -1), rewards, dones, infos

    def _log_violations(self, violated: np.ndarray, h: np.ndarray, info: dict) -> None:
        """Count the step's follower-steps ``violated`` ``(B, F)`` (a leader's true barrier
        ``h`` below zero after the step), those within the shield's contract apart
        (``steps_in_contract``: its QP feasible, every leader it should track with a row, no
        assumption seen to break), and log the first ``VIOLATION_LOG`` of them."""
        res = info.get("shield")
        if res is None:
            ok = np.zeros_like(violated)
        else:
            ok = steps_in_contract(res.status, res.assumption_violated, self.config)
        self.violations += int(violated.sum())
        self.contract_violations += int((violated & ok).sum())
        if not noisy_camera(self.config):
            self.exact_contract_violations += int((violated & ok).sum())
        for b, f in np.argwhere(violated)[: VIOLATION_LOG - len(self.violation_log)]:
            entry = violation_entry(self.config, info, res, b, f, h, ok)
            self.violation_log.append(entry | {"train_step": self.steps})

    def _attr(self, attr_name: str) -> Any:
        return getattr(self.env, attr_name)


def noisy_camera(config: ScenarioConfig) -> bool:
    """Whether the shield's contract for ``config`` allows pixel noise or rounding: then its
    promise holds with a probability (the tightening covers ``shield.robust`` standard
    deviations), not for certain."""
    c = config.resolved_contract
    return c.pixel_std > 0 or c.round_pixels


#: How many violating follower-steps a training env describes (``violation_log``).
VIOLATION_LOG = 20


def violation_entry(config: ScenarioConfig, info: dict, res, b: int, f: int, h: np.ndarray,
                    ok: np.ndarray) -> dict[str, Any]:  # fmt: skip
    """What a training summary says of one follower-step (copy ``b``, follower ``f``) with a
    true barrier below zero: where and when, the true barriers, and whether the shield's
    contract covered it (``in_contract``) or which of its conditions failed (``cause``:
    ``unshielded``; the QP status ``relaxed``, ``invalid`` or ``lost``; ``assumption``, an
    innovation or a following leader's manoeuvre beyond ``[contract]``; ``tracker``, a
    tracker the tightening is not derived for)."""
    b, f = int(b), int(f)
    entry = {"scenario": config.name, "copy": b, "follower": f, "t": float(info["t"][b]),
             "h": _floats(h[b, f]), "in_contract": bool(ok[b, f]),
             "pixel_std": config.resolved_contract.pixel_std}  # fmt: skip
    if res is None:
        return entry | {"cause": "unshielded"}
    status = QPStatus(int(res.status[b, f]))
    if status not in CONTRACT_STATUSES:
        cause = status.name.lower()
    elif res.assumption_violated[b, f]:
        cause = "assumption"
    else:
        cause = None if ok[b, f] else "tracker"
    return entry | {
        "cause": cause,
        "status": status.name.lower(),
        "rows": [bool(x) for x in res.rows[b, f]],
        "lost": [bool(x) for x in res.lost[b, f]],
        "barrier_estimate": _floats(res.barrier_est[b, f]),
        "barrier_predicted": _floats(res.barrier_pred[b, f]),
        "innovation_px": _floats(res.innovation[b, f]),
        "slack": _floats(res.slack[b, f]),
    }


def _floats(x: np.ndarray) -> list[float | None]:
    """JSON numbers (None where not finite: an empty slot, no prediction)."""
    return [float(v) if np.isfinite(v) else None for v in np.ravel(x)]


class VelocityObsVecEnv(PicklableWrapper):
    """Appends each slot's velocity features to ``venv``'s observations (a
    ``FormationVecEnv``, or a ``ResidualVecEnv`` around one: slot ``b * F + f`` is follower
    ``f`` of copy ``b``); the tracks of a copy whose episode ended are forgotten before its
    next episode's first frame. Each ended slot's ``terminal_observation`` gets the features
    its own episode's tracks give (from a copy of the tracker, so the live copies' tracks see
    each frame once)."""

    def __init__(self, venv):
        low, high = bounds("velocity")
        super().__init__(venv, observation_space=spaces.Box(low, high, dtype=np.float32))
        self.copies, self.followers = venv.copies, venv.followers
        self.config = venv.config
        self.observer = VelocityObserver(self.config, (self.copies, self.followers))

    def _shape(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs).reshape(self.copies, self.followers, OBS_DIM)

    def reset(self) -> np.ndarray:
        obs = self.venv.reset()
        self.observer.reset()
        return self.observer.augment(self._shape(obs)).reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(actions)

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        obs = self._shape(obs)
        ended = dones.reshape(self.copies, self.followers).any(axis=1)
        if ended.any():  # the ended episodes' last frames, seen by their own tracks
            last = obs.copy()
            for i, info in enumerate(infos):
                if "terminal_observation" in info:
                    last[i // self.followers, i % self.followers] = info["terminal_observation"]
            final = copy.deepcopy(self.observer).augment(last).reshape(self.num_envs, -1)
            for i, info in enumerate(infos):
                if "terminal_observation" in info:
                    info["terminal_observation"] = final[i]
            self.observer.reset(ended)
        return self.observer.augment(obs).reshape(self.num_envs, -1), rewards, dones, infos
