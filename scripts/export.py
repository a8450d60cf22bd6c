"""Export a trained actor for deployment: ONNX with explicit state inputs/outputs and TorchScript with reset().

    python scripts/export.py --task thin_obstacle [--checkpoint PATH] [--out DIR]
"""

from __future__ import annotations

import os

from loco_warp.cli import make_parser, run_main
from loco_warp.errors import UserError
from loco_warp.runner import build_configs, find_trained_policy, load_into_runner, make_env, make_runner


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("--checkpoint", default=None, help="checkpoint file or run folder")
    p.add_argument("--log_root", default="logs", help="where to look for the latest run")
    p.add_argument("--out", default=None, help="output folder (default: <run>/exported)")
    args = p.parse_args()
    args.num_envs = 1
    spec, env_cfg, train_cfg = build_configs(args, play=True)
    path, ckpt, run_cfg = find_trained_policy(args, spec.name, train_cfg)
    env_cfg.camera.enabled = False  # only the observation shapes are needed
    env = make_env(env_cfg)
    runner, _ = make_runner(env, train_cfg, log_dir=None)
    load_into_runner(runner, path, ckpt, load_optimizer=False)
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(path)), "exported")
    if os.path.exists(os.path.join(out, "policy.onnx")):
        raise UserError(f"'{out}' already holds an export; pick another --out")
    os.makedirs(out, exist_ok=True)
    from loco_warp.models.export import export_jit, export_onnx

    actor = runner.alg.get_policy()
    export_onnx(actor, os.path.join(out, "policy.onnx"))
    export_jit(actor, os.path.join(out, "policy.pt"))
    print(f"wrote {out}/policy.onnx (inputs proprio, depth{', ssm_in, conv_in' if actor.is_recurrent else ''}) "
          f"and {out}/policy.pt (TorchScript, reset())")


if __name__ == "__main__":
    run_main(main)
