"""Training from the command line (scripts/train.py): :func:`start_training` sets a run up, :func:`run` trains it
with rsl-rl's ``learn``. scripts/soak.py starts its runs with :func:`start_training` too."""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Any

from ..checkpoints import find_checkpoint, run_checkpoint, run_config_of
from ..cli import new_run_dir
from ..distributed import Ranks, backend_for, ranks_from_env, setup_rank, shutdown_process_group
from ..errors import UserError
from ..runner import (
    build_configs,
    check_log_writer,
    load_into_runner,
    make_env,
    make_runner,
    restore_model,
    restore_policy_interface,
    save_run_config,
    section_overrides,
)
from ..stops import TrainingInterrupted
from ..video import TrainingVideo, clip_format


@dataclass
class TrainingRun:
    """A run set up by :func:`start_training`, ready for ``runner.learn``."""

    spec: Any
    """The task's :class:`~loco_warp.registry.TaskSpec`."""
    env_cfg: Any
    """The env's resolved config."""
    train_cfg: Any
    """The resolved train config."""
    env: Any
    """The env (:class:`~loco_warp.env.LocoEnv`)."""
    runner: Any
    """The :class:`~loco_warp.loco_runner.LocoRunner`, with the resumed checkpoint loaded."""
    log_dir: str | None
    """The run folder; None on the ranks other than 0 of a distributed run (they write nothing)."""
    ranks: Ranks | None
    """This process's torchrun ranks; None for a single-process run."""


def _checkpoint_to_resume(args, spec, env_cfg, train_cfg) -> tuple[str | None, dict | None]:
    """(path, checkpoint) named by ``--resume`` / ``--checkpoint`` / ``--load_run``, read and checked against this
    run's policy before the env is built, whose model architecture (:func:`restore_model`), camera and action space
    become the checkpoint's (:func:`restore_policy_interface`); (None, None) for a fresh run."""
    log_root = getattr(args, "log_root", "logs")
    checkpoint = run_checkpoint(getattr(args, "load_run", None), getattr(args, "checkpoint", None), log_root,
                                spec.name)
    if not (checkpoint or getattr(args, "resume", False)):
        return None, None
    path, ckpt = find_checkpoint(checkpoint, log_root, spec.name)
    saved = run_config_of(path) or {}
    saved_policy = saved.get("policy")
    if saved_policy and saved_policy != train_cfg.policy:
        raise UserError(f"checkpoint '{path}' was trained with --policy {saved_policy}, this run uses "
                        f"--policy {train_cfg.policy}")
    restore_model(train_cfg, saved, path, keep=section_overrides(args, "model", "train"))
    restore_policy_interface(env_cfg, saved, path, args)
    return path, ckpt


def start_training(args, ranks: Ranks | None = None) -> TrainingRun:
    """Everything before ``learn``: the configs of the task and the flags (:func:`~loco_warp.runner.build_configs`),
    the log writer's check, this rank's device and seed, the checkpoint to resume (``--resume``,
    ``--checkpoint``, ``--load_run``; read and checked before the env is built), a fresh run folder (``--log_dir``
    or one under ``--log_root``; rank 0 only, removed again when the start fails while it is still empty), the env,
    the runner (keeping ``--keep_checkpoints``), the checkpoint loaded into it, and ``config.json``. Flags that
    ``args`` lacks take train.py's defaults."""
    spec, env_cfg, train_cfg = build_configs(args)
    check_log_writer(train_cfg)
    if ranks is not None:
        setup_rank(ranks, env_cfg, args.device)
    resume_path, ckpt = _checkpoint_to_resume(args, spec, env_cfg, train_cfg)
    main_rank = ranks is None or ranks.is_main
    explicit, run_name = getattr(args, "log_dir", None), getattr(args, "run_name", None)
    existed = bool(explicit) and os.path.isdir(explicit)
    # never an old run's folder; the other ranks of a distributed run write nothing
    log_dir = new_run_dir(getattr(args, "log_root", "logs"), spec.name, run_name, explicit) if main_rank else None
    try:
        env = make_env(env_cfg)
        runner, rsl_cfg = make_runner(env, train_cfg, log_dir, run_name or "",
                                      keep_checkpoints=getattr(args, "keep_checkpoints", 5))
        if ckpt is not None:
            load_into_runner(runner, resume_path, ckpt, load_optimizer=True)
            print(f"resumed from {resume_path} (iteration {runner.current_learning_iteration}, "
                  f"env step counter {env.common_step_counter}, mean terrain row {env.tile_row.float().mean():.2f})")
    except BaseException:
        if log_dir and not existed and os.path.isdir(log_dir) and not os.listdir(log_dir):
            os.rmdir(log_dir)  # leave no empty run folder behind a refused start
        raise
    resumed_from = None
    if ckpt is not None:
        resumed_from = {"checkpoint": os.path.abspath(resume_path),
                        "run": os.path.basename(os.path.dirname(os.path.abspath(resume_path))),
                        "iteration": runner.current_learning_iteration,
                        "wall_clock_s": runner.wall_clock_offset}  # restored by load_into_runner
        infos = ckpt.get("infos") if isinstance(ckpt.get("infos"), dict) else {}
        saved_world, world = infos.get("world_size", 1), 1 if ranks is None else ranks.world_size
        if saved_world != world:
            print(f"note: {resume_path} was trained by {saved_world} process(es), this run has {world}: "
                  f"an iteration now collects {world} x {env.num_envs} envs' samples")
    if main_rank:
        save_run_config(log_dir, env, env_cfg, train_cfg, rsl_cfg, resumed_from,
                        distributed=None if ranks is None else {
                            "world_size": ranks.world_size, "backend": backend_for(env_cfg.device),
                            "num_envs_per_rank": env.num_envs, "seed_of_rank_0": env_cfg.seed})
    return TrainingRun(spec, env_cfg, train_cfg, env, runner, log_dir, ranks)


def run(args) -> None:
    """scripts/train.py: start the run (one rank of it with ``--distributed``), attach the ``--video`` clips and
    train ``max_iterations``. Ctrl-C / SIGTERM ends with exit code 130 / 143 after the iteration in progress
    is saved."""
    ranks = ranks_from_env(args.distributed)
    clip_ext = clip_format(args.video_size) if args.video else None
    t = start_training(args, ranks)
    env, log_dir = t.env, t.log_dir
    where = env.device if ranks is None else f"each of {ranks.world_size} ranks ({backend_for(t.env_cfg.device)})"
    print(f"task {t.spec.name} | {env.num_envs} envs on {where} | policy {t.train_cfg.policy} | logs {log_dir}")
    video = None
    if clip_ext and log_dir:
        video = TrainingVideo(env, os.path.join(log_dir, "videos"), args.video_interval, args.video_length,
                              size=args.video_size)
        gif = " (GIF: imageio-ffmpeg is not installed)" if clip_ext == ".gif" else ""
        print(f"video: a clip of {args.video_length} steps of env 0 every {args.video_interval} steps into "
              f"{os.path.join(log_dir, 'videos')}{gif}")
        video.attach()
    try:
        t.runner.learn(t.train_cfg.max_iterations, init_at_random_ep_len=t.train_cfg.init_at_random_ep_len)
    except TrainingInterrupted as e:  # Ctrl-C / SIGTERM: the iteration in progress finished and was saved
        print(f"interrupted: {' '.join(str(e).split())}", file=sys.stderr, flush=True)
        sys.exit(e.exit_code)  # 130 (SIGINT) or 143 (SIGTERM)
    finally:
        if video is not None:
            video.close()  # a clip in progress is finished, shorter
        if ranks is not None:
            shutdown_process_group()
