"""Train a policy with rsl-rl's PPO on a registered task.

    python scripts/train.py --task thin_obstacle --num_envs 64 [--policy mamba] [--max_iterations N]
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout too

from loco_warp.cli import (
    latest_checkpoint,
    load_checkpoint,
    make_parser,
    new_run_dir,
    positive_int,
    resolve_checkpoint,
    run_main,
)
from loco_warp.runner import build_configs, load_into_runner, make_env, make_runner, save_run_config


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("--policy", default=None, help="mamba (default), transformer, concat, proprio_mlp, "
                   "mamba_vision, transformer_vision")
    p.add_argument("--max_iterations", type=positive_int, default=None, help="learning iterations")
    p.add_argument("--run_name", default=None, help="suffix of the run folder")
    p.add_argument("--log_dir", default=None, help="run folder (default logs/<task>/<timestamp>)")
    p.add_argument("--log_root", default="logs", help="root of the default run folders")
    p.add_argument("--resume", action="store_true", help="start from the latest checkpoint of this task")
    p.add_argument("--checkpoint", default=None, help="checkpoint file or run folder to start from")
    args = p.parse_args()

    spec, env_cfg, train_cfg = build_configs(args)
    resume_path = None
    if args.checkpoint:
        resume_path = resolve_checkpoint(args.checkpoint)
    elif args.resume:
        resume_path = latest_checkpoint(args.log_root, spec.name)
    ckpt = load_checkpoint(resume_path) if resume_path else None  # fail before building the env

    log_dir = new_run_dir(args.log_root, spec.name, args.run_name, args.log_dir)
    env = make_env(env_cfg)
    runner, rsl_cfg = make_runner(env, train_cfg, log_dir, args.run_name or "")
    if ckpt is not None:
        load_into_runner(runner, resume_path, ckpt, load_optimizer=True)
        print(f"resumed from {resume_path}")
    save_run_config(log_dir, env, env_cfg, train_cfg, rsl_cfg)
    print(f"task {spec.name} | {env.num_envs} envs on {env.device} | policy {train_cfg.policy} | logs {log_dir}")
    runner.learn(train_cfg.max_iterations, init_at_random_ep_len=train_cfg.init_at_random_ep_len)


if __name__ == "__main__":
    run_main(main)
