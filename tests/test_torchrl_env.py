"""The TorchRL-native batched env: specs (``check_env_specs`` at B = 64 with the shield), the
VMAS-like grouping, copies that end and are reset on their own, and the same episode as the
batched env it wraps."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from visform.safety.shield import BatchedSafetyShield
from visform_env.batched import BatchedFormationEnv

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # torchrl's import warns about backends it does not find
    torch = pytest.importorskip("torch")
    pytest.importorskip("torchrl")
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torch import nn
    from torchrl.collectors import Collector
    from torchrl.envs.utils import check_env_specs
    from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    from visform.train.torchrl_env import GROUP, VisformTorchRLEnv

pytestmark = [
    pytest.mark.filterwarnings("ignore::UserWarning:torchrl"),
    pytest.mark.filterwarnings("ignore::DeprecationWarning:torchrl"),
]


@pytest.mark.parametrize(("num_envs", "shield"), [(64, True), (4, False)])
def test_check_env_specs_and_a_rollout_across_episode_ends(num_envs, shield):
    env = VisformTorchRLEnv("paper_triangle", num_envs, shield=shield, episode={"max_cycles": 20})
    assert env.batch_locked and env.batch_size == (num_envs,)
    check_env_specs(env, seed=0)
    td = env.rollout(50, break_when_any_done=False)  # two ends, reset by TorchRL in between
    assert td.batch_size == (num_envs, 50)
    assert td[GROUP].batch_size == (num_envs, 50, 2)
    done = td["next", "done"][..., 0]
    assert done[:, [19, 39]].all() and done.sum() == 2 * num_envs
    assert td["next", GROUP, "done"].all(dim=-2).eq(td["next", "done"]).all()
    assert td["state"].shape == (num_envs, 50, env.env.unwrapped.state_dim)
    progress = td["next", "state"][..., 0]  # steps / max_steps: back to 1/20 after each reset
    assert torch.allclose(progress[:, 20], torch.full((num_envs,), 1 / 20))
    info = td["next", GROUP, "info"]
    assert info["leader_mask"][0, 0].tolist() == [[True, False], [True, True]]
    assert (info["barrier"][..., 0, 1] == 0).all()  # R2's empty slot
    if shield:
        assert info["shield_active"].any() and info["qp_status"].dtype == torch.int64


def test_the_same_episode_as_the_batched_shielded_env():
    env = VisformTorchRLEnv("paper_triangle", 3, shield=True, noise={"pixel_std": 1.0})
    ref = BatchedSafetyShield(
        BatchedFormationEnv("paper_triangle", 3, autoreset=False, noise={"pixel_std": 1.0})
    )
    env.set_seed(7)
    td = env.reset()
    obs, _ = ref.reset(seed=7)
    np.testing.assert_array_equal(td[GROUP, "observation"].numpy(), obs)
    rng = np.random.default_rng(0)
    for _ in range(15):
        act = rng.uniform(-1, 1, (3, 2, 2)).astype(np.float32)
        td[GROUP, "action"] = torch.from_numpy(act)
        td = env.step(td)
        obs, rew, _, _, info = ref.step(act)
        nxt = td["next"]
        np.testing.assert_array_equal(nxt[GROUP, "observation"].numpy(), obs)
        np.testing.assert_allclose(nxt[GROUP, "reward"][..., 0].numpy(), rew, rtol=1e-6)
        assert nxt[GROUP, "info", "qp_status"][..., 0].tolist() == info["shield"].status.tolist()
        np.testing.assert_array_equal(nxt["state"].numpy(), ref.unwrapped.global_state())
        td = nxt


def test_reset_mask_resets_only_those_copies():
    env = VisformTorchRLEnv("paper_triangle", 4)
    env.set_seed(0)
    td = env.reset()
    for _ in range(5):
        td[GROUP, "action"] = torch.zeros(4, 2, 2)
        td = env.step(td)["next"]
    td["_reset"] = torch.tensor([[True], [False], [True], [False]])
    out = env.reset(td)
    assert env.env.state.steps.tolist() == [0, 5, 0, 5]  # the others went on
    assert out["state"][:, 0].tolist() == pytest.approx([0.0, 5 / 600, 0.0, 5 / 600])
    again = out.exclude("_reset")
    copy_1 = torch.tensor([False, True, False, False])
    again[GROUP, "_reset"] = copy_1[:, None, None].expand(4, 2, 1)
    env.reset(again)
    assert env.env.state.steps.tolist() == [0, 0, 0, 5]  # the group's reset key counts too
    td = out
    with pytest.raises(ValueError, match="non-finite action"):
        td[GROUP, "action"] = torch.full((4, 2, 2), float("nan"))
        env.step(td)


@pytest.mark.training
def test_a_tiny_mappo_run_with_a_critic_on_the_global_state():
    """Two MAPPO iterations from TorchRL's own parts (BenchMARL has no release for torchrl
    0.15): a shared actor on each follower's observation, a centralised critic on ``"state"``,
    GAE on the group's reward and done keys, the shield on. Seconds, not a learning claim."""
    torch.manual_seed(0)
    env = VisformTorchRLEnv("paper_triangle", 16, shield=True, episode={"max_cycles": 20})
    F, S = env.core.n_followers, env.observation_spec["state"].shape[-1]
    obs_dim = env.observation_spec[GROUP, "observation"].shape[-1]
    actor_net = nn.Sequential(
        MultiAgentMLP(obs_dim, 4, n_agents=F, centralised=False, share_params=True, depth=1,
                      num_cells=32),  # fmt: skip
        NormalParamExtractor(),
    )
    policy = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[(GROUP, "observation")],
                         out_keys=[(GROUP, "loc"), (GROUP, "scale")]),  # fmt: skip
        in_keys=[(GROUP, "loc"), (GROUP, "scale")],
        out_keys=[(GROUP, "action")],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
    )
    critic = TensorDictModule(
        nn.Sequential(nn.Linear(S, 32), nn.Tanh(), nn.Linear(32, F), nn.Unflatten(-1, (F, 1))),
        in_keys=["state"],
        out_keys=[(GROUP, "state_value")],
    )
    loss = ClipPPOLoss(policy, critic, normalize_advantage=False)
    loss.set_keys(reward=(GROUP, "reward"), action=(GROUP, "action"),
                  value=(GROUP, "state_value"), done=(GROUP, "done"),
                  terminated=(GROUP, "terminated"))  # fmt: skip
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    opt = torch.optim.Adam(loss.parameters(), 3e-4)
    before = [p.detach().clone() for p in critic.parameters()]
    collector = Collector(env, policy, frames_per_batch=16 * 20, total_frames=16 * 40,
                          auto_register_policy_transforms=False)  # fmt: skip
    batches = 0
    for batch in collector:
        assert batch["next", GROUP, "reward"].shape == (16, 20, F, 1)
        assert batch["next", "done"][:, -1].all()  # every copy's episode ended in the batch
        with torch.no_grad():
            loss.value_estimator(batch, params=loss.critic_network_params,
                                 target_params=loss.target_critic_network_params)  # fmt: skip
        out = loss(batch.reshape(-1))
        total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
        assert torch.isfinite(total)
        opt.zero_grad()
        total.backward()
        opt.step()
        batches += 1
    collector.shutdown()
    assert batches == 2
    assert any(not torch.equal(a, b) for a, b in zip(before, critic.parameters(), strict=True))
