"""Every --policy trains 2 iterations through rsl-rl's OnPolicyRunner on the real env."""

from __future__ import annotations

import pytest
import torch
from conftest import make_env

from loco_warp.models import POLICIES
from loco_warp.runner import make_runner
from loco_warp.train_cfg import TrainCfg


@pytest.fixture(scope="module")
def small_env():
    return make_env("thin_obstacle", 4, episode_length=30)


@pytest.mark.parametrize("policy", list(POLICIES))
def test_policy_trains_two_iterations(small_env, policy, tmp_path):
    cfg = TrainCfg(policy=policy, num_steps_per_env=8, save_interval=1,
                   policy_kwargs={"d_model": 32, "proprio_hidden": (32,), "head_hidden": (32,)})
    runner, rsl_cfg = make_runner(small_env, cfg, log_dir=str(tmp_path))
    before = {k: v.clone() for k, v in runner.alg.get_policy().state_dict().items()}
    runner.learn(2)
    after = runner.alg.get_policy().state_dict()
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert changed, "no parameter moved after two PPO iterations"
    assert runner.current_learning_iteration == 1
    assert (tmp_path / "model_1.pt").exists()
    assert runner.alg.get_policy().is_recurrent == policy.startswith("mamba")
