"""``benchmark.py --time_parts``: every part of a training iteration timed on its own, the wrappers undone after."""

from __future__ import annotations

import time

import pytest
from conftest import make_env

from loco_warp.part_timing import PartTimer, format_parts, time_parts
from loco_warp.runner import make_runner
from loco_warp.train_cfg import TrainCfg


def test_a_part_s_time_is_its_own_without_the_parts_nested_in_it():
    timer = PartTimer("cpu")
    inner = timer.wrap(lambda: time.sleep(0.05), "inner")
    outer = timer.wrap(lambda: (time.sleep(0.02), inner()), lambda parent: f"outer in {parent}")
    outer()
    assert set(timer.seconds) == {"outer in None", "inner"}
    assert timer.seconds["inner"] == pytest.approx(0.05, abs=0.02)
    assert timer.seconds["outer in None"] == pytest.approx(0.02, abs=0.015)  # the inner 50 ms are not in it
    assert timer.calls["inner"] == 1 and timer.current is None


def test_an_iteration_s_parts_cover_env_policy_and_update_and_the_runner_trains_on(tmp_path):
    env = make_env("thin_walls", 4, camera__enabled=False, episode_length=3)  # episodes end within the rollout
    runner, _ = make_runner(env, TrainCfg(policy="proprio_mlp", num_steps_per_env=4), log_dir=str(tmp_path))
    result = time_parts(runner, iterations=1, warmup=1)
    parts = result["parts"]
    for name in ("sim.step", "_compute_observations", "act (own)", "process_env_step", "update (own)",
                 "update: optimizer step", "_reset_envs", "event:randomize_physics"):
        assert parts[name]["s_per_iteration"] > 0, name
    assert parts["sim.step"]["calls_per_iteration"] == 4 and parts["compute_returns"]["calls_per_iteration"] == 1
    assert any(k.startswith("update: ") and k.endswith(".forward") for k in parts)  # the update's forward passes
    assert any(k.startswith("act: ") and k.endswith(".forward") for k in parts)  # the rollout's, told apart
    assert 0.0 < result["reset_steps"] <= 1.0  # 3-step episodes: some of the 4 steps reset
    assert result["parts_sum_s"] == pytest.approx(sum(p["s_per_iteration"] for p in parts.values()))
    assert result["plain"]["iteration_s"] > result["plain"]["update_s"] > 0
    assert "step" not in env.__dict__ and "_reset_envs" not in env.__dict__  # the wrappers are gone
    assert "forward" not in runner.alg.actor.__dict__ and "step" not in runner.alg.optimizer.__dict__
    assert "sim.step" in format_parts(result)
    runner.learn(1)
