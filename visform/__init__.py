"""visform: vision-based formation control of unicycles under camera field-of-view limits.

The face of the distribution, the one package that imports every layer (``visform_env`` <-
``visform.safety`` <- ``visform.baselines`` <- ``visform.train`` <- ``visform``; in the
repository the three in the middle are the folders ``safety/``, ``baselines/``, ``train/``:
docs/packaging.md)::

    import visform
    env = visform.SafetyShield(visform.parallel_env("paper_triangle"))
    batched = visform.BatchedSafetyShield(visform.BatchedFormationEnv("paper_triangle", 64))

Each name is imported on first use (PEP 562's module ``__getattr__``), not by ``import
visform``: ``visform.safety``, ``visform.baselines`` and ``visform.train`` are subpackages of
this package, so Python runs this file before any of them, and an eager face would make
``import visform.safety`` import the baselines, the CLI and the training layer's config too
(a Ray or RLlib worker importing ``visform.train.rllib_env`` would load typer). Every name of
``__all__`` resolving is a test (``tests/test_versioned.py``); ``import visform`` still pulls
in neither torch nor stable-baselines3.
"""

from __future__ import annotations

# first of all: in a source checkout, ``visform.safety``, ``visform.baselines`` and
# ``visform.train`` are the folders beside this one (``_layers`` maps them on import)
from visform import _layers  # noqa: F401

# isort: split
import importlib
from typing import TYPE_CHECKING

from visform._version import __version__

#: Each public name -> the module that defines it (``cli`` is a module itself).
_EXPORTS = {
    "BatchedFormationEnv": "visform_env.batched",
    "BatchedSafetyShield": "visform.safety.shield",
    "ConfigError": "visform_env.config",
    "FilterResult": "visform.safety.filter",
    "Formation": "visform_env.formation",
    "FormationGymEnv": "visform_env.gym_env",
    "GymSafetyShield": "visform.safety.shield",
    "NominalController": "visform.baselines.nominal",
    "SafetyFilter": "visform.safety.filter",
    "SafetyShield": "visform.safety.shield",
    "ScenarioCheckError": "visform.check",
    "ScenarioConfig": "visform_env.config",
    "check_scenario": "visform.check",
    "cli": "visform.cli",
    "env": "visform_env",
    "list_scenarios": "visform_env",
    "load_scenario": "visform_env",
    "parallel_env": "visform_env",
}

if TYPE_CHECKING:  # what the names are, for type checkers and IDEs
    from visform import cli
    from visform.baselines.nominal import NominalController
    from visform.check import ScenarioCheckError, check_scenario
    from visform.safety.filter import FilterResult, SafetyFilter
    from visform.safety.shield import BatchedSafetyShield, GymSafetyShield, SafetyShield
    from visform_env import env, list_scenarios, load_scenario, parallel_env
    from visform_env.batched import BatchedFormationEnv
    from visform_env.config import ConfigError, ScenarioConfig
    from visform_env.formation import Formation
    from visform_env.gym_env import FormationGymEnv


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'visform' has no attribute {name!r}")
    imported = importlib.import_module(module)
    value = imported if module == f"{__name__}.{name}" else getattr(imported, name)
    globals()[name] = value  # once: later lookups do not come here
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})


#: the same names as ``_EXPORTS`` and ``__version__`` (a test checks)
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
