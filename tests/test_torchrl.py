"""TorchRL's ``PettingZooWrapper`` on the bare and the shielded env: ``check_env_specs`` and a
short rollout (TorchRL builds its info specs from the reset's infos, so this is the test that
they are numeric and the same at reset and every step)."""

from __future__ import annotations

import warnings

import pytest

import visform_env
from safety.shield import SafetyShield

with warnings.catch_warnings():
    # torchrl's import warns about optional backends it does not find; not ours
    warnings.simplefilter("ignore")
    torchrl_pz = pytest.importorskip("torchrl.envs.libs.pettingzoo")
    from torchrl.envs.utils import check_env_specs


@pytest.mark.filterwarnings("ignore::UserWarning:torchrl")
@pytest.mark.filterwarnings("ignore::DeprecationWarning:torchrl")
@pytest.mark.parametrize("shield", [False, True])
@pytest.mark.parametrize("scenario", ["paper_single", "paper_triangle"])
def test_pettingzoo_wrapper_specs_and_rollout(scenario, shield):
    env = visform_env.parallel_env(scenario, max_cycles=40)
    if shield:
        env = SafetyShield(env)
    tenv = torchrl_pz.PettingZooWrapper(env, use_mask=False)
    check_env_specs(tenv, seed=0)
    td = tenv.rollout(100, break_when_any_done=False)  # crosses two automatic resets
    assert td.batch_size == (100,)
    info = td["next", "R2", "info"]  # one group per agent (TorchRL's default for R2, R3)
    assert info["cost"].shape == (100, 1)
    if shield:
        assert info["qp_status"].shape == (100, 1) and info["shield_rows"].shape == (100, 1, 1)
