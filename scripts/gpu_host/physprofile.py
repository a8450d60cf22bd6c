"""Where the physics substeps' GPU time goes: the Warp kernels of ``--steps`` control steps, launched eagerly
(not from their graph, so the profiler sees each kernel), by total GPU time.

    python scripts/gpu_host/physprofile.py [--task thin_obstacle] [--num_envs 1024] [--steps 10] [--top 25]

Run from the repository root with it on PYTHONPATH (scripts/gpu_host/env.sh sets it). Builds the task's env,
takes ``--warm_steps`` steps of random actions, then profiles ``--steps`` calls of the simulation's substep loop
(``Simulation._step_physics``, the substeps and the energy integral) with torch's profiler (CUDA activity: every
kernel on the device, Warp's too), and prints the ``--top`` kernels by their GPU time with their launch count,
the total GPU time per control step, and the wall time per control step of the same loop eagerly and replayed
from its graph (``torch.cuda.synchronize`` around 3 rounds of ``--steps``; the median). One JSON line at the end.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import torch


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="thin_obstacle")
    ap.add_argument("--num_envs", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warm_steps", type=int, default=20)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--device", default="cuda")
    args = ap.parse_args(argv)
    if not args.device.startswith("cuda"):
        print("error: physprofile.py profiles CUDA kernels; pass a CUDA --device", file=sys.stderr)
        return 2

    import warp as wp
    from torch.profiler import ProfilerActivity, profile

    import robots
    from loco_warp.env import LocoEnv
    from loco_warp.registry import get_task

    cfg = get_task(args.task).make_env_cfg()
    cfg.num_envs, cfg.device = args.num_envs, args.device
    env = LocoEnv(cfg, robots.get_robot(cfg.robot))
    gen = torch.Generator(device=env.device).manual_seed(0)
    with torch.inference_mode():
        for _ in range(args.warm_steps):
            env.step(torch.rand(env.num_envs, env.num_actions, device=env.device, generator=gen) * 2 - 1)
    sim = env.sim
    wp.synchronize()

    def rounds(fn) -> float:
        times = []
        for _ in range(3):
            wp.synchronize()
            t0 = time.perf_counter()
            for _ in range(args.steps):
                fn()
            wp.synchronize()
            times.append((time.perf_counter() - t0) / args.steps * 1e3)
        return statistics.median(times)

    eager_ms = rounds(sim._step_physics)
    graph_ms = rounds(lambda: wp.capture_launch(sim.graph)) if sim.graph is not None else None
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        for _ in range(args.steps):
            sim._step_physics()
        wp.synchronize()
    rows = []
    for e in prof.key_averages():
        dev_us = getattr(e, "device_time_total", None)
        if dev_us is None:
            dev_us = getattr(e, "cuda_time_total", 0.0)
        if dev_us > 0 and e.count > 0 and not e.key.startswith(("cuda", "cu", "Memcpy", "Memset")):
            rows.append((dev_us, e.count, e.key))
    rows.sort(reverse=True)
    total_us = sum(r[0] for r in rows)
    per_step = total_us / args.steps / 1e3
    print(f"{args.task}, {args.num_envs} envs, {cfg.sim.substeps} substeps of {cfg.sim.dt * 1e3:g} ms: "
          f"{len(rows)} kernels, GPU time {per_step:.2f} ms a control step; wall {eager_ms:.2f} ms eager, "
          f"{graph_ms if graph_ms is None else round(graph_ms, 2)} ms from its graph")
    print(f"{'GPU ms/step':>11} {'share':>6} {'launches/step':>13}  kernel")
    for dev_us, count, key in rows[:args.top]:
        print(f"{dev_us / args.steps / 1e3:>11.3f} {dev_us / total_us:>6.1%} {count / args.steps:>13.1f}  {key[:110]}")
    print(json.dumps({"task": args.task, "num_envs": args.num_envs, "gpu_ms_per_step": per_step,
                      "eager_ms": eager_ms, "graph_ms": graph_ms, "kernels": len(rows),
                      "top": [{"kernel": k, "gpu_ms_per_step": d / args.steps / 1e3, "launches_per_step":
                               c / args.steps} for d, c, k in rows[:args.top]]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
