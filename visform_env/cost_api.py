"""The Safety-Gymnasium step: ``(obs, reward, cost, terminated, truncated, info)``.

Safety-Gymnasium's envs, and OmniSafe's CMDP wrappers around them, return the safe-RL cost
as the third element of ``step`` instead of inside ``info``. visform's envs keep it in the
infos (``info["cost"]``, each follower's number of leaders out of its image: the env card);
these wrappers move a copy of it into the step's return, as a float, so safe-RL code written
for Safety-Gymnasium runs unchanged:

    env = SafetyGymnasiumStep(gymnasium.make("visform/PaperSingle-v0"))
    obs, info = env.reset(seed=0)
    obs, reward, cost, terminated, truncated, info = env.step(env.action_space.sample())

``SafetyGymnasiumStep`` wraps the single-follower Gymnasium env (bare or behind
``visform.safety.shield.GymSafetyShield``: put it outermost, since its step returns six values);
``SafetyParallelStep`` the PettingZoo parallel env, whose step returns ``costs`` a dict per
agent, as Safety-Gymnasium's multi-agent envs do. ``reset`` is unchanged and ``info`` keeps
``"cost"``; the cost counts what the reward's visibility term weighs, so it is 0 at every
step where each follower sees all its leaders.
"""

from __future__ import annotations

from typing import Any

import gymnasium
from pettingzoo.utils import BaseParallelWrapper

from visform_env.gym_env import FormationGymEnv
from visform_env.parallel import FormationEnv


class SafetyGymnasiumStep(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """A Gymnasium env of visform's whose ``step`` returns the cost as its third value."""

    def __init__(self, env: gymnasium.Env):
        _check_visform(env.unwrapped, "SafetyGymnasiumStep")
        gymnasium.utils.RecordConstructorArgs.__init__(self)
        gymnasium.Wrapper.__init__(self, env)

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, float(info["cost"]), terminated, truncated, info


class SafetyParallelStep(BaseParallelWrapper):
    """A PettingZoo parallel env of visform's whose ``step`` returns
    ``(obs, rewards, costs, terminations, truncations, infos)``, ``costs`` per agent."""

    def __init__(self, env):
        _check_visform(env.unwrapped, "SafetyParallelStep")
        super().__init__(env)

    def step(self, actions):
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        costs = {a: float(info["cost"]) for a, info in infos.items()}
        return obs, rewards, costs, terms, truncs, infos


def _check_visform(base: object, who: str) -> None:
    if not isinstance(base, (FormationGymEnv, FormationEnv)):
        raise TypeError(f"{who} wraps visform's envs (their infos carry 'cost'), got "
                        f"{type(base).__name__}")  # fmt: skip
