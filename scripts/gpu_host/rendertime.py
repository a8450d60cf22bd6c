"""The depth render's settings timed against each other on one env, and checked to render the same images, without
pytest (the GPU host has none).

    python scripts/gpu_host/rendertime.py [--task thin_obstacle] [--num_envs 1024] [--calls 50] [--device cuda]

Run from the repository root with it on PYTHONPATH (scripts/gpu_host/env.sh sets it). Builds the task's env,
walks it ``--warm_steps`` control steps with random actions (the robots spread over their layouts), then renders
the same poses under every variant of :data:`VARIANTS` (``CameraCfg.render_order``, ``CameraCfg.ray_range``,
Newton's ``block_dim``): ``--calls`` calls of ``Simulation.render_depth`` between two device synchronisations,
the variants alternating over three rounds, the median round in ms per call. Each image is checked against the
first variant's: the same depth in every pixel for a change of order or block size (a pure traversal change),
and the same depth up to the camera's ``max_range`` (what the observation keeps) for a change of the ray range.
The physics step (``Simulation.step``, the captured substeps) is timed alike for scale, after each round's
renders (the next round renders the poses it left). Prints one line per
variant, PASS/FAIL, and a JSON line; exit status 1 when a check fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time

import torch
import warp as wp

VARIANTS: dict[str, dict] = {
    "pixel_unbounded": {"render_order": "pixel", "ray_range": 1000.0},
    "pixel": {"render_order": "pixel"},
    "view": {"render_order": "view"},
    "tiled": {"render_order": "tiled"},
    "view_unbounded": {"render_order": "view", "ray_range": 1000.0},
    "view_block128": {"render_order": "view", "block_dim": 128},
    "view_block256": {"render_order": "view", "block_dim": 256},
    "tiled_block128": {"render_order": "tiled", "block_dim": 128},
}
"""Name -> ``CameraCfg`` overrides (``block_dim``: Newton's launch block, no config field); the first is the
reference image (Newton's defaults: pixel order, rays of 1000 m)."""


def _sync(device: str) -> None:
    wp.synchronize_device(device)
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="thin_obstacle")
    ap.add_argument("--num_envs", type=int, default=1024)
    ap.add_argument("--calls", type=int, default=50)
    ap.add_argument("--warm_steps", type=int, default=30)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names of VARIANTS")
    args = ap.parse_args(argv)

    import robots
    from loco_warp.env import LocoEnv
    from loco_warp.registry import get_task
    from loco_warp.sim import render_config

    names = args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        print(f"error: unknown variants {unknown}; known: {', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    cfg = get_task(args.task).make_env_cfg()
    cfg.num_envs, cfg.device = args.num_envs, args.device
    env = LocoEnv(cfg, robots.get_robot(cfg.robot))
    gen = torch.Generator(device=env.device).manual_seed(0)
    for _ in range(args.warm_steps):
        env.step(torch.rand(env.num_envs, env.num_actions, device=env.device, generator=gen) * 2 - 1)
    sim, cc = env.sim, env.cfg.camera
    nominal = sim.render_config

    def config(name: str):
        over = dict(VARIANTS[name])
        block = over.pop("block_dim", None)
        rc = render_config(dataclasses.replace(cc, **over), sim.camera_rays)
        return rc if block is None else dataclasses.replace(rc, block_dim=block)

    configs = {n: config(n) for n in names}
    images, failed = {}, False
    for n in names:  # first renders: compile each variant's kernel, keep its image
        sim.render_config = configs[n]
        images[n] = sim.render_depth().clone()
    ref = images[names[0]]
    times: dict[str, list[float]] = {n: [] for n in [*names, "physics"]}
    for _ in range(3):
        for n in names:
            sim.render_config = configs[n]
            _sync(env.device)
            t0 = time.perf_counter()
            for _ in range(args.calls):
                sim.render_depth()
            _sync(env.device)
            times[n].append((time.perf_counter() - t0) / args.calls * 1e3)
        _sync(env.device)
        t0 = time.perf_counter()
        for _ in range(args.calls):
            sim.step()
        _sync(env.device)
        times["physics"].append((time.perf_counter() - t0) / args.calls * 1e3)
    sim.render_config = nominal
    rows = {}
    for n in names:
        img = images[n]
        if configs[n].max_distance == configs[names[0]].max_distance:
            ok = torch.equal(img, ref)
            check = "identical depth"
        else:
            ok = torch.equal(img.clamp(max=cc.max_range), ref.clamp(max=cc.max_range))
            check = f"identical depth up to {cc.max_range:g} m"
        failed |= not ok
        ms = statistics.median(times[n])
        rows[n] = {"ms": ms, "ok": ok, "ray_range": configs[n].max_distance, "order": configs[n].render_order.name,
                   "block_dim": configs[n].block_dim}
        print(f"{n:18s} {ms:7.3f} ms/render  ({configs[n].render_order.name}, rays {configs[n].max_distance:.2f} m,"
              f" block {configs[n].block_dim})  {check}: {'PASS' if ok else 'FAIL'}")
    print(f"{'physics':18s} {statistics.median(times['physics']):7.3f} ms/step (substeps of one control step)")
    print(json.dumps({"device": torch.cuda.get_device_name() if env.device.startswith("cuda") else "cpu",
                      "task": args.task, "num_envs": args.num_envs, "calls": args.calls, "variants": rows,
                      "physics_ms": statistics.median(times["physics"])}))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
