"""``SlotInfos``: every agent's per-leader infos padded to the observation's two leader slots.

The env's per-leader info entries have one element per leader, so a follower with one leader
(``R2``) and one with two (``R3``) carry arrays of shapes ``(1,)`` and ``(2,)``. Tools that
stack all agents into one batch (TorchRL's ``PettingZooWrapper`` with all followers in one
group, for a shared policy) need one shape for all. This wrapper pads those entries to the
two slots of the observation, in slot order, and adds ``leader_mask`` (bool ``(2,)``, True for
a real leader). Empty slots read as the simulation stores them: 0 for numbers, False for flags
and -1 for ``leaders``. Wrap it outside ``SafetyShield`` so the shield's entries are padded too.
An env built with ``padded_infos=True`` gives the same infos itself (and this wrapper refuses
it).
"""

from __future__ import annotations

import numpy as np
from pettingzoo.utils import BaseParallelWrapper

#: The info entries with one element per leader (the env's and the shield's).
PER_LEADER_KEYS = (
    "barrier",
    "formation_error",
    "visible",
    "occluded",
    "leaders",
    "slack",
    "shield_rows",
    "leaders_out_of_view",
    "barrier_estimate",
    "barrier_predicted",
)
SLOTS = 2


class SlotInfos(BaseParallelWrapper):
    def __init__(self, env):
        super().__init__(env)
        base = env.unwrapped
        if getattr(base, "padded_infos", False):
            raise ValueError("SlotInfos: this env pads its infos already (padded_infos=True)")
        self._mask = {a: base.core.slot_mask[base._index[a]].copy() for a in base.possible_agents}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return obs, self._pad(infos)

    def step(self, actions):
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        return obs, rewards, terms, truncs, self._pad(infos)

    def _pad(self, infos: dict) -> dict:
        for agent, info in infos.items():
            mask = self._mask[agent]
            for key in PER_LEADER_KEYS:
                if key in info:
                    value = np.asarray(info[key])
                    fill = -1 if key == "leaders" else 0
                    out = np.full(SLOTS, fill, dtype=value.dtype)
                    out[mask] = value
                    info[key] = out
            info["leader_mask"] = mask.copy()
        return infos
