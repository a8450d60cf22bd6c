"""Exporting a trained actor for deployment (scripts/export.py): ONNX with explicit state inputs and outputs, and
TorchScript with ``reset()`` (:func:`run`)."""

from __future__ import annotations

import os

from ..errors import UserError
from ..runner import build_configs, find_trained_policy, load_into_runner, make_env, make_runner


def run(args) -> None:
    """Export the checkpoint ``args`` names (``--checkpoint``, else the newest run of ``--task`` under
    ``--log_root``) into ``args.out`` (default ``<run>/exported``): ``policy.onnx`` and ``policy.pt``. An existing
    export is never overwritten (UserError)."""
    args.num_envs = 1
    spec, env_cfg, train_cfg = build_configs(args, play=True)
    path, ckpt, _ = find_trained_policy(args, spec.name, train_cfg)
    env_cfg.camera.enabled = False  # only the observation shapes are needed
    env = make_env(env_cfg)
    runner, _ = make_runner(env, train_cfg, log_dir=None)
    load_into_runner(runner, path, ckpt, load_optimizer=False)
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(path)), "exported")
    if os.path.exists(os.path.join(out, "policy.onnx")):
        raise UserError(f"'{out}' already holds an export; pick another --out")
    os.makedirs(out, exist_ok=True)
    from ..models.export import export_jit, export_onnx

    actor = runner.alg.get_policy()
    export_onnx(actor, os.path.join(out, "policy.onnx"))
    export_jit(actor, os.path.join(out, "policy.pt"))
    print(f"wrote {out}/policy.onnx (inputs proprio, depth{', ssm_in, conv_in' if actor.is_recurrent else ''}) "
          f"and {out}/policy.pt (TorchScript, reset())")
