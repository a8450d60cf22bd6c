"""Play a trained policy headless and report episode return, distance and collisions (mean +- std).

    python scripts/play.py --task thin_obstacle [--checkpoint PATH | --load_run RUN [--checkpoint NAME]]
        [--episodes 10] [--num_envs 16] [--max_steps N] [--video FILE.mp4|FILE.gif [--video_env 0]
        [--video_steps N] [--video_every 2] [--video_size 320x240]] [--viewer usd FILE.usd]

Without --checkpoint or --load_run the newest checkpoint of the newest run of the task is used. Without --task a
--checkpoint plays on the task it was trained on (its config.json), else on thin_obstacle. A checkpoint trained on
one task can be evaluated on another with the same observation spaces (zero-shot transfer).

--video records a third-person color view following one env (ray traced, that env only) with its depth input
as an inset and its distance and collisions written on it, at 1 / (control dt x --video_every) fps; by default
until that env's first episode ends (or the --episodes are done). --viewer usd writes every control step of
all envs as a time-sampled USD (Newton's ViewerUSD).
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import time

import torch

from loco_warp.cli import UserError, make_parser, positive_int, resolve_checkpoint, run_config_of, run_main
from loco_warp.runner import (
    build_configs,
    check_obs_compatible,
    find_trained_policy,
    load_into_runner,
    make_env,
    make_runner,
)
from loco_warp.video import UsdRecorder, VideoRecorder, check_usd_path, parse_size, video_format


def training_task(checkpoint: str | None) -> str | None:
    """The task a ``--checkpoint`` file or run folder was trained on (its config.json), or None (also for a
    checkpoint that does not exist: that error comes with the checkpoint's loading, after the options' checks)."""
    if checkpoint is None:
        return None
    try:
        return (run_config_of(resolve_checkpoint(checkpoint)) or {}).get("task")
    except UserError:
        return None


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("--checkpoint", default=None, help="checkpoint file or run folder; with --load_run a "
                   "checkpoint file name in that run (model_10.pt)")
    p.add_argument("--load_run", default=None, metavar="RUN",
                   help="run folder RUN under <log_root>/<task>/ (its newest checkpoint, or --checkpoint)")
    p.add_argument("--log_root", default="logs", help="where to look for the latest run")
    p.add_argument("--episodes", type=positive_int, default=10, help="episodes to evaluate")
    p.add_argument("--record", default=None, metavar="DIR", help="write depth / scene snapshots to DIR")
    p.add_argument("--max_steps", type=positive_int, default=None, help="stop after this many control steps")
    p.add_argument("--video", default=None, metavar="FILE", help="record a .mp4 or .gif of one env")
    p.add_argument("--video_env", type=int, default=0, help="env the video follows")
    p.add_argument("--video_steps", type=positive_int, default=None,
                   help="video frames (default: until the followed env's first episode ends)")
    p.add_argument("--video_every", type=positive_int, default=2, help="record every K-th control step")
    p.add_argument("--video_size", type=parse_size, default=(320, 240), metavar="WxH", help="video frame size")
    p.add_argument("--viewer", nargs=2, default=None, metavar=("KIND", "FILE"),
                   help="hand the rollout to a Newton viewer; only 'usd FILE.usd' (time-sampled USD)")
    p.add_argument("--stochastic", action="store_true",
                   help="sample the actions as in training instead of taking the mean action")
    p.add_argument("--noise_scale", type=float, default=None, metavar="S",
                   help="with sampled actions, multiply the action-noise std by S (implies --stochastic)")
    p.set_defaults(task=None)  # unset: the checkpoint's training task (thin_obstacle without a checkpoint)
    args = p.parse_args()
    if args.task is None:
        args.task = training_task(args.checkpoint if args.load_run is None else None) or "thin_obstacle"
    if args.noise_scale is not None and not (0 < args.noise_scale < float("inf")):
        raise UserError(f"--noise_scale must be a finite number > 0, got {args.noise_scale}")
    if args.num_envs is None:
        args.num_envs = 16
    if args.video:
        video_format(args.video)  # a bad extension fails before the env is built
    if args.viewer and args.viewer[0] != "usd":
        raise UserError(f"--viewer '{args.viewer[0]}' is not supported; use --viewer usd FILE.usd")
    if args.viewer:
        check_usd_path(args.viewer[1])
    if args.video and not 0 <= args.video_env < args.num_envs:
        raise UserError(f"--video_env {args.video_env} is out of range: the run has {args.num_envs} envs")

    spec, env_cfg, train_cfg = build_configs(args, play=True)
    path, ckpt, run_cfg = find_trained_policy(args, spec.name, train_cfg)

    env = make_env(env_cfg)
    check_obs_compatible(path, run_cfg, env)
    runner, _ = make_runner(env, train_cfg, log_dir=None)
    load_into_runner(runner, path, ckpt, load_optimizer=False)
    policy = runner.get_inference_policy(env.device)
    if args.stochastic or args.noise_scale is not None:
        from loco_warp.evaluation import StochasticPolicy

        torch.manual_seed(env_cfg.seed)  # the action samples, reproducible
        policy = StochasticPolicy(policy, noise_scale=args.noise_scale or 1.0)
    print(f"playing {path} on task {spec.name} ({env.num_envs} envs, policy {train_cfg.policy})")

    if args.record:
        from loco_warp.snapshot import write_snapshots

        write_snapshots(env, args.record)

    video = usd = None
    if args.video:
        video = VideoRecorder(env, args.video, env_id=args.video_env, size=args.video_size, every=args.video_every,
                              max_frames=args.video_steps)
    if args.viewer:
        usd = UsdRecorder(env, args.viewer[1])

    stats = {"return": [], "distance": [], "collisions": []}
    t0 = time.perf_counter()
    try:
        steps = _rollout(args, env, policy, stats, video, usd, t0)
    finally:  # an interrupted run still leaves a playable video / USD of what it recorded
        if video is not None:
            video.close()
            print(f"wrote {args.video} ({video.frames} frames, {video.width}x{video.height}, {video.fps:g} fps, "
                  f"{1000 * video.seconds / max(1, video.frames):.0f} ms a frame)")
        if usd is not None:
            usd.close()
            print(f"wrote {args.viewer[1]} ({usd.frames} time samples)")
    done = min(len(stats["return"]), args.episodes)
    if done < args.episodes:
        print(f"stopped at --max_steps {args.max_steps}: {done} of {args.episodes} episodes finished")
    if done == 0:
        print(f"episodes: 0 ({steps} steps)")
        return
    for k, v in stats.items():
        t = torch.tensor(v[:done])
        print(f"{k:>10}: {t.mean():9.2f} +- {t.std(unbiased=False):7.2f}")
    print(f"episodes: {done} ({steps} steps, {time.perf_counter() - t0:.0f} s)")


def _rollout(args, env, policy, stats: dict, video, usd, t0: float) -> int:
    """Step until --episodes are done (and an explicit --video_steps is recorded) or --max_steps; returns the
    control steps taken. Prints progress every 100 steps."""
    obs = env.get_observations()
    steps = 0
    with torch.inference_mode():
        if video is not None:
            video.capture(obs, 0.0)
        if usd is not None:
            usd.log(0)
        while True:
            finished = len(stats["return"]) >= args.episodes
            # An explicit --video_steps keeps the rollout going until its frames are recorded.
            if finished and (video is None or video.max_frames is None or video.done):
                return steps
            if args.max_steps is not None and steps >= args.max_steps:
                return steps
            actions = policy(obs)
            obs, _, dones, extras = env.step(actions)
            policy.reset(dones)
            steps += 1
            episodes = extras.get("episodes")
            if episodes is not None:
                for k in stats:
                    stats[k].extend(episodes[k][episodes["done"]].tolist())
            if video is not None:
                video.after_step(steps, obs, dones)
            if usd is not None:
                usd.log(steps)
            if steps % 100 == 0:
                print(f"step {steps}: {min(len(stats['return']), args.episodes)}/{args.episodes} episodes, "
                      f"{time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    run_main(main)
