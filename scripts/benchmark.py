"""Throughput of the simulation stack, in env-steps/s (one env-step = one 50 Hz control step of one env).

    python scripts/benchmark.py --task thin_obstacle --num_envs 4096 [--policy mamba] [--steps 50]

Measures (1) physics alone, (2) physics + depth rendering, (3) the full env step with a policy forward pass,
(4) a full PPO iteration (rollout of num_steps_per_env steps + update). Prints a table and a JSON line.
This is a benchmark, not a test: run it on the machine you want figures for.
"""

from __future__ import annotations

import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch
import warp as wp

from loco_warp.cli import make_parser, positive_int, run_main
from loco_warp.runner import build_configs, make_env, make_runner

_KEYS = {"physics": "physics", "physics+depth": "physics_depth", "env step + policy": "env_step_policy",
         "PPO iteration": "ppo_iteration"}


def _sync(device: str) -> None:
    wp.synchronize_device(device)
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _rate(fn, steps: int, n: int, device: str) -> tuple[float, float]:
    fn()  # warm-up (JIT, graph capture, allocator)
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    _sync(device)
    dt = (time.perf_counter() - t0) / steps
    return n / dt, dt * 1e3


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("--policy", default="mamba")
    p.add_argument("--steps", type=positive_int, default=50, help="timed control steps per measurement")
    p.add_argument("--iterations", type=positive_int, default=2, help="timed PPO iterations")
    p.add_argument("--skip_ppo", action="store_true", help="skip the PPO-iteration measurement")
    p.add_argument("--profile", action="store_true", help="print the top kernels of one env step + policy")
    args = p.parse_args()
    if args.num_envs is None:
        args.num_envs = 1024
    _, env_cfg, train_cfg = build_configs(args)
    t0 = time.perf_counter()
    env = make_env(env_cfg)
    build_s = time.perf_counter() - t0
    dev, n, sim = env.device, env.num_envs, env.sim
    name = torch.cuda.get_device_name(torch.device(dev)) if dev.startswith("cuda") else "cpu"
    rows = {}
    rows["physics"] = _rate(sim.step, args.steps, n, dev)
    rows["physics+depth"] = _rate(lambda: (sim.step(), sim.render_depth()), args.steps, n, dev)
    runner, _ = make_runner(env, train_cfg, log_dir=None)
    policy = runner.get_inference_policy(dev)
    state = {"obs": env.get_observations()}

    def env_step():
        with torch.inference_mode():
            actions = policy(state["obs"])
            state["obs"], _, dones, _ = env.step(actions)
            policy.reset(dones)

    rows["env step + policy"] = _rate(env_step, args.steps, n, dev)
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
            for _ in range(3):
                env_step()
            _sync(dev)
        print(prof.key_averages().table(sort_by="self_cuda_time_total", row_limit=20, max_name_column_width=60))
    if not args.skip_ppo:
        runner.alg.train_mode()
        runner.learn(1)  # warm-up
        _sync(dev)
        t0 = time.perf_counter()
        runner.learn(args.iterations)
        _sync(dev)
        it_s = (time.perf_counter() - t0) / args.iterations
        rows["PPO iteration"] = (n * train_cfg.num_steps_per_env / it_s, it_s * 1e3)

    print(f"\n{env_cfg.task} | {n} envs | {name} | policy {train_cfg.policy} | build {build_s:.1f} s")
    print(f"{'measurement':<20} {'env-steps/s':>14} {'ms / call':>12}")
    for k, (rate, ms) in rows.items():
        print(f"{k:<20} {rate:>14,.0f} {ms:>12.2f}")
    print(json.dumps({
        "task": env_cfg.task, "num_envs": n, "device": name, "policy": train_cfg.policy,
        **{_KEYS[k]: round(v[0], 1) for k, v in rows.items()},
        "ms_per_call": {k: round(v[1], 3) for k, v in rows.items()},
    }))


if __name__ == "__main__":
    run_main(main)
