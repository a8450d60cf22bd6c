"""Distributed training on the CPU: two gloo ranks under torchrun (loco_warp/distributed.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from conftest import ROOT, assert_one_line_error, run_script

from loco_warp.distributed import Ranks, backend_for, rank_device, ranks_from_env
from loco_warp.errors import UserError


def torchrun(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)


def test_two_gloo_ranks_hold_one_policy_and_rank_0_logs_both_ranks_episodes(tmp_path):
    r = torchrun(os.path.join(ROOT, "tests", "helpers", "dist_worker.py"), str(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    rec = [json.loads((tmp_path / f"rank{k}.json").read_text()) for k in (0, 1)]
    # the same parameters on both ranks after every update, and the updates changed them
    assert len(rec[0]["params"]) == 2 and rec[0]["params"] == rec[1]["params"]
    assert rec[0]["params"][0] != rec[0]["params"][1]
    # only rank 0 wrote a run folder (the worker gives the others none: nothing else appears)
    assert sorted(os.listdir(tmp_path)) == ["rank0.json", "rank1.json", "run"]
    assert any(n.startswith("events.out.tfevents") for n in os.listdir(tmp_path / "run"))
    for it in range(2):
        local0, local1 = rec[0]["local"][it], rec[1]["local"][it]
        merged = rec[0]["merged"][it]
        assert local0 and local1 and rec[1]["merged"][it] == {}
        for key in ("return", "distance", "rew_energy"):
            (s0, n0), (s1, n1) = local0[key], local1[key]
            assert merged[key] == pytest.approx((s0 + s1) / (n0 + n1), rel=1e-5, abs=1e-7)
        # the two ranks' envs differ (seed + rank), so the merged mean is not rank 0's alone
        assert any(abs(local0[k][0] / local0[k][1] - merged[k]) > 1e-6 for k in ("return", "rew_energy"))
        # rank 0's episode-length buffer took rank 1's completed episodes (12-step episodes end in every rollout)
        gained = rec[0]["lengths"][it]["after"] - rec[0]["lengths"][it]["before"]
        assert gained == rec[1]["lengths"][it]["before"] > 0


def test_train_py_distributed_on_cpu_writes_one_run_and_resumes_on_one_process(tmp_path):
    run = tmp_path / "run"
    r = torchrun(os.path.join(ROOT, "scripts", "train.py"), "--distributed", "--device", "cpu", "--num_envs", "4",
                 "--max_iterations", "1", "--log_dir", str(run), "--log_root", str(tmp_path / "logs"),
                 "--set", "env.episode_length=12")
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.count("task thin_obstacle |") == 1  # only rank 0 prints (the default task)
    assert "each of 2 ranks (gloo)" in r.stdout
    assert sorted(os.listdir(tmp_path)) == ["run"]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["distributed"]["world_size"] == 2 and cfg["distributed"]["num_envs_per_rank"] == 4
    assert cfg["rsl_rl"]["multi_gpu"]["world_size"] == 2
    assert (run / "model_0.pt").is_file()
    # a single-process continuation of the distributed run
    r = run_script("train.py", "--device", "cpu", "--num_envs", "4", "--max_iterations", "1", "--checkpoint",
                   str(run), "--log_dir", str(tmp_path / "cont"), "--set", "env.episode_length=12")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "was trained by 2 process(es), this run has 1" in r.stdout
    assert (tmp_path / "cont" / "model_1.pt").is_file()


def test_distributed_flag_and_torchrun_environment_must_agree():
    r = run_script("train.py", "--distributed", "--device", "cpu", "--max_iterations", "1")
    assert_one_line_error(r, "--distributed needs torchrun's environment", "torchrun --nproc_per_node")
    with pytest.raises(UserError, match="add --distributed"):
        ranks_from_env(False, {"WORLD_SIZE": "2", "RANK": "0", "LOCAL_RANK": "0"})
    with pytest.raises(UserError, match="inconsistent"):
        ranks_from_env(True, {"WORLD_SIZE": "2", "RANK": "2", "LOCAL_RANK": "0"})
    assert ranks_from_env(False, {}) is None
    assert ranks_from_env(True, {"WORLD_SIZE": "2", "RANK": "1", "LOCAL_RANK": "1"}) == Ranks(2, 1, 1)


def test_more_ranks_than_gpus_and_a_foreign_device_are_refused(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(UserError, match="--nproc_per_node must be at most 1"):
        rank_device(Ranks(2, 1, 1), None)
    with pytest.raises(UserError, match="drop --device cuda:0"):
        rank_device(Ranks(2, 1, 1), "cuda:0")
    assert rank_device(Ranks(2, 0, 0), "cuda") == "cuda:0"
    assert rank_device(Ranks(2, 1, 1), "cpu") == "cpu"
    assert (backend_for("cuda:1"), backend_for("cpu")) == ("nccl", "gloo")


def test_benchmark_times_the_iteration_per_process_count_on_cpu():
    r = run_script("benchmark.py", "--device", "cpu", "--num_envs", "4", "--iterations", "1", "--ranks", "2",
                   timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads([ln for ln in r.stdout.splitlines() if ln.startswith('{"scaling"')][-1])["scaling"]
    assert [x["world_size"] for x in result] == [1, 2]  # 1 process is always the baseline
    one, two = result
    # both figures are printed rounded to 0.1 env-steps/s, so the product may be off by up to 0.1
    assert two["env_steps_per_s"] == pytest.approx(2 * two["env_steps_per_s_per_rank"], abs=0.1 + 1e-6)
    assert two["efficiency"] == pytest.approx(two["env_steps_per_s"] / one["env_steps_per_s"] / 2, rel=1e-2)
    assert r.returncode == 0 and "efficiency" in r.stdout


def test_benchmark_ranks_must_be_counts():
    r = run_script("benchmark.py", "--device", "cpu", "--ranks", "1,x")
    assert_one_line_error(r, "--ranks expects comma-separated process counts")


def test_a_failed_torchrun_is_reported_by_its_ranks_words_not_its_report_box():
    from loco_warp.commands.benchmark import _root_cause

    stderr = ("terminate called without an active exception\n"
              "E1224 09:04:25.115000 5591 api.py:1002] failed (exitcode: -6) local_rank: 1\n"
              "Traceback (most recent call last):\n  File \"run.py\", line 1032, in <module>\n"
              "torch.distributed.elastic.multiprocessing.errors.ChildFailedError: \n"
              "======================================================\nscripts/benchmark.py FAILED\n")
    assert _root_cause(stderr) == "terminate called without an active exception"
    assert _root_cause("ValueError: bad\n") == "ValueError: bad"
    assert _root_cause("") == "(no output)"
