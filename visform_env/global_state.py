"""The global state a centralised critic (MAPPO, QMIX, ...) may read: ground truth of the whole
formation in one flat float32 vector per copy, PettingZoo's ``state()``.

Layout: the env card's "Global state" table (``visform_env.parallel.FormationEnv``);
``state_names(core)`` names every entry in order (``"R1.x"``, ``"R3.slot2.h"``, ...).

The leader's ``vx, vy`` is its current velocity on its trajectory, a follower's its velocity
over the last step (``SimState.vel_world``). This is the simulation's truth, not what a
follower sees (the pixels of ``observe``): a critic may use it in training, a policy that
acts on it is not vision-based. ``visform.safety.shield.SafetyShield.state()`` appends the filter's
per-leader estimates (``visform.safety.shield.SHIELD_STATE``).
"""

from __future__ import annotations

import numpy as np

from visform_env.dynamics import wrap_angle

#: Per robot, per follower, per follower's leader slot: the entries' names.
ROBOT_FIELDS = ("x", "y", "theta", "vx", "vy")
INPUT_FIELDS = ("v", "omega")
SLOT_FIELDS = ("rel_x", "rel_y", "h", "real")


def state_names(core) -> tuple[str, ...]:
    """The name of every entry of ``global_state``, e.g. ``"R1.x"``, ``"R3.slot2.h"``."""
    names = ["progress"]
    names += [f"{r}.{k}" for r in core.names for k in ROBOT_FIELDS]
    agents = [core.names[i] for i in core.followers]
    names += [f"{a}.{k}" for a in agents for k in INPUT_FIELDS]
    names += [f"{a}.slot{s + 1}.{k}" for a in agents for s in range(2) for k in SLOT_FIELDS]
    return tuple(names)


def state_dim(core) -> int:
    return 1 + len(ROBOT_FIELDS) * core.n_robots + (2 + 2 * len(SLOT_FIELDS)) * core.n_followers


def global_state(core, s) -> np.ndarray:
    """``(B, state_dim(core))`` float32 for the ``B`` copies of ``SimState`` ``s`` (a fresh
    array), in ``state_names`` order."""
    B = s.num_envs
    mask = np.broadcast_to(core.slot_mask, (B,) + core.slot_mask.shape)
    rel = np.where(mask[..., None], s.rel_body, 0.0)  # the empty slot reads 0, not the leader
    slots = np.concatenate(
        [rel, np.where(mask, s.barrier, 0.0)[..., None], mask[..., None]], axis=-1
    )  # (B, F, 2, 4)
    robots = np.concatenate([s.poses[..., :2], wrap_angle(s.poses[..., 2:3]), s.vel_world], -1)
    parts = [
        (s.steps / core.max_steps)[:, None],
        robots.reshape(B, -1),
        s.u_last.reshape(B, -1),
        slots.reshape(B, -1),
    ]
    return np.concatenate(parts, axis=1).astype(np.float32)
