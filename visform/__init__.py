"""visform: vision-based formation control of unicycles under camera field-of-view limits.

The face of the distribution, the one package that imports every layer
(``visform_env`` <- ``safety`` <- ``baselines`` <- ``train`` <- ``visform``)::

    import visform
    env = visform.SafetyShield(visform.parallel_env("paper_triangle"))
    batched = visform.BatchedSafetyShield(visform.BatchedFormationEnv("paper_triangle", 64))

Everything here is imported eagerly: none of it pulls in torch or stable-baselines3 (the
``train`` layer is reached only through the CLI's ``train``/``evaluate``/``benchmark``/``bench``
commands, which import it inside the command), so ``import visform`` stays under a second and a
lazy ``__getattr__`` would only hide import errors until first use.
"""

from __future__ import annotations

# first of all: a foreign ``safety``/``baselines``/``train`` must fail here, by name, not deep
# inside the first import that happens to need the missing piece (the module checks on import)
from visform import _layers  # noqa: F401

# isort: split
from baselines.nominal import NominalController
from safety.filter import FilterResult, SafetyFilter
from safety.shield import BatchedSafetyShield, GymSafetyShield, SafetyShield
from visform import cli
from visform._version import __version__
from visform.check import ScenarioCheckError, check_scenario
from visform_env import env, list_scenarios, load_scenario, parallel_env
from visform_env.batched import BatchedFormationEnv
from visform_env.config import ConfigError, ScenarioConfig
from visform_env.formation import Formation
from visform_env.gym_env import FormationGymEnv

__all__ = [
    "BatchedFormationEnv",
    "BatchedSafetyShield",
    "ConfigError",
    "FilterResult",
    "Formation",
    "FormationGymEnv",
    "GymSafetyShield",
    "NominalController",
    "SafetyFilter",
    "SafetyShield",
    "ScenarioCheckError",
    "ScenarioConfig",
    "__version__",
    "check_scenario",
    "cli",
    "env",
    "list_scenarios",
    "load_scenario",
    "parallel_env",
]
