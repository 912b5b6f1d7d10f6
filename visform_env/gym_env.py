"""A Gymnasium single-agent env for scenarios with one follower (``paper_single`` and your own).

``FormationGymEnv`` is the PettingZoo env of the same scenario seen through its one follower:
the same observation and action spaces, reward, ``terminated``/``truncated`` and info entries
(``FormationEnv``'s card), so Gymnasium wrappers, SB3's single-env path and every single-agent
tool apply. Registered on import of ``visform_env`` (``visform_env.registration``)::

    import gymnasium, visform_env
    env = gymnasium.make("visform/PaperSingle-v0")
    env = gymnasium.make("visform/Formation-v0", scenario="my_scenario.toml")

The safety filter is a wrapper one layer up, as for the other envs:
``visform.safety.shield.GymSafetyShield(env)``. A scenario with more than one follower is refused
with its followers named: use the PettingZoo env (``visform_env.parallel_env``) or
``visform.train.vecenv.FormationVecEnv`` for those.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from visform_env.config import ScenarioConfig
from visform_env.parallel import FormationEnv


class FormationGymEnv(gymnasium.Env):
    """The arguments are ``FormationEnv``'s. ``parallel_env`` is the PettingZoo env it drives
    (``GymSafetyShield``'s filter reads it; the shield does not replace it)."""

    metadata = FormationEnv.metadata

    def __init__(self, scenario: str | ScenarioConfig = "paper_single", **kwargs: Any):
        # kwargs exactly as FormationEnv takes them (render_mode, max_cycles, overrides, sections)
        base = FormationEnv(scenario, **kwargs)
        if len(base.possible_agents) != 1:
            raise ValueError(
                f"scenario {base.config.name!r} has {len(base.possible_agents)} followers "
                f"({', '.join(base.possible_agents)}); the Gymnasium env takes single-follower "
                "scenarios only: use visform_env.parallel_env (PettingZoo) for this one"
            )
        self.parallel_env = base
        self.agent = base.possible_agents[0]
        self.config = base.config
        self.render_mode = base.render_mode
        self.observation_space = base.observation_space(self.agent)
        self.action_space = base.action_space(self.agent)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, infos = self.parallel_env.reset(seed=seed, options=options)
        # the simulation's generator is this env's np_random: one seed, one stream
        self._np_random = self.parallel_env.unwrapped.np_random
        return obs[self.agent], infos[self.agent]

    def step(self, action):
        a = self.agent
        obs, rewards, terms, truncs, infos = self.parallel_env.step({a: np.asarray(action)})
        return obs[a], float(rewards[a]), terms[a], truncs[a], infos[a]

    def render(self):
        return self.parallel_env.render()

    def close(self):
        self.parallel_env.close()

    def get_state(self):
        """The PettingZoo env's snapshot (``FormationEnv.get_state``). Behind
        ``GymSafetyShield`` take the wrapper's ``get_state()``, which adds the filter's leader
        tracks."""
        return self.parallel_env.get_state()

    def set_state(self, snapshot) -> None:
        self.parallel_env.set_state(snapshot)
        self._np_random = self.parallel_env.unwrapped.np_random
