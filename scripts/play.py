"""Play a trained policy headless and report episode return, distance and collisions (mean +- std).

    python scripts/play.py --task thin_obstacle [--checkpoint PATH] [--episodes 10] [--num_envs 16]

Without --checkpoint the newest checkpoint of the newest run of the task is used. A checkpoint trained on
one task can be evaluated on another with the same observation spaces (zero-shot transfer).
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch

from loco_warp.cli import make_parser, positive_int, run_main
from loco_warp.runner import (
    build_configs,
    check_obs_compatible,
    find_trained_policy,
    load_into_runner,
    make_env,
    make_runner,
)


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("--checkpoint", default=None, help="checkpoint file or run folder")
    p.add_argument("--log_root", default="logs", help="where to look for the latest run")
    p.add_argument("--episodes", type=positive_int, default=10, help="episodes to evaluate")
    p.add_argument("--record", default=None, metavar="DIR", help="write depth / scene snapshots to DIR")
    args = p.parse_args()
    if args.num_envs is None:
        args.num_envs = 16

    spec, env_cfg, train_cfg = build_configs(args, play=True)
    path, ckpt, run_cfg = find_trained_policy(args, spec.name, train_cfg)

    env = make_env(env_cfg)
    check_obs_compatible(path, run_cfg, env)
    runner, _ = make_runner(env, train_cfg, log_dir=None)
    load_into_runner(runner, path, ckpt, load_optimizer=False)
    policy = runner.get_inference_policy(env.device)
    print(f"playing {path} on task {spec.name} ({env.num_envs} envs, policy {train_cfg.policy})")

    if args.record:
        from loco_warp.snapshot import write_snapshots

        write_snapshots(env, args.record)

    stats = {"return": [], "distance": [], "collisions": []}
    obs = env.get_observations()
    with torch.inference_mode():
        while len(stats["return"]) < args.episodes:
            actions = policy(obs)
            obs, _, dones, extras = env.step(actions)
            policy.reset(dones)
            episodes = extras.get("episodes")
            if episodes is not None:
                for k in stats:
                    stats[k].extend(episodes[k][episodes["done"]].tolist())
    for k, v in stats.items():
        t = torch.tensor(v[: args.episodes])
        print(f"{k:>10}: {t.mean():9.2f} +- {t.std(unbiased=False):7.2f}")
    print(f"episodes: {args.episodes}")


if __name__ == "__main__":
    run_main(main)
