"""The update's levers (docs/benchmarking.md#the-update-levers-at-16-tokens): each the same computation to rounding,
reaching the model and the optimizer from the configs."""

from __future__ import annotations

import copy

import pytest
import torch
from conftest import make_env

from loco_warp.algorithms import _fused
from loco_warp.models import DepthTokenizer
from loco_warp.runner import make_runner
from loco_warp.train_cfg import TrainCfg, set_field


def test_the_fused_adam_makes_the_same_steps_as_rsl_rl_s():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.ELU(), torch.nn.Linear(16, 3))
    twin = copy.deepcopy(net)
    plain = torch.optim.Adam(net.parameters(), lr=1e-3)
    fused = _fused(torch.optim.Adam(twin.parameters(), lr=1e-3))
    assert fused.defaults["fused"] and fused.param_groups[0]["lr"] == 1e-3
    assert [p for g in fused.param_groups for p in g["params"]] == list(twin.parameters())
    start = [p.detach().clone() for p in net.parameters()]
    for _ in range(5):
        x = torch.randn(32, 8)
        for model, opt in ((net, plain), (twin, fused)):
            opt.zero_grad()
            model(x).pow(2).mean().backward()
            opt.step()
    for a, b in zip(net.parameters(), twin.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    assert all((a - p0).abs().max() > 1e-4 for a, p0 in zip(net.parameters(), start, strict=True))  # it moved
    with pytest.raises(ValueError, match="no fused implementation"):
        _fused(torch.optim.RMSprop(net.parameters()))


def test_a_fused_optimizer_run_keeps_the_learning_rate_bounds_and_trains():
    env = make_env("thin_walls", 4, camera__enabled=False)
    cfg = TrainCfg(policy="proprio_mlp", num_steps_per_env=4)
    set_field(cfg, "ppo.fused_optimizer", True)
    set_field(cfg, "ppo.max_learning_rate", 3e-4)
    runner, rsl = make_runner(env, cfg, log_dir=None)
    assert rsl["algorithm"]["fused_optimizer"] is True
    alg = runner.alg
    assert alg.optimizer.defaults["fused"]
    before = [p.detach().clone() for p in alg.actor.parameters()]
    alg.learning_rate = 1.0  # what rsl-rl's adaptive schedule may write; the pre-step hook clamps it
    runner.learn(1)
    assert alg.optimizer.param_groups[0]["lr"] <= 3e-4
    assert any(not torch.equal(a, b) for a, b in zip(before, alg.actor.parameters(), strict=True))


@pytest.mark.parametrize("channels_last", [True, False, None])
def test_the_depth_cnn_gives_the_same_tokens_in_either_memory_format(channels_last):
    torch.manual_seed(0)
    ref = DepthTokenizer(4, 32, 16)
    enc = copy.deepcopy(ref)
    enc.channels_last = channels_last
    ref.channels_last = False
    x = torch.rand(6, 4, 64, 64)
    torch.testing.assert_close(enc(x), ref(x), rtol=1e-5, atol=1e-5)


def test_channels_last_and_cudnn_benchmark_reach_the_model_and_torch():
    env = make_env("thin_walls", 4)
    cfg = TrainCfg(num_steps_per_env=4)
    set_field(cfg, "model.channels_last", True)
    cfg.cudnn_benchmark = True
    try:
        runner, _ = make_runner(env, cfg, log_dir=None)
        assert runner.alg.actor.depth_enc.channels_last is True and torch.backends.cudnn.benchmark
        make_runner(env, TrainCfg(num_steps_per_env=4), log_dir=None)
        assert not torch.backends.cudnn.benchmark  # the next run's setting, not the last one's
    finally:
        torch.backends.cudnn.benchmark = False
