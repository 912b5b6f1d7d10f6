"""Version 0 of the visform environment, under PettingZoo's versioned-module convention
(``from mpe2 import simple_spread_v4``): pin ``visform_env.visform_v0`` and your code keeps
the dynamics, observations and rewards it was written against when a later version changes
them. ``FormationEnv``'s docstring is the environment's card.

    from visform_env import visform_v0
    env = visform_v0.parallel_env(scenario="paper_triangle")

``parallel_env`` is the native form; ``env`` its AEC form (``parallel_to_aec``, which
enforces PettingZoo's call order); ``raw_env`` the AEC form without that wrapper, as
PettingZoo's own modules name it.
"""

from __future__ import annotations

from pettingzoo.utils.conversions import parallel_to_aec_wrapper

from visform_env import env, parallel_env
from visform_env.config import ScenarioConfig

__all__ = ["env", "parallel_env", "raw_env"]


def raw_env(scenario: str | ScenarioConfig = "paper_single", **kwargs) -> parallel_to_aec_wrapper:
    """The AEC env without PettingZoo's order-enforcing wrapper; ``kwargs`` as ``parallel_env``."""
    return parallel_to_aec_wrapper(parallel_env(scenario, **kwargs))
