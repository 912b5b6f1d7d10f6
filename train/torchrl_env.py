"""A TorchRL-native batched env: ``VisformTorchRLEnv``, a batch-locked ``EnvBase`` over
``BatchedFormationEnv`` (and ``BatchedSafetyShield``), grouped as TorchRL's ``VmasEnv`` is.

Needs torch and TorchRL (``pip install 'visform[marl]'``). One env steps ``B`` copies of a
scenario at once (``batch_size = (B,)``), so TorchRL's collectors and losses see all copies in
one tensordict, without stepping PettingZoo envs one by one. Keys, for ``F`` followers:

- ``("agents", "observation")`` ``(B, F, 10)`` float32: each follower's observation (the
  env card's);
- ``("agents", "action")`` ``(B, F, 2)`` float32 in [-1, 1]: the normalised ``(v, omega)``;
- ``("agents", "reward")`` ``(B, F, 1)`` float32: each follower's reward;
- ``("agents", "done" | "terminated" | "truncated")`` ``(B, F, 1)`` bool, and the same keys
  at the root ``(B, 1)``: the copy's episode ended (all its followers end together);
- ``"state"`` ``(B, S)`` float32: the global state (``visform_env.global_state``), for a
  centralised critic (ground truth; the env card's "Global state" table);
- ``("agents", "info", ...)`` ``(B, F, ...)``: ``cost`` ``(1,)``, ``barrier`` and
  ``formation_error`` ``(2,)`` per leader slot (0 in an empty one), ``leader_mask`` ``(2,)``
  bool; with the shield also ``shield_active`` (bool) and ``qp_status`` (int64), ``(1,)``.

The group is named ``agents`` and holds every follower (``MarlGroupMapType.ALL_IN_ONE_GROUP``,
VMAS's default), in ``possible_agents`` order: a shared policy and a centralised critic read
it as they read VMAS's. Per-leader infos are padded to the observation's two slots, so every
follower's entry has one shape.

Copies end on their own (``autoreset=False`` inside): TorchRL resets them through
``"_reset"`` (each from its own generator, as an automatic reset would), the others go on;
``set_seed(s)`` seeds copy ``b`` with ``s + b`` at the next reset of all copies (which TorchRL
makes right after it). Actions are checked as the
batched env checks them (a non-finite one names the copy and follower).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np

from visform.safety.shield import with_shield
from visform.train.extras import require
from visform_env.batched import BatchedFormationEnv
from visform_env.config import ScenarioConfig

require("marl", "visform's TorchRL env")
with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # torchrl's import warns about backends it does not find
    import torch
    from tensordict import TensorDict, TensorDictBase
    from torchrl.data import Bounded, Categorical, Composite, Unbounded
    from torchrl.envs import EnvBase

#: The group every follower is in (VMAS's default group name).
GROUP = "agents"
DONE_KEYS = ("done", "terminated", "truncated")


class VisformTorchRLEnv(EnvBase):
    """``B = num_envs`` copies of ``scenario`` as one TorchRL env (module docstring).

    ``shield``: True (or a mapping of ``[shield]`` options) puts ``BatchedSafetyShield``
    between the actions and the physics. ``env_kwargs``: ``BatchedFormationEnv``'s
    (``overrides``, whole sections such as ``noise={...}``)."""

    batch_locked = True

    def __init__(
        self,
        scenario: str | ScenarioConfig = "paper_triangle",
        num_envs: int = 64,
        *,
        shield: bool | Mapping[str, Any] = False,
        device: str | torch.device = "cpu",
        **env_kwargs: Any,
    ):
        env = BatchedFormationEnv(scenario, num_envs, autoreset=False, **env_kwargs)
        self.env = with_shield(env, shield)
        self.shielded = self.env.shielded
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self.core = env.core
        self.possible_agents = list(env.possible_agents)
        self._mask = env.core.slot_mask  # (F, 2) real leader slots
        self._pending_seed: int | None = None  # set_seed's, for the next reset of every copy
        self._make_specs()

    # ------------------------------------------------------------------ specs

    def _make_specs(self) -> None:
        B, F, dev = self.batch_size[0], self.core.n_followers, self.device
        obs_dim = self.core.obs_low.shape[0]
        per = (B, F)

        def flag(shape):
            return Categorical(n=2, shape=torch.Size(shape), dtype=torch.bool, device=dev)

        def real(shape, dtype=torch.float32):
            return Unbounded(shape=torch.Size(shape), dtype=dtype, device=dev)

        info = {
            "cost": real(per + (1,)),
            "barrier": real(per + (2,)),
            "formation_error": real(per + (2,)),
            "leader_mask": flag(per + (2,)),
        }
        if self.shielded:
            info.update(shield_active=flag(per + (1,)), qp_status=real(per + (1,), torch.int64))
        low = torch.as_tensor(self.core.obs_low, device=dev).expand(*per, obs_dim)
        high = torch.as_tensor(self.core.obs_high, device=dev).expand(*per, obs_dim)
        self.full_observation_spec = Composite(
            {
                GROUP: Composite(
                    {
                        "observation": Bounded(low, high, per + (obs_dim,), dtype=torch.float32,
                                               device=dev),
                        "info": Composite(info, shape=per, device=dev),
                    },
                    shape=per, device=dev,
                ),
                "state": real((B, self.env.unwrapped.state_dim)),
            },
            shape=(B,), device=dev,
        )  # fmt: skip
        self.full_action_spec = Composite(
            {GROUP: Composite({"action": Bounded(-1.0, 1.0, per + (2,), dtype=torch.float32,
                                                 device=dev)}, shape=per, device=dev)},
            shape=(B,), device=dev,
        )  # fmt: skip
        self.full_reward_spec = Composite(
            {GROUP: Composite({"reward": real(per + (1,))}, shape=per, device=dev)},
            shape=(B,), device=dev,
        )  # fmt: skip
        self.full_done_spec = Composite(
            {
                **{k: flag((B, 1)) for k in DONE_KEYS},
                GROUP: Composite({k: flag(per + (1,)) for k in DONE_KEYS}, shape=per, device=dev),
            },
            shape=(B,), device=dev,
        )  # fmt: skip

    # ------------------------------------------------------------------ API

    def _set_seed(self, seed: int | None) -> None:
        # kept for the next reset of every copy, which TorchRL makes next: reseeding now and
        # resetting again would start from the generators after one reset's draws
        self._pending_seed = seed

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        if mask is None or mask.all():
            obs, info = self.env.reset(seed=self._pending_seed)
            self._pending_seed = None
        else:
            obs, info = self.env.reset(mask=mask)
        false = np.zeros(self.batch_size[0], dtype=bool)
        return self._output(obs, None, false, false, info, reset=True)

    def _reset_mask(self, tensordict: TensorDictBase | None) -> np.ndarray | None:
        """The copies TorchRL asks to reset (root ``"_reset"`` or the group's), or None: all."""
        if tensordict is None:
            return None
        keys = tensordict.keys(include_nested=True)
        mask = None
        for key, reduce in (("_reset", False), ((GROUP, "_reset"), True)):
            if key in keys:
                m = tensordict.get(key).reshape(self.batch_size[0], -1).cpu().numpy()
                m = m.any(axis=1) if reduce else m[:, 0]
                mask = m if mask is None else mask | m
        return mask

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action")).detach().cpu().numpy()
        obs, rewards, terminated, truncated, info = self.env.step(action)
        return self._output(obs, rewards, terminated, truncated, info)

    def _output(self, obs, rewards, terminated, truncated, info, reset: bool = False):
        B, F, dev = self.batch_size[0], self.core.n_followers, self.device

        def t(x, dtype=torch.float32):
            return torch.as_tensor(np.ascontiguousarray(x), device=dev).to(dtype)

        mask = np.broadcast_to(self._mask, (B, F, 2))
        group = {
            "observation": t(obs),
            "info": {
                "cost": t(info["cost"][..., None]),
                "barrier": t(np.where(mask, info["barrier"], 0.0)),
                "formation_error": t(np.where(mask, info["formation_error"], 0.0)),
                "leader_mask": t(mask, torch.bool),
            },
        }
        if self.shielded:
            res = info.get("shield")
            active = np.zeros((B, F), bool) if res is None else res.active
            status = np.zeros((B, F), np.int64) if res is None else res.status
            group["info"]["shield_active"] = t(active[..., None], torch.bool)
            group["info"]["qp_status"] = t(status[..., None], torch.int64)
        flags = {"terminated": terminated, "truncated": truncated,
                 "done": terminated | truncated}  # fmt: skip
        for k, v in flags.items():
            group[k] = t(np.broadcast_to(v[:, None, None], (B, F, 1)), torch.bool)
        if not reset:
            group["reward"] = t(rewards[..., None])
        group["info"] = TensorDict(group["info"], batch_size=(B, F), device=dev)
        out = {
            GROUP: TensorDict(group, batch_size=(B, F), device=dev),
            "state": t(self.env.unwrapped.global_state()),
        }
        out.update({k: t(v[:, None], torch.bool) for k, v in flags.items()})
        return TensorDict(out, batch_size=self.batch_size, device=dev)
