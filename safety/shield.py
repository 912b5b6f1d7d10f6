"""``SafetyShield``: the paper's safety filter around any visform parallel env.

Each agent's proposed action is projected onto the visibility-safe set (``SafetyFilter``)
before the env applies it. The spaces are the env's; every agent's info gains
``shield_active``, ``action_nominal``, ``action_safe`` (normalised actions), ``shield_delta``
(``||u* - u_hat||`` in physical units), ``qp_status``, ``slack`` (per leader),
``shield_rows`` (leaders that gave a row), ``leaders_out_of_view`` (leaders that did not),
``barrier_estimate`` (h as the follower believes it) and ``barrier_predicted`` (h predicted
after the step).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from pettingzoo.utils import BaseParallelWrapper

from safety.filter import FilterResult, SafetyFilter
from safety.qp import QPStatus
from visform_env.parallel import FormationEnv


class SafetyShield(BaseParallelWrapper):
    """Wrap a visform parallel env; ``options`` override fields of the scenario's ``[shield]``
    (``gamma``, ``margin``, ``condition``, ``iterations``, ``solver``, ``slack_weight``,
    ``observe``); the leader tracking follows the scenario's ``[estimator]``."""

    def __init__(self, env, **options: Any):
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, FormationEnv):
            raise TypeError(f"SafetyShield wraps visform envs, got {type(base).__name__}")
        cfg = base.config.shield
        names = {f.name for f in dataclasses.fields(cfg)}
        unknown = sorted(set(options) - names)
        if unknown:
            raise ValueError(
                f"SafetyShield: unknown option(s) {unknown}; options are {sorted(names)}"
            )
        self.options = dataclasses.replace(cfg, **options)
        self.filter = SafetyFilter(base.config, (1, base.core.n_followers), self.options)
        self._obs: np.ndarray | None = None
        self.last_result: FilterResult | None = None

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        self.filter.reset()
        self._obs = self._stack(obs)
        return obs, infos

    def step(self, actions):
        base = self.env.unwrapped
        if self._obs is None:
            raise RuntimeError("step() called before reset()")
        if not base.agents:
            raise RuntimeError(
                "step() called after the episode ended (all agents are done); call reset()"
            )
        proposed = base.validate_actions(actions)
        truth = visible = None
        if self.options.observe == "ground_truth":
            truth = tuple(x[0:1] for x in base.core.ground_truth(base.state_))
            visible = base.state_.visible[0:1]
        res = self.filter.filter(self._obs, proposed[None], truth, visible)
        self.last_result = res
        safe = {a: res.action[0, base._index[a]] for a in actions}
        obs, rewards, terms, truncs, infos = self.env.step(safe)
        for agent, info in infos.items():
            info.update(self._info(res, base, agent))
        self._obs = self._stack(obs)
        return obs, rewards, terms, truncs, infos

    def _stack(self, obs: dict) -> np.ndarray:
        base = self.env.unwrapped
        out = np.zeros((1, base.core.n_followers, base.core.obs_low.shape[0]), dtype=np.float32)
        for agent, o in obs.items():
            out[0, base._index[agent]] = o
        return out

    @staticmethod
    def _info(res: FilterResult, base, agent: str) -> dict[str, Any]:
        i = base._index[agent]
        mask = base.core.slot_mask[i]
        rows = res.rows[0, i]
        leaders = [n for n, m in zip(base.core.slot_leaders[i], mask, strict=True) if m]
        names = [base.core.names[j] for j in leaders]
        return {
            "shield_active": bool(res.active[0, i]),
            "action_nominal": base.core.input_to_action(res.u_nominal[0, i]).astype(np.float32),
            "action_safe": res.action[0, i].copy(),
            "shield_delta": float(res.delta[0, i]),
            "qp_status": QPStatus(int(res.status[0, i])).name.lower(),
            "slack": res.slack[0, i, mask].copy(),
            "shield_rows": [n for n, r in zip(names, rows[mask], strict=True) if r],
            "leaders_out_of_view": [n for n, r in zip(names, rows[mask], strict=True) if not r],
            "barrier_estimate": res.barrier_est[0, i, mask].copy(),
            "barrier_predicted": res.barrier_pred[0, i, mask].copy(),
        }
