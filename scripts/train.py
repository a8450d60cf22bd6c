"""Train a policy with rsl-rl's PPO on a registered task.

    python scripts/train.py --task thin_obstacle --num_envs 64 [--policy mamba] [--max_iterations N]
        [--resume | --checkpoint PATH | --load_run RUN [--checkpoint NAME]]
        [--video [--video_interval N] [--video_length T]] [--logger tensorboard|wandb|neptune]
        [--log_project_name NAME]
    torchrun --nproc_per_node 2 scripts/train.py --task thin_obstacle --num_envs 4096 --distributed

With ``--distributed`` every process (one per GPU) trains ``--num_envs`` envs of its own; rank 0 logs and
checkpoints (loco_warp/distributed.py). Ctrl-C (SIGINT) or SIGTERM finishes the iteration in progress, writes
its checkpoint and exits with 130 or 143. ``--video`` records a clip of env 0 (the play.py view) every N control
steps into ``<run>/videos/``; the git state of the code goes to ``<run>/git/``.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout too

from loco_warp.cli import (
    UserError,
    find_checkpoint,
    make_parser,
    new_run_dir,
    non_negative_int,
    positive_int,
    run_checkpoint,
    run_config_of,
    run_main,
)
from loco_warp.distributed import backend_for, ranks_from_env, setup_rank, shutdown_process_group
from loco_warp.runner import (
    build_configs,
    check_log_writer,
    load_into_runner,
    make_env,
    make_runner,
    save_run_config,
    saved_activation,
)
from loco_warp.stops import TrainingInterrupted
from loco_warp.train_cfg import LOGGERS
from loco_warp.video import TrainingVideo, clip_format, parse_size


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("--policy", default=None, help="mamba (default), transformer, concat, proprio_mlp, "
                   "mamba_vision, transformer_vision")
    p.add_argument("--max_iterations", type=positive_int, default=None, help="learning iterations")
    p.add_argument("--run_name", default=None, help="suffix of the run folder")
    p.add_argument("--log_dir", default=None, help="run folder (default logs/<task>/<timestamp>)")
    p.add_argument("--log_root", default="logs", help="root of the default run folders")
    p.add_argument("--resume", action="store_true", help="start from the latest checkpoint of this task")
    p.add_argument("--checkpoint", default=None, help="checkpoint file or run folder to start from; with "
                   "--load_run a checkpoint file name in that run (model_10.pt)")
    p.add_argument("--load_run", default=None, metavar="RUN",
                   help="start from run folder RUN under <log_root>/<task>/ (its newest checkpoint, or --checkpoint)")
    p.add_argument("--keep_checkpoints", type=non_negative_int, default=5, metavar="K",
                   help="keep the newest K checkpoints of the run, delete older ones (0: keep all)")
    p.add_argument("--logger", choices=LOGGERS, default=None,
                   help="log writer (train.logger; default tensorboard); wandb and neptune also write tensorboard")
    p.add_argument("--log_project_name", default=None, metavar="NAME",
                   help="W&B / Neptune project (train.wandb_project, train.neptune_project; default loco_warp)")
    p.add_argument("--video", action="store_true",
                   help="record clips of env 0 into <run>/videos/step_<N>.mp4 (.gif without imageio-ffmpeg)")
    p.add_argument("--video_interval", type=positive_int, default=2000, metavar="N",
                   help="with --video: a clip starts every N control steps (of all envs at once)")
    p.add_argument("--video_length", type=positive_int, default=200, metavar="T",
                   help="with --video: frames per clip, one per control step")
    p.add_argument("--video_size", type=parse_size, default=(320, 240), metavar="WxH",
                   help="with --video: frame size")
    p.add_argument("--distributed", action="store_true",
                   help="one process per GPU under torchrun; --num_envs is per GPU, rank r seeds seed + r")
    args = p.parse_args()

    ranks = ranks_from_env(args.distributed)
    spec, env_cfg, train_cfg = build_configs(args)
    check_log_writer(train_cfg)
    clip_ext = clip_format(args.video_size) if args.video else None
    if ranks is not None:
        setup_rank(ranks, env_cfg, args.device)
    resume_path = ckpt = None
    checkpoint = run_checkpoint(args.load_run, args.checkpoint, args.log_root, spec.name)
    if checkpoint or args.resume:  # read and check the checkpoint before building the env
        resume_path, ckpt = find_checkpoint(checkpoint, args.log_root, spec.name)
        saved = run_config_of(resume_path) or {}
        saved_policy = saved.get("policy")
        if saved_policy and saved_policy != train_cfg.policy:
            raise UserError(f"checkpoint '{resume_path}' was trained with --policy {saved_policy}, this run uses "
                            f"--policy {train_cfg.policy}")
        act, ours = saved_activation(saved), train_cfg.model.activation
        if act is not None and act != ours:
            raise UserError(f"checkpoint '{resume_path}' was trained with {act} MLPs, this run builds {ours}: "
                            f"add --set train.model.activation={act}")

    main_rank = ranks is None or ranks.is_main
    existed = bool(args.log_dir) and os.path.isdir(args.log_dir)
    # never an old run's folder; the other ranks of a distributed run write nothing
    log_dir = new_run_dir(args.log_root, spec.name, args.run_name, args.log_dir) if main_rank else None
    try:
        env = make_env(env_cfg)
        runner, rsl_cfg = make_runner(env, train_cfg, log_dir, args.run_name or "",
                                      keep_checkpoints=args.keep_checkpoints)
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
        saved_world = infos.get("world_size", 1)
        world = 1 if ranks is None else ranks.world_size
        if saved_world != world:
            print(f"note: {resume_path} was trained by {saved_world} process(es), this run has {world}: "
                  f"an iteration now collects {world} x {env.num_envs} envs' samples")
    if main_rank:
        save_run_config(log_dir, env, env_cfg, train_cfg, rsl_cfg, resumed_from,
                        distributed=None if ranks is None else {
                            "world_size": ranks.world_size, "backend": backend_for(env_cfg.device),
                            "num_envs_per_rank": env.num_envs, "seed_of_rank_0": env_cfg.seed})
    where = env.device if ranks is None else f"each of {ranks.world_size} ranks ({backend_for(env_cfg.device)})"
    print(f"task {spec.name} | {env.num_envs} envs on {where} | policy {train_cfg.policy} | logs {log_dir}")
    video = None
    if clip_ext and main_rank:
        video = TrainingVideo(env, os.path.join(log_dir, "videos"), args.video_interval, args.video_length,
                              size=args.video_size)
        gif = " (GIF: imageio-ffmpeg is not installed)" if clip_ext == ".gif" else ""
        print(f"video: a clip of {args.video_length} steps of env 0 every {args.video_interval} steps into "
              f"{os.path.join(log_dir, 'videos')}{gif}")
        video.attach()
    try:
        runner.learn(train_cfg.max_iterations, init_at_random_ep_len=train_cfg.init_at_random_ep_len)
    except TrainingInterrupted as e:  # Ctrl-C / SIGTERM: the iteration in progress finished and was saved
        print(f"interrupted: {' '.join(str(e).split())}", file=sys.stderr, flush=True)
        sys.exit(e.exit_code)  # 130 (SIGINT) or 143 (SIGTERM)
    finally:
        if video is not None:
            video.close()  # a clip in progress is finished, shorter
        if ranks is not None:
            shutdown_process_group()


if __name__ == "__main__":
    run_main(main)
