"""visform's entries in the Gymnasium and PettingZoo registries (made on import of
``visform_env``).

Gymnasium (single-follower scenarios, ``visform_env.gym_env``):

- ``visform/PaperSingle-v0``: the paper's first simulation;
- ``visform/Formation-v0``: any single-follower scenario, ``scenario=`` a bundled name or a
  TOML path; keyword arguments as ``FormationGymEnv`` (``overrides=...``, ``noise={...}``).
  The shield: ``visform.safety.shield.GymSafetyShield(gymnasium.make(...))``.

PettingZoo (``pettingzoo.make("parallel" | "aec", id)``, PettingZoo >= 1.28 has a registry):

- ``visform/Formation-v0``: any scenario, ``scenario=``;
- ``visform/<Name>-v0`` for every bundled scenario, ``<Name>`` its name in CamelCase
  (``visform/PaperTriangle-v0``, ``visform/Wedge10-v0``).
"""

from __future__ import annotations

from visform_env.scenario import list_scenarios

NAMESPACE = "visform"
GYM_ENTRY = "visform_env.gym_env:FormationGymEnv"


def camel(name: str) -> str:
    """``paper_triangle`` -> ``PaperTriangle``, the registries' id style."""
    return "".join(part[:1].upper() + part[1:] for part in name.split("_"))


def env_id(name: str) -> str:
    return f"{NAMESPACE}/{camel(name)}-v0"


def register_gymnasium() -> None:
    from gymnasium.envs.registration import register, registry

    entries = {env_id("paper_single"): {"scenario": "paper_single"}, env_id("formation"): {}}
    for id_, kwargs in entries.items():
        if id_ not in registry:  # a re-import must not warn about overriding
            register(id=id_, entry_point=GYM_ENTRY, kwargs=kwargs)


def register_pettingzoo() -> bool:
    """Register the PettingZoo entries; False when the installed PettingZoo has no registry."""
    try:
        from pettingzoo import register
        from pettingzoo.env_registry.registration import aec_registry, parallel_registry
    except ImportError:  # PettingZoo < 1.28
        return False
    entry = {"parallel": "visform_env:parallel_env", "aec": "visform_env:env"}
    known = {"parallel": parallel_registry, "aec": aec_registry}
    ids = {env_id("formation"): {}}
    ids.update({env_id(name): {"scenario": name} for name in list_scenarios()})
    for kind, entry_point in entry.items():
        for id_, kwargs in ids.items():
            if id_ not in known[kind]:
                register(kind, id_, entry_point, kwargs=kwargs)
    return True
