"""visform: vision-based formation control under camera field-of-view limits.

    import visform_env
    env = visform_env.parallel_env(scenario="paper_single", render_mode="rgb_array")

Importing the package registers its envs with Gymnasium
(``gymnasium.make("visform/PaperSingle-v0")``) and PettingZoo
(``pettingzoo.make("parallel", "visform/PaperTriangle-v0")``); see ``visform_env.registration``.
"""

from __future__ import annotations

from visform_env.config import ConfigError, ScenarioConfig

# the env's module is ``parallel``, not ``env``, so that importing it never shadows the
# ``env()`` factory below, which PettingZoo's tools call
from visform_env.parallel import FormationEnv
from visform_env.registration import register_gymnasium, register_pettingzoo
from visform_env.scenario import list_scenarios, load_scenario

__all__ = [
    "ConfigError",
    "FormationEnv",
    "ScenarioConfig",
    "env",
    "list_scenarios",
    "load_scenario",
    "parallel_env",
]


def parallel_env(scenario: str | ScenarioConfig = "paper_single", **kwargs) -> FormationEnv:
    """The PettingZoo parallel env. ``kwargs``: ``render_mode``, ``max_cycles``, ``overrides``
    (dotted, ``{"leader.speed": 1.2}``) or whole sections (``leader={"speed": 1.2}``)."""
    return FormationEnv(scenario, **kwargs)


def env(scenario: str | ScenarioConfig = "paper_single", **kwargs):
    """The AEC form of ``parallel_env`` (PettingZoo's ``parallel_to_aec``)."""
    from pettingzoo.utils import parallel_to_aec

    return parallel_to_aec(parallel_env(scenario, **kwargs))


# the registries' entries (entry points are strings: nothing is imported until an env is made)
register_gymnasium()
register_pettingzoo()
