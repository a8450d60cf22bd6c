"""Every --policy trains 2 iterations through rsl-rl's OnPolicyRunner on the real env."""

from __future__ import annotations

import pytest
import torch
from conftest import make_env

from loco_warp.models import POLICIES
from loco_warp.runner import make_runner
from loco_warp.train_cfg import ModelCfg, TrainCfg


@pytest.fixture(scope="module")
def small_env():
    return make_env("thin_walls", 4, episode_length=30)


@pytest.mark.parametrize("policy", list(POLICIES))
def test_policy_trains_two_iterations(small_env, policy, tmp_path):
    cfg = TrainCfg(policy=policy, num_steps_per_env=8, save_interval=1,
                   model=ModelCfg(d_model=32, proprio_hidden=(32,), head_hidden=(32,)))
    runner, rsl_cfg = make_runner(small_env, cfg, log_dir=str(tmp_path))
    before = {k: v.clone() for k, v in runner.alg.get_policy().state_dict().items()}
    runner.learn(2)
    after = runner.alg.get_policy().state_dict()
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert changed, "no parameter moved after two PPO iterations"
    assert runner.current_learning_iteration == 1
    assert (tmp_path / "model_1.pt").exists()
    assert runner.alg.get_policy().is_recurrent == policy.startswith("mamba")


def test_action_spread_reads_a_blind_policy_as_zero(small_env, tmp_path):
    """Model/action_spread: 0 for a constant mean action (dead heads), > 0 for a state-dependent one."""
    from types import SimpleNamespace

    from loco_warp.rollout_stats import action_spread

    t, n, a = 8, 4, 12
    varying = torch.randn(t, n, a)
    assert action_spread(SimpleNamespace(distribution_params=(varying, torch.ones(t, n, a)))) > 0.1
    const = torch.randn(1, 1, a).expand(t, n, a)
    assert action_spread(SimpleNamespace(distribution_params=(const, torch.ones(t, n, a)))) == 0.0
    assert action_spread(SimpleNamespace(distribution_params=None)) is None
    # A real run logs it every iteration, and warns once when the policy goes blind.
    cfg = TrainCfg(policy="proprio_mlp", num_steps_per_env=8, save_interval=1,
                   model=ModelCfg(proprio_hidden=(32,), head_hidden=(32,)))
    runner, _ = make_runner(small_env, cfg, log_dir=str(tmp_path))
    seen = []
    runner.iteration_callbacks.append(lambda r, it, ld, sd: seen.append(sd.get("Model/action_spread")))
    runner.learn(1)
    assert seen and seen[0] > 0
    with torch.no_grad():  # make the policy head's output constant: last layer weights 0
        runner.alg.actor.head[-1].weight.zero_()
    runner.learn(1)  # its rollout ran the constant policy (the update after it may revive the head)
    assert seen[-1] < 1e-6 and runner._blind_warned


def test_padding_waste_counts_the_split_trajectories():
    from loco_warp.rollout_stats import padding_waste

    dones = torch.zeros(24, 4, 1)
    assert padding_waste(dones) == 0.0
    dones[5, 0] = 1  # env 0 splits in 2: 5 trajectories x 24 slots hold 96 steps -> 1 - 4/5 padding
    dones[23, 1] = 1  # a done at the last step starts no trajectory inside this rollout
    assert abs(padding_waste(dones) - 0.2) < 1e-9


def test_mixed_precision_trains_through_the_runner(small_env, tmp_path):
    """train.mixed_precision=True reaches the model (bf16 autocast of the trunk) and PPO still trains."""
    cfg = TrainCfg(policy="mamba", num_steps_per_env=8, save_interval=1, mixed_precision=True,
                   model=ModelCfg(d_model=32, proprio_hidden=(32,), head_hidden=(32,)))
    runner, rsl_cfg = make_runner(small_env, cfg, log_dir=str(tmp_path))
    assert rsl_cfg["actor"]["mixed_precision"] is True and runner.alg.actor.mixed_precision
    before = {k: v.clone() for k, v in runner.alg.get_policy().state_dict().items()}
    runner.learn(2)
    after = runner.alg.get_policy().state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    assert all(torch.isfinite(v).all() for v in after.values() if v.is_floating_point())


def test_proprio_normalization_learns_from_the_rollouts_and_is_saved(small_env, tmp_path):
    """``train.model.proprio_normalization``: PPO's update feeds every rollout to the running statistics (count =
    iterations x steps x envs) and the checkpoint carries them."""
    cfg = TrainCfg(policy="mamba", num_steps_per_env=8, save_interval=1,
                   model=ModelCfg(d_model=32, proprio_hidden=(32,), head_hidden=(32,), proprio_normalization=True))
    runner, _ = make_runner(small_env, cfg, log_dir=str(tmp_path))
    runner.learn(2)
    norm = runner.alg.actor.proprio_norm
    assert int(norm.count) == 2 * 8 * small_env.num_envs
    assert norm.std.min() > 0 and not torch.equal(norm.mean, torch.zeros_like(norm.mean))
    saved = torch.load(tmp_path / "model_1.pt", weights_only=False)["actor_state_dict"]
    assert torch.equal(saved["proprio_norm._mean"].squeeze(0), norm.mean)


def test_cuda_graph_act_trains_through_the_runner(small_env, tmp_path):
    """train.ppo.cuda_graph_act=True reaches the algorithm, rsl-rl's runner rolls out through the act step's graph
    (eagerly through its buffers on the CPU, under the rollout's inference mode) and PPO still trains; the buffers
    are built once, not per iteration."""
    cfg = TrainCfg(policy="mamba", num_steps_per_env=8, save_interval=1,
                   model=ModelCfg(d_model=32, proprio_hidden=(32,), head_hidden=(32,)))
    cfg.ppo.cuda_graph_act = True
    runner, rsl_cfg = make_runner(small_env, cfg, log_dir=str(tmp_path))
    assert rsl_cfg["algorithm"]["cuda_graph_act"] is True and runner.alg.act_graph is not None
    before = {k: v.clone() for k, v in runner.alg.get_policy().state_dict().items()}
    runner.learn(2)
    after = runner.alg.get_policy().state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    assert runner.alg.act_graph.captures == 1
    assert all(torch.isfinite(s).all() for s in runner.alg.actor.hidden_state)
