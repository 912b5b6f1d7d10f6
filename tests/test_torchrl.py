"""TorchRL's ``PettingZooWrapper`` on the bare and the shielded env: ``check_env_specs`` and a
short rollout (TorchRL builds its info specs from the reset's infos, so this is the test that
they are numeric and the same at reset and every step)."""

from __future__ import annotations

import warnings

import pytest

import visform_env
from visform.safety.shield import SafetyShield
from visform_env.slot_infos import SlotInfos

with warnings.catch_warnings():
    # torchrl's import warns about optional backends it does not find; not ours
    warnings.simplefilter("ignore")
    torchrl_pz = pytest.importorskip("torchrl.envs.libs.pettingzoo")
    from torchrl.envs.utils import MarlGroupMapType, check_env_specs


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


@pytest.mark.filterwarnings("ignore::UserWarning:torchrl")
@pytest.mark.filterwarnings("ignore::DeprecationWarning:torchrl")
@pytest.mark.parametrize("shield", [False, True])
def test_all_followers_in_one_group_with_slot_infos(shield):
    """A shared policy's grouping: one group for R2 (one leader) and R3 (two), through
    ``SlotInfos``; without it the per-leader infos' shapes differ and TorchRL refuses."""
    env = visform_env.parallel_env("paper_triangle", max_cycles=40)
    if shield:
        env = SafetyShield(env)
    group = MarlGroupMapType.ALL_IN_ONE_GROUP
    with pytest.raises(RuntimeError, match="barrier"):
        check_env_specs(torchrl_pz.PettingZooWrapper(env, group_map=group, use_mask=False))
    tenv = torchrl_pz.PettingZooWrapper(SlotInfos(env), group_map=group, use_mask=False)
    check_env_specs(tenv, seed=0)
    td = tenv.rollout(60, break_when_any_done=False)
    info = td["next", "agents", "info"]
    assert info["barrier"].shape == (60, 2, 2) and info["cost"].shape == (60, 2)
    assert info["leader_mask"][0].tolist() == [[True, False], [True, True]]
