"""Write headless pictures of a task (depth grid, third-person color views, top-down map, USD scene).

    python scripts/snapshot.py --task rugged --num_envs 8 --out snapshots/rugged [--steps 20]

Outputs go to --out (default snapshots/<task>, ignored by git).
"""

from __future__ import annotations

import os

import torch

from loco_warp.cli import make_parser, positive_int, run_main
from loco_warp.runner import build_configs, make_env
from loco_warp.snapshot import write_snapshots


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("--out", default=None, help="output folder")
    p.add_argument("--steps", type=positive_int, default=10, help="control steps (zero action) before the snapshot")
    args = p.parse_args()
    if args.num_envs is None:
        args.num_envs = 8
    spec, env_cfg, _ = build_configs(args, play=True)
    env = make_env(env_cfg)
    for _ in range(args.steps):
        env.step(torch.zeros(env.num_envs, env.num_actions, device=env.device))
    write_snapshots(env, args.out or os.path.join("snapshots", spec.name))


if __name__ == "__main__":
    run_main(main)
