"""Training on a scenario distribution: one SB3 ``VecEnv`` over groups of different formations.

Every follower observation has the same shape whatever the formation (``OBS_DIM``: two leader
slots, a follower with one leader has the second masked), so one shared policy serves every
follower of every formation. ``MixtureVecEnv`` holds ``groups`` ``FormationVecEnv``s side by
side, one per formation size spread evenly over the distribution's ``robots`` range (3..10 with
8 groups: one of each), each ``copies`` copies of a scenario drawn from the distribution
(``visform_env.distribution``). The slots are the groups' slots in order. SB3 needs a fixed
number of slots, so a group keeps its size; everything else (shape, leader trajectory and
speed, start poses, camera noise) is drawn again each time the group's episode ends (its copies
end together: episodes have one length, and a copy that terminates early on
``episode.lost_timeout`` waits for the next common end to be redrawn, running on in the old
scenario meanwhile). Drawing is seeded: the same seed, the same scenarios in the same order.
"""

from __future__ import annotations

import numpy as np

from visform.train.lagrangian import CostShapedVecEnv
from visform.train.observe import extra_dim
from visform.train.residual import ResidualVecEnv, set_residual_scale
from visform.train.vecenv import (
    VIOLATION_LOG,
    FormationVecEnv,
    SlotVecEnv,
    VelocityObsVecEnv,
)
from visform_env.config import ScenarioConfig
from visform_env.distribution import ScenarioDistribution


def group_sizes(dist: ScenarioDistribution, groups: int) -> list[int]:
    """Formation sizes (robots) of ``groups`` groups, evenly over ``dist.robots``."""
    lo, hi = dist.robots
    return [int(round(x)) for x in np.linspace(lo, hi, groups)]


class MixtureVecEnv(SlotVecEnv):
    def __init__(
        self,
        dist: ScenarioDistribution,
        groups: int,
        copies: int,
        *,
        shield: bool = False,
        shield_penalty: float = 0.0,
        residual: bool | dict | None = None,
        observe: str = "env",
        late: tuple[float, float] = (0.0, 5.0),
        seed: int | None = None,
    ):
        if isinstance(groups, bool) or not isinstance(groups, int) or groups < 1:
            raise ValueError(f"groups: expected an integer >= 1, got {groups!r}")
        self.dist, self.copies = dist, copies
        self._opts = {"shield": shield, "shield_penalty": shield_penalty, "late": late}
        self.residual, self.observe = residual, observe
        self.rng = np.random.default_rng(seed)
        self.sizes = group_sizes(dist, groups)
        self.groups = [self._make(n) for n in self.sizes]
        self.config = self.groups[0].config
        first = self.groups[0]
        super().__init__(sum(g.num_envs for g in self.groups), first.observation_space,
                         first.action_space)  # fmt: skip
        bounds = np.cumsum([0] + [g.num_envs for g in self.groups])
        self.slices = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        self._retired = {"violations": 0, "contract_violations": 0,
                         "exact_contract_violations": 0, "steps": 0, "cost": 0.0}  # fmt: skip
        self._retired_log: list[dict] = []  # the violation logs of groups redrawn since
        self.redraws = 0
        self._base_seed = seed
        self._start_counters()

    def _make(self, robots: int):
        cfg = self.dist.sample(self.rng, robots)
        return self.group_for(cfg, seed=int(self.rng.integers(2**31)))

    def group_for(self, cfg: ScenarioConfig, seed: int | None = None):
        """A group of ``copies`` copies of scenario ``cfg`` (``visform.train.envstate`` rebuilds a
        checkpoint's groups with it)."""
        env = FormationVecEnv(cfg, self.copies, seed=seed, **self._opts)
        return _wrap(env, self.residual, self.observe)

    # training counters summed over the groups, retired ones included
    def _total(self, name: str):
        return self._retired[name] + sum(getattr(g, name) for g in self.groups)

    violations = property(lambda self: self._total("violations"))
    contract_violations = property(lambda self: self._total("contract_violations"))
    exact_contract_violations = property(lambda self: self._total("exact_contract_violations"))
    steps = property(lambda self: self._total("steps"))
    cost = property(lambda self: self._total("cost"))

    @property
    def violation_log(self) -> list[dict]:
        """The first ``VIOLATION_LOG`` violating follower-steps of every group, retired ones
        first (``train_step``: this env's follower-steps before the step)."""
        logs = self._retired_log + [e for g in self.groups for e in g.violation_log]
        return sorted(logs, key=lambda e: e["train_step"])[:VIOLATION_LOG]

    def set_residual_scale(self, scale: float) -> None:
        """The residual's scale in every group from the next step on, and in the groups
        drawn later (``visform.train.residual.scale_schedule_callback``)."""
        if self.residual is None or self.residual is False:
            raise RuntimeError("MixtureVecEnv.set_residual_scale: its groups are not residual")
        self.residual = {**({} if self.residual is True else self.residual), "scale": scale}
        for g in self.groups:
            set_residual_scale(g, scale)

    def scenarios(self) -> list[str]:
        """The groups' current scenarios' names (``<distribution>_<robots>``)."""
        return [g.config.name for g in self.groups]

    def reset(self) -> np.ndarray:
        if self._base_seed is not None:  # a seed applies to the next reset only
            self.rng = np.random.default_rng(self._base_seed)
            self.groups = [self._make(n) for n in self.sizes]
            self._base_seed = None
        return np.concatenate([g.reset() for g in self.groups])

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        for g, s in zip(self.groups, self.slices, strict=True):
            g.step_async(actions[s])

    def step_wait(self):
        obs, rews, dones, infos = [], [], [], []
        start = self.steps
        for k, g in enumerate(self.groups):
            logged = len(g.violation_log)
            o, r, d, i = g.step_wait()
            for entry in g.violation_log[logged:]:  # the group's count -> this env's
                entry["train_step"] = start
            if d.all():  # every copy's episode ended: the next is in a new scenario
                for name in self._retired:
                    self._retired[name] += getattr(g, name)
                self._retired_log = (self._retired_log + g.violation_log)[:VIOLATION_LOG]
                g = self.groups[k] = self._make(self.sizes[k])
                o = g.reset()
                self.redraws += 1
            obs.append(o), rews.append(r), dones.append(d), infos.extend(i)
        return np.concatenate(obs), np.concatenate(rews), np.concatenate(dones), infos


def _wrap(venv: FormationVecEnv, residual: bool | dict | None, observe: str):
    """``ResidualVecEnv`` with the options ``residual`` (a dict of its keyword arguments, or
    True for its defaults; None or False: not residual; its nominal controller reads the
    env's observation), then the observation option's wrapper (``train.observe``) around
    it."""
    if residual is None or residual is False:
        return VelocityObsVecEnv(venv) if extra_dim(observe) else venv
    venv = ResidualVecEnv(venv, **({} if residual is True else residual))
    return VelocityObsVecEnv(venv) if extra_dim(observe) else venv


def slot_env(cfg, scenario: ScenarioConfig | ScenarioDistribution):
    """The VecEnv chain of a ``TrainConfig`` ``cfg``: slots (``FormationVecEnv``, or
    ``MixtureVecEnv`` for a distribution; ``late_weight``'s reward there),
    ``ResidualVecEnv`` with ``policy="residual"`` (its scale, regulariser and learned-part
    shield penalty),
    ``VelocityObsVecEnv`` with ``observe="velocity"``, then ``CostShapedVecEnv`` (lambda 0
    with ``method="ppo"``: the reward unchanged)."""
    learned = cfg.shield_penalty_on == "learned"  # TrainConfig: only with policy="residual"
    penalty = cfg.shield_penalty if cfg.shield else 0.0
    opts = {"shield": cfg.shield, "shield_penalty": 0.0 if learned else penalty,
            "late": (cfg.late_weight, cfg.late_window)}  # fmt: skip
    residual = None
    if cfg.policy == "residual":
        residual = {"scale": cfg.residual_scale, "l2": cfg.residual_l2,
                    "learned_penalty": penalty if learned else 0.0}  # fmt: skip
    if isinstance(scenario, ScenarioDistribution):
        venv = MixtureVecEnv(scenario, cfg.groups, cfg.copies, residual=residual,
                             observe=cfg.observe, seed=cfg.seed, **opts)  # fmt: skip
    else:
        venv = FormationVecEnv(scenario, cfg.copies, seed=cfg.seed, **opts)
        venv = _wrap(venv, residual, cfg.observe)
    lam = {"penalty": cfg.cost_penalty, "lagrangian": cfg.lagrangian_init}.get(cfg.method, 0.0)
    return CostShapedVecEnv(venv, lam)


def eval_scenarios(cfg, scenario: ScenarioConfig | ScenarioDistribution) -> list[ScenarioConfig]:
    """What the evaluations during training run on: the scenario, or for a distribution one
    scenario per group size (``group_sizes``) drawn with ``cfg.eval_seed``."""
    if not isinstance(scenario, ScenarioDistribution):
        return [scenario]
    rng = np.random.default_rng(cfg.eval_seed)
    return [scenario.sample(rng, n) for n in group_sizes(scenario, cfg.groups)]
