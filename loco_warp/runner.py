"""Glue between a task, the env and rsl-rl's ``OnPolicyRunner`` (used by train.py, play.py, benchmark.py)."""

from __future__ import annotations

import json
import os

from .cli import (
    UserError,
    apply_override,
    check_state_dict,
    get_task_or_fail,
    latest_checkpoint,
    load_checkpoint,
    resolve_checkpoint,
    run_config_of,
)
from .config import to_dict


def build_configs(args, play: bool = False):
    """Task factories + CLI flags -> (task spec, EnvCfg, TrainCfg)."""
    spec = get_task_or_fail(args.task)
    env_cfg = spec.make_env_cfg(play=play)
    train_cfg = spec.make_train_cfg()
    if getattr(args, "num_envs", None) is not None:
        env_cfg.num_envs = args.num_envs
    if getattr(args, "seed", None) is not None:
        env_cfg.seed = args.seed
    if getattr(args, "device", None) is not None:
        env_cfg.device = args.device
    if getattr(args, "policy", None):
        from .models import POLICIES

        if args.policy not in POLICIES:
            raise UserError(f"unknown policy '{args.policy}'; available: {', '.join(POLICIES)}")
        train_cfg.policy = args.policy
    if getattr(args, "max_iterations", None) is not None:
        train_cfg.max_iterations = args.max_iterations
    for assignment in getattr(args, "set", []) or []:
        apply_override({"env": env_cfg, "train": train_cfg}, assignment)
    env_cfg.steps_per_iteration = train_cfg.num_steps_per_env
    if not 0.0 < train_cfg.torch_memory_fraction <= 1.0:
        raise UserError(f"train.torch_memory_fraction must be in (0, 1], got {train_cfg.torch_memory_fraction}")
    return spec, env_cfg, train_cfg


def make_env(env_cfg):
    import robots

    from .env import LocoEnv

    try:
        robot = robots.get_robot(env_cfg.robot)
    except KeyError as e:
        raise UserError(e.args[0]) from None
    try:
        return LocoEnv(env_cfg, robot)
    except ValueError as e:
        raise UserError(str(e)) from None


def configure_torch() -> None:
    """TF32 matmuls/convolutions on Ampere+ GPUs (float32 storage, ~3x faster GEMMs; PPO does not notice), and
    flush-to-zero on the CPU (the scan's decays exp(Delta * A) underflow towards denormals)."""
    import torch

    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    torch.set_flush_denormal(True)


def make_runner(env, train_cfg, log_dir: str | None, run_name: str = ""):
    import torch
    from rsl_rl.runners import OnPolicyRunner

    configure_torch()
    from .train_cfg import to_rsl_rl

    frac = train_cfg.torch_memory_fraction
    if str(env.device).startswith("cuda") and frac < 1.0:
        torch.cuda.set_per_process_memory_fraction(frac, torch.device(env.device))

    rsl_cfg = to_rsl_rl(train_cfg, env.num_envs, run_name)
    runner = OnPolicyRunner(env, rsl_cfg, log_dir=log_dir, device=env.device)
    return runner, rsl_cfg


def save_run_config(log_dir: str, env, env_cfg, train_cfg, rsl_cfg) -> None:
    obs = env.get_observations()
    data = {
        "task": env_cfg.task,
        "policy": train_cfg.policy,
        "obs_shapes": {k: list(v.shape[1:]) for k, v in obs.items()},
        "num_actions": env.num_actions,
        "env": to_dict(env_cfg),
        "train": to_dict(train_cfg),
        "rsl_rl": to_dict(rsl_cfg),
    }
    with open(os.path.join(log_dir, "config.json"), "w") as f:
        json.dump(data, f, indent=2)


def load_into_runner(runner, path: str, ckpt: dict, load_optimizer: bool) -> None:
    check_state_dict(path, "actor", ckpt["actor_state_dict"], runner.alg.get_policy())
    check_state_dict(path, "critic", ckpt["critic_state_dict"], runner.alg._raw_critic)
    runner.load(path, load_cfg={"actor": True, "critic": True, "optimizer": load_optimizer, "iteration": True},
                map_location=str(runner.device))


def check_obs_compatible(path: str, run_cfg: dict | None, env) -> None:
    """Zero-shot evaluation needs the observation spaces of the training task."""
    if not run_cfg or "obs_shapes" not in run_cfg:
        return
    obs = env.get_observations()
    here = {k: list(v.shape[1:]) for k, v in obs.items()}
    if here != run_cfg["obs_shapes"] or run_cfg.get("num_actions", env.num_actions) != env.num_actions:
        raise UserError(
            f"checkpoint '{path}' was trained with observations {run_cfg['obs_shapes']} and "
            f"{run_cfg.get('num_actions')} actions; task '{env.cfg.task}' has {here} and {env.num_actions}"
        )


def find_trained_policy(args, task_name: str, train_cfg):
    """Checkpoint of ``--checkpoint`` (file or run folder) or the newest run of the task; the policy settings
    saved beside it replace the task's defaults. Returns (path, checkpoint dict, saved run config or None)."""
    path = resolve_checkpoint(args.checkpoint) if args.checkpoint else latest_checkpoint(args.log_root, task_name)
    ckpt = load_checkpoint(path)
    run_cfg = run_config_of(path)
    if run_cfg:
        train_cfg.policy = run_cfg.get("policy", train_cfg.policy)
        train_cfg.policy_kwargs = run_cfg.get("train", {}).get("policy_kwargs", {}) or {}
    return path, ckpt, run_cfg
