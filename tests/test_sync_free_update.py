"""``train.ppo.sync_free_update``: the PPO update without a host sync per mini-batch takes the same steps as
rsl-rl's (the adaptive rate in float32 on the device instead of a Python float)."""

from __future__ import annotations

import pytest
import torch
from test_shared_trunk import _obs, _ppo, _rollout

from loco_warp.train_cfg import TrainCfg, to_rsl_rl


def _filled(sync_free: bool, policy: str, desired_kl: float, lr: float, n: int = 6, t: int = 10):
    torch.manual_seed(0)
    ppo = _ppo(policy, n, t, fused_optimizer=True, sync_free_update=sync_free, desired_kl=desired_kl,
               schedule="adaptive", learning_rate=lr)
    ppo.num_learning_epochs = 2
    _rollout(ppo, n, t)
    g = torch.Generator().manual_seed(5)
    ppo.storage.advantages = torch.randn(ppo.storage.values.shape, generator=g)
    ppo.storage.returns = ppo.storage.values + torch.randn(ppo.storage.values.shape, generator=g)
    return ppo


@pytest.mark.parametrize("policy", ["mamba", "transformer"])
@pytest.mark.parametrize("desired_kl, lr0, moves", [(1e-9, 1e-3, "down"), (10.0, 2.0**-10, "up")])
def test_sync_free_update_takes_rsl_rls_steps(policy, desired_kl, lr0, moves):
    """Same losses, same rate (up or down the adaptive schedule, within its bounds) and the same parameters after
    two epochs of two mini-batches, up to float32 rounding of the rate (none going up from 2^-10: x1.5 is exact)."""
    ref, ours = _filled(False, policy, desired_kl, lr0), _filled(True, policy, desired_kl, lr0)
    assert ours.sync_free_update and not ref.sync_free_update
    torch.manual_seed(1)  # the same mini-batch shuffle (non-recurrent policies) for both
    ref_losses, ref_stats = ref.update()
    torch.manual_seed(1)
    our_losses, our_stats = ours.update()
    assert our_losses.keys() == ref_losses.keys()
    for k in ref_losses:
        assert our_losses[k] == pytest.approx(ref_losses[k], rel=1e-5, abs=1e-7), k
    lr = our_stats["Optimizer/learning_rate"]
    assert lr == pytest.approx(ref_stats["Optimizer/learning_rate"], rel=1e-6)
    assert (lr < lr0) if moves == "down" else (lr > lr0)
    assert ours.min_learning_rate <= lr <= ours.max_learning_rate
    assert our_stats["Model/mean_policy_std"] == pytest.approx(ref_stats["Model/mean_policy_std"], rel=1e-6)
    # Parameters to a fiftieth of one step at 1e-3: a parameter whose gradient is rounding noise (attention's key
    # bias) takes Adam steps of ~lr in the noise's sign, which a float32 rate can turn over.
    for (name, a), b in zip(ref.actor.named_parameters(), ours.actor.parameters(), strict=True):
        assert torch.allclose(a, b, rtol=1e-5, atol=2e-5), name
    for (name, a), b in zip(ref.critic.named_parameters(), ours.critic.parameters(), strict=True):
        assert torch.allclose(a, b, rtol=1e-5, atol=2e-5), name
    obs = _obs(6, seed=9)  # and the policies act and value alike
    with torch.inference_mode():
        ref.actor.reset(), ours.actor.reset()
        assert torch.allclose(ref.actor(obs), ours.actor(obs), rtol=1e-4, atol=1e-5)
        assert torch.allclose(ref.critic(obs), ours.critic(obs), rtol=1e-4, atol=1e-5)
    # between updates the groups hold a float rate again (checkpoints, the log, a later rsl-rl update)
    assert all(isinstance(g["lr"], float) and g["lr"] == lr for g in ours.optimizer.param_groups)
    assert ours._lr_tensor is None and ours.storage.step == 0


def test_sync_free_update_reaches_the_algorithm_and_fuses_adam():
    cfg = TrainCfg()
    assert cfg.ppo.sync_free_update is True  # the default since its GPU timing
    assert to_rsl_rl(cfg, num_envs=8)["algorithm"]["sync_free_update"] is True
    cfg.ppo.sync_free_update = False
    assert to_rsl_rl(cfg, num_envs=8)["algorithm"]["sync_free_update"] is False
    ppo = _ppo("mamba", sync_free_update=True)
    assert ppo.optimizer.defaults.get("fused") is True
