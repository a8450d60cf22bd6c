"""Playing a trained policy headless (scripts/play.py): episode return, distance, collisions and heading error
[deg] (mean +- std), with a video of one env and a USD of all of them on request."""

from __future__ import annotations

import time

import torch

from ..checkpoints import resolve_checkpoint, run_config_of
from ..errors import UserError
from ..evaluation import StateResets, StochasticPolicy, with_state_resets
from ..runner import load_trained_policy
from ..video import UsdRecorder, VideoRecorder, check_usd_path, video_format


def training_task(checkpoint: str | None) -> str | None:
    """The task a ``--checkpoint`` file or run folder was trained on (its config.json), or None (also for a
    checkpoint that does not exist: that error comes with the checkpoint's loading, after the options' checks)."""
    if checkpoint is None:
        return None
    try:
        return (run_config_of(resolve_checkpoint(checkpoint)) or {}).get("task")
    except UserError:
        return None


def _check_flags(args) -> None:
    """Fill the defaults that depend on other flags and refuse bad combinations before the env is built."""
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


def run(args) -> None:
    """scripts/play.py: load the checkpoint, roll ``--episodes`` out (``--max_steps`` at most) and print the
    episodes' mean +- std; ``--record``, ``--video`` and ``--viewer usd`` write what they name."""
    _check_flags(args)
    trained = load_trained_policy(args)
    env = trained.env
    policy = trained.runner.get_inference_policy(env.device)
    if args.stochastic or args.noise_scale is not None:
        torch.manual_seed(trained.env_cfg.seed)  # the action samples, reproducible
        policy = StochasticPolicy(policy, noise_scale=args.noise_scale or 1.0)
    policy = with_state_resets(policy, trained.runner.alg.actor, env.num_envs, env.device)  # its trained memory
    every = policy.every if isinstance(policy, StateResets) else 0
    print(f"playing {trained.path} on task {trained.spec.name} ({env.num_envs} envs, policy "
          f"{trained.train_cfg.policy}{f', its state dropped every {every} steps' if every else ''})")
    if args.record:
        from ..snapshot import write_snapshots

        write_snapshots(env, args.record)

    video = usd = None
    if args.video:
        video = VideoRecorder(env, args.video, env_id=args.video_env, size=args.video_size, every=args.video_every,
                              max_frames=args.video_steps)
    if args.viewer:
        usd = UsdRecorder(env, args.viewer[1])
    stats = {"return": [], "distance": [], "collisions": [], "heading": []}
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
