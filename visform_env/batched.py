"""B copies of a scenario stepped at once.

Arrays throughout: observations ``(B, F, OBS_DIM)``, actions ``(B, F, 2)``, rewards ``(B, F)``,
``terminated``/``truncated`` ``(B,)``. The physics is ``FormationCore`` (the same code as the
PettingZoo env, which is this core at B = 1), so copy ``b`` seeded with ``s`` reproduces
``parallel_env(...).reset(seed=s)`` step for step.

With ``autoreset=True`` a copy whose episode ended is reset inside ``step`` (with its own
generator, as a single env reset without a seed would be); its last observation is returned in
``info["final_observation"]`` and the returned observation is the new episode's first. The
ground-truth arrays in ``info`` are valid until the next ``step``: copy what you keep. With
``autoreset=False`` a copy whose episode ended stays as it ended until ``reset``: later steps do
not simulate it (its state and random generator are left untouched), reward and cost it 0 and
keep reporting the ``terminated``/``truncated`` it ended with.
``info["cost"]`` ``(B, F)`` int64 is the safe-RL cost, each follower's number of leaders out of
its image (as the PettingZoo env's per-agent ``cost``); ``info["occluded"]`` ``(B, F, 2)`` the
leaders another robot's body hides, ``info["min_separation"]`` ``(B, F)`` each follower's least
body gap (m) and ``info["collisions"]`` ``(B, F)`` how many bodies its body overlaps.

This is not an SB3 ``VecEnv``: ``visform.train.vecenv.FormationVecEnv`` is that interface on this
env (one slot per follower per copy).

The safety filter is not part of the env: wrap it,
``visform.safety.shield.BatchedSafetyShield(env)``, as ``visform.safety.shield.SafetyShield`` wraps
the PettingZoo env.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding

from visform_env.config import ScenarioConfig
from visform_env.core import FormationCore, SimState, check_seed
from visform_env.global_state import global_state, state_dim
from visform_env.scenario import load_scenario
from visform_env.snapshot import BatchedSnapshot


class BatchedFormationEnv:
    def __init__(
        self,
        scenario: str | ScenarioConfig = "paper_single",
        num_envs: int = 1,
        *,
        autoreset: bool = True,
        overrides: Mapping[str, Any] | Sequence[str] = (),
        **sections: Mapping[str, Any],
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs: expected an integer >= 1, got {num_envs!r}")
        self.config = load_scenario(scenario, overrides, **sections)
        self.core = FormationCore(self.config)
        self.num_envs = num_envs
        self.autoreset = autoreset
        self.possible_agents = list(self.core.agents)
        self.n_followers = self.core.n_followers
        self.state = self.core.new_state(num_envs)
        self.rngs = [seeding.np_random()[0] for _ in range(num_envs)]
        self._obs: np.ndarray | None = None
        self._done = np.zeros(num_envs, dtype=bool)
        self._ended = (np.zeros(num_envs, dtype=bool), np.zeros(num_envs, dtype=bool))

    @property
    def shielded(self) -> bool:
        """Whether a safety filter stands between the caller and the physics: never here
        (``BatchedSafetyShield`` answers True)."""
        return False

    @property
    def unwrapped(self) -> BatchedFormationEnv:
        return self

    @property
    def sim_state(self) -> SimState:
        """The simulation state of the ``B`` copies (``state``), under the name
        ``FormationEnv`` gives its one copy."""
        return self.state

    @property
    def state_dim(self) -> int:
        """The length of each copy's global state (``global_state``)."""
        return state_dim(self.core)

    def global_state(self) -> np.ndarray:
        """Every copy's global state ``(B, state_dim)`` float32, the PettingZoo env's
        ``state()`` (``visform_env.global_state``), a fresh array."""
        return global_state(self.core, self.state)

    def get_state(self) -> BatchedSnapshot:
        """A copy of every copy's simulation, random generator and episode flags that
        ``set_state`` restores: the same actions then give the same future, bit for bit."""
        return BatchedSnapshot.capture(self)

    def set_state(self, snapshot: BatchedSnapshot) -> None:
        """Restore a ``get_state()`` snapshot of an env of the same scenario and ``num_envs``
        (copied in, so one snapshot can seed many branches)."""
        if not isinstance(snapshot, BatchedSnapshot):
            raise TypeError(
                f"set_state: expected the BatchedSnapshot that get_state() returns, got "
                f"{type(snapshot).__name__}"
            )
        snapshot.restore(self)

    def reset(
        self, seed: int | Sequence[int] | None = None, mask: np.ndarray | None = None
    ) -> tuple[np.ndarray, dict]:
        """Reset all copies; ``seed`` an int (copy b gets ``seed + b``) or one seed per copy.
        ``mask`` (bool ``(B,)``) resets only those copies, each from its own generator (as an
        automatic reset does; no ``seed`` then), the others left as they are; the returned
        observation and info are every copy's."""
        if mask is not None:
            if seed is not None:
                raise ValueError("reset: a seed or a mask, not both (a masked reset draws each "
                                 "copy's start from its own generator)")  # fmt: skip
            idx = np.flatnonzero(_check_mask(mask, self.num_envs))
            self.core.reset(self.state, self.rngs, idx)
            self._done[idx] = False
            for flags in self._ended:
                flags[idx] = False
            self._obs = self.core.observation(self.state)
            return self._obs, self._info()
        if seed is not None:
            if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
                seeds = [check_seed(seed) + b for b in range(self.num_envs)]
            elif isinstance(seed, (Sequence, np.ndarray)) and not isinstance(seed, str):
                seeds = [check_seed(s, f"seed[{b}]") for b, s in enumerate(seed)]
            else:
                check_seed(seed)  # raises, naming the value
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset: {len(seeds)} seeds for {self.num_envs} copies")
            self.rngs = [seeding.np_random(s)[0] for s in seeds]
        self.core.reset(self.state, self.rngs)
        self._done[:] = False
        for flags in self._ended:
            flags[:] = False
        self._obs = self.core.observation(self.state)
        return self._obs, self._info()

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        return self.step_array(self.validate_actions(actions))

    def step_array(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """``step`` for actions that ``validate_actions`` passed (the shield's: it checks the
        caller's, and then applies its own)."""
        frozen = np.flatnonzero(self._done) if not self.autoreset else ()
        if len(frozen):  # ended copies stay as they ended: keep their state and generators
            kept = {
                f.name: getattr(self.state, f.name)[frozen].copy()
                for f in dataclasses.fields(self.state)
            }
            kept_rng = [self.rngs[b].bit_generator.state for b in frozen]
        rewards, terminated, truncated = self.core.step(self.state, actions, self.rngs)
        if len(frozen):
            for name, value in kept.items():
                getattr(self.state, name)[frozen] = value
            for b, st in zip(frozen, kept_rng, strict=True):
                self.rngs[b].bit_generator.state = st
            rewards[frozen] = 0.0
            terminated[frozen], truncated[frozen] = self._ended[0][frozen], self._ended[1][frozen]
        obs = self.core.observation(self.state)
        done = terminated | truncated
        resetting = self.autoreset and done.any()
        info = self._info(copy=resetting)
        if len(frozen):
            info["cost"][frozen] = 0  # not simulated: no step to cost, as none to reward
        if resetting:
            info["final_observation"] = obs  # fresh from observe(); obs is rebound below
            idx = np.flatnonzero(done)
            self.core.reset(self.state, self.rngs, idx)
            obs = self.core.observation(self.state)
        else:
            new = done & ~self._done
            self._ended[0][new], self._ended[1][new] = terminated[new], truncated[new]
            self._done |= done
        self._obs = obs
        return obs, rewards, terminated, truncated, info

    def validate_actions(self, actions: np.ndarray) -> np.ndarray:
        """Check that a step may be taken now with ``actions`` ``(B, F, 2)``; return them as an
        array. A wrapper that changes the actions (the shield) checks the caller's first."""
        if self._obs is None:
            raise RuntimeError("step() called before reset()")
        actions = np.asarray(actions)
        expected = (self.num_envs, self.n_followers, 2)
        if actions.shape != expected:
            raise ValueError(f"actions: expected shape {expected}, got {actions.shape}")
        if actions.dtype.kind not in "fiu":
            raise ValueError(f"actions: expected real numbers, got dtype {actions.dtype}")
        if not np.isfinite(actions).all():
            b, f = np.argwhere(~np.all(np.isfinite(actions), axis=-1))[0]
            raise ValueError(
                f"actions: non-finite action {actions[b, f].tolist()} for copy {b}, agent "
                f"{self.possible_agents[f]}"
            )
        if not self.autoreset and self._done.all():
            raise RuntimeError("step() called after every copy's episode ended; call reset()")
        return actions

    def episode_flags(self) -> tuple[np.ndarray | None, np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """Copies of what a snapshot carries besides the simulation: the last observation
        (``None`` before a reset), each copy's ended flag and how it ended
        (``(terminated, truncated)``)."""
        return (
            None if self._obs is None else self._obs.copy(),
            self._done.copy(),
            (self._ended[0].copy(), self._ended[1].copy()),
        )

    def set_episode_flags(
        self, obs: np.ndarray | None, done: np.ndarray, ended: tuple[np.ndarray, np.ndarray]
    ) -> None:
        """Put back what ``episode_flags`` returned (copied in; the arguments stay the
        caller's)."""
        self._obs = None if obs is None else np.array(obs)
        np.copyto(self._done, done)
        for have, want in zip(self._ended, ended, strict=True):
            np.copyto(have, want)

    def _info(self, copy: bool = True) -> dict[str, Any]:
        """Ground truth per copy. Without ``copy`` the arrays are the state's own, valid until
        the next ``step``; a step that resets copies must copy them first."""
        s = self.state
        arrays = {
            "barrier": s.barrier,
            "formation_error": s.formation_error,
            "visible": s.visible,
            "occluded": s.occluded,
            "poses": s.poses,
            "t": s.t,
        }
        out = {k: v.copy() for k, v in arrays.items()} if copy else arrays
        out["cost"] = self.core.cost(s)  # fresh: leaders out of view per follower, (B, F)
        out["min_separation"], out["collisions"] = self.core.separation(s)  # fresh, (B, F)
        return out


def _check_mask(mask: object, num_envs: int) -> np.ndarray:
    """``reset``'s mask as a bool ``(B,)`` array, else a ``ValueError`` naming it."""
    arr = np.asarray(mask)
    if arr.dtype != np.bool_ or arr.shape != (num_envs,):
        raise ValueError(
            f"reset: mask must be a bool array of shape ({num_envs},), got {arr.dtype} "
            f"{arr.shape}"
        )
    return arr
