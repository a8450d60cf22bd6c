"""Evaluating trained policies (scripts/evaluate.py): every checkpoint on every task over exactly ``--episodes``
episodes (:func:`~loco_warp.evaluation.run_episodes`), the report as eval.json and eval.md, and with ``--table``
the paper's tables (:mod:`loco_warp.tables`) as table.json and table.md; nothing is ever overwritten."""

from __future__ import annotations

import argparse
import gc
import math
import os
import sys
import time

from ..cli import unique_paths, write_json
from ..errors import UserError
from ..evaluation import (
    DEFAULT_RUNS,
    EPISODES_PER_RUN,
    METRICS,
    StateResets,
    StepTrace,
    StochasticPolicy,
    aggregate,
    evaluation_markdown,
    policy_output_label,
    protocol_report,
    run_episodes,
    summarize,
    with_state_resets,
)
from ..runner import build_configs, check_obs_compatible, find_trained_policy, load_trained_policy, make_env
from ..tables import TABLE_TASKS, TRAIN_TASK, load_reports, paper_tables, tables_markdown


def run(args) -> None:
    """scripts/evaluate.py: check the flags, then build the tables from eval.json files (``--from_json``) or
    evaluate the checkpoints and write the report (and the tables with ``--table``)."""
    _check_modes(args)
    if args.from_json:
        return _table_from_json(args)
    if args.noise_scale is not None:
        if not (args.noise_scale > 0 and math.isfinite(args.noise_scale)):
            raise UserError(f"--noise_scale must be a finite number > 0, got {args.noise_scale}")
        args.stochastic = True
    from ..env import resolve_device

    try:
        args.device = resolve_device(args.device)
    except ValueError as e:
        raise UserError(str(e)) from None
    if args.num_envs is None:
        args.num_envs = min(args.episodes, 16 if args.device == "cpu" else 256)
    sources = _sources(args)  # every checkpoint resolved and loaded before any env is built
    tasks = _tasks(args, sources)
    runs, seed = [], None
    for task in tasks:
        for src in sources:
            entry, seed = _evaluate(args, task, src)
            runs.append(entry)
    report = _report(args, runs, seed)
    text = evaluation_markdown(report)
    print(text)
    out = args.out or os.path.dirname(os.path.abspath(sources[0]["path"]))
    os.makedirs(out, exist_ok=True)
    json_path, md_path = unique_paths(out, "eval", [".json", ".md"])
    write_json(json_path, report)
    with open(md_path, "x") as f:
        f.write(text)
    print(f"wrote {json_path} and {md_path}")
    if args.table:
        _write_tables(args, runs, policy_output_label(report["meta"]), [json_path], out)


def _configs(args, task: str, checkpoint: str | None):
    """(spec, env cfg, train cfg with the run's policy settings, checkpoint path, checkpoint, run config)."""
    a = argparse.Namespace(**{**vars(args), "task": task, "checkpoint": checkpoint})
    spec, env_cfg, train_cfg = build_configs(a, play=True)
    path, ckpt, run_cfg = find_trained_policy(a, spec.name, train_cfg)
    return spec, env_cfg, train_cfg, path, ckpt, run_cfg


def _sources(args) -> list[dict]:
    """The checkpoints to evaluate (``--checkpoint``, the ``--table`` paths, or the newest run of the first
    task), each with its run config, policy, training task and seed."""
    first_task = args.task[0] if args.task else "thin_obstacle"
    sources = []
    for c in [*args.paths, *(args.checkpoint or [])] or [None]:
        _, _, train_cfg, path, _, run_cfg = _configs(args, first_task, c)
        sources.append({"path": path, "run_cfg": run_cfg, "policy": train_cfg.policy,
                        "train_task": (run_cfg or {}).get("task", "?"),
                        "train_seed": ((run_cfg or {}).get("env") or {}).get("seed")})
        if args.table and sources[-1]["train_task"] != TRAIN_TASK:
            raise UserError(f"--table {args.table} takes checkpoints trained on {TRAIN_TASK}; {path} was trained on "
                            f"{sources[-1]['train_task']}")
    spaces = {str(((s["run_cfg"] or {}).get("obs_shapes"), (s["run_cfg"] or {}).get("num_actions")))
              for s in sources if s["run_cfg"] and "obs_shapes" in s["run_cfg"]}
    if len(spaces) > 1:
        raise UserError(f"the checkpoints were trained with different observation spaces: {' vs '.join(spaces)}")
    return sources


def _tasks(args, sources: list[dict]) -> list[str]:
    """``--task``, the tables' tasks, or the checkpoints' training tasks; every task after the first is checked
    to give the observations the checkpoints were trained on (the first is checked when it is evaluated)."""
    if args.task:
        tasks = args.task
    elif args.table:
        tasks = list(TABLE_TASKS)
    else:
        tasks = list(dict.fromkeys(s["train_task"] for s in sources))
        if "?" in tasks:
            raise UserError("a checkpoint has no config.json with its training task beside it; pass --task")
    for task in tasks[1:]:  # fail before hours of evaluation on the first task
        one = argparse.Namespace(**{**vars(args), "num_envs": 1})
        _, env_cfg, _, path, _, run_cfg = _configs(one, task, sources[0]["path"])
        env = make_env(env_cfg)
        check_obs_compatible(path, run_cfg, env)
        del env
        gc.collect()
    return tasks


def _evaluate(args, task: str, src: dict) -> tuple[dict, int]:
    """One checkpoint on one task: (the eval.json ``runs`` entry, the env's seed)."""
    trained = load_trained_policy(argparse.Namespace(**{**vars(args), "task": task, "checkpoint": src["path"]}))
    spec, env_cfg, train_cfg, path, env = trained.spec, trained.env_cfg, trained.train_cfg, trained.path, trained.env
    policy = trained.runner.get_inference_policy(env.device)
    if args.stochastic:
        import torch

        torch.manual_seed(env_cfg.seed)  # the action samples, reproducible per run
        policy = StochasticPolicy(policy, noise_scale=args.noise_scale or 1.0)
    actor = trained.runner.alg.actor
    if args.state_reset_every and not getattr(actor, "is_recurrent", False):
        raise UserError(f"--state_reset_every: {path} is a {train_cfg.policy} policy, which carries no state")
    policy = with_state_resets(policy, actor, env.num_envs, env.device, args.state_reset_every)
    every = policy.every if isinstance(policy, StateResets) else 0
    train_preset = ((trained.run_cfg or {}).get("env") or {}).get("reward_preset")
    if train_preset and train_preset != env_cfg.reward_preset:
        print(f"note: {path} was trained with reward preset '{train_preset}'; its returns here are under "
              f"'{env_cfg.reward_preset}' (--set env.reward_preset={train_preset} to use the training one)",
              file=sys.stderr)
    t0 = time.time()
    label = f"{spec.name} | {train_cfg.policy} | {os.path.basename(path)}"

    def progress(done, wanted, steps):
        print(f"  {label}: {done}/{wanted} episodes, {steps} steps, {time.time() - t0:.0f} s", flush=True)

    trace = StepTrace(int(env.max_episode_length), env.device) if args.trace else None
    per_episode = run_episodes(env, policy, args.episodes, progress=progress, trace=trace)
    seconds = time.time() - t0
    run = os.path.basename(os.path.dirname(os.path.abspath(path)))
    entry = {
        "task": spec.name, "policy": train_cfg.policy, "train_task": src["train_task"],
        "train_seed": src["train_seed"],
        "run": f"{run}/{os.path.basename(path)}", "checkpoint": os.path.abspath(path),
        "iteration": trained.ckpt.get("iter"), "state_reset_every": every, "episodes": args.episodes,
        "reward_preset": env_cfg.reward_preset,
        "train_reward_preset": train_preset, "num_envs": env.num_envs,
        "control_dt": env.control_dt, "max_episode_length": env.max_episode_length,
        "seconds": round(seconds, 2), "summary": summarize(per_episode, env.control_dt),
        "per_episode": {k: v.tolist() for k, v in per_episode.items()},
    }
    if trace is not None:
        entry["trace"] = trace.rows(args.episodes)
    s = entry["summary"]
    print(f"{spec.name} | {train_cfg.policy} | {path}: {args.episodes} episodes in {seconds:.1f} s, "
          f"return {s['return']['mean']:.2f}, distance {s['distance']['mean']:.2f} m", flush=True)
    del trained, policy, env
    gc.collect()
    return entry, env_cfg.seed


def _state_resets(args, runs: list[dict]) -> int | None:
    """The report's ``state_reset_every``: ``--state_reset_every``, else the runs' own schedule where they share
    one (None where they differ; each run records its own)."""
    if args.state_reset_every is not None:
        return args.state_reset_every
    own = {r.get("state_reset_every", 0) for r in runs}
    return own.pop() if len(own) == 1 else None


def _report(args, runs: list[dict], seed: int | None) -> dict:
    """The eval.json report: its ``meta``, the ``runs`` and, per (task, policy, training task), the
    ``aggregate`` over runs; with ``--protocol paper`` the ``protocol`` section."""
    groups: dict[tuple, list[dict]] = {}
    for r in runs:
        groups.setdefault((r["task"], r["policy"], r["train_task"]), []).append(r)
    report = {
        "meta": {
            "episodes": args.episodes, "seed": seed, "num_envs": args.num_envs, "device": args.device,
            "protocol": args.protocol,
            "overrides": args.set, "command": sys.argv, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "policy_output": ("deterministic" if not args.stochastic else "stochastic" if not args.noise_scale
                              else f"stochastic, noise x{args.noise_scale:g}"),
            "state_reset_every": _state_resets(args, runs),
            "std": "population (ddof=0): over episodes per run, over runs' means",
            "episode_selection": "per-env quotas of consecutive episodes from the env's start, every one complete",
            "metrics": METRICS,
        },
        "runs": runs,
        "aggregate": [{"task": t, "policy": pol, "train_task": tt, "num_runs": len(rs),
                       "checkpoints": [r["checkpoint"] for r in rs],
                       "summary": aggregate([r["summary"] for r in rs])} for (t, pol, tt), rs in groups.items()],
    }
    if args.protocol == "paper":
        report["protocol"] = protocol_report(runs, args.runs)
    return report


def _check_modes(args) -> None:
    """The flag combinations of --protocol / --runs / --table / --from_json / paths; fills their defaults."""
    if args.paths and not args.table:
        raise UserError(f"positional paths ({args.paths[0]} ...) are read by --table only; pass checkpoints with "
                        "--checkpoint")
    if args.from_json and not args.table:
        raise UserError("--from_json builds a --table; pass --table paper")
    if args.table:
        if args.protocol == "episodes":
            raise UserError(f"--table {args.table} scores with --protocol paper, not --protocol episodes")
        args.protocol = "paper"
        if not args.paths and not args.checkpoint:
            raise UserError(f"--table {args.table} needs checkpoints or bank folders (eval.json files with "
                            "--from_json) as arguments")
    args.protocol = args.protocol or "episodes"
    if args.runs is not None and args.protocol != "paper":
        raise UserError("--runs counts the runs of --protocol paper; pass --protocol paper")
    args.runs = args.runs or DEFAULT_RUNS
    if args.from_json:
        given = {"--checkpoint": args.checkpoint, "--task": args.task, "--episodes": args.episodes,
                 "--num_envs": args.num_envs, "--seed": args.seed, "--device": args.device,
                 "--stochastic": args.stochastic or None, "--noise_scale": args.noise_scale, "--set": args.set or None,
                 "--state_reset_every": args.state_reset_every}
        extra = [flag for flag, v in given.items() if v is not None]
        if extra:
            raise UserError(f"--from_json runs no episodes; {', '.join(extra)} would be ignored")
        return
    need = args.runs * EPISODES_PER_RUN
    if args.episodes is None:
        args.episodes = need if args.protocol == "paper" else 256
    elif args.protocol == "paper" and args.episodes < need:
        raise UserError(f"--protocol paper with --runs {args.runs} needs --episodes >= {need}, got {args.episodes}")


def _table_from_json(args) -> None:
    try:
        reports = load_reports(args.paths)
    except ValueError as e:
        raise UserError(str(e)) from None
    outputs = {policy_output_label(r["meta"]) for _, r in reports if isinstance(r.get("meta"), dict)}
    if len(outputs) > 1:
        raise UserError(f"the eval.json files mix policy outputs ({', '.join(sorted(outputs))}); pass one kind")
    runs = [{**r, "source": path} for path, rep in reports for r in rep["runs"]]
    out = args.out or os.path.dirname(os.path.abspath(reports[0][0]))
    _write_tables(args, runs, outputs.pop() if outputs else "deterministic", [p for p, _ in reports], out)


def _write_tables(args, runs: list[dict], policy_output: str, sources: list[str], out: str) -> None:
    """table.json and table.md (never overwritten) from eval.json ``runs`` entries."""
    try:
        result = paper_tables(runs, args.runs)
    except ValueError as e:
        raise UserError(str(e)) from None
    for label in result["left_out"]:
        print(f"note: left out of the tables (not trained on {TRAIN_TASK}, or another task): {label}", file=sys.stderr)
    for note in result["notes"]:
        print(f"note: {note}", file=sys.stderr)
    meta = {"table": args.table, "paper": "LocoMamba paper (Wang and Tao, arXiv:2508.11849), Table 2/3",
            "runs": args.runs, "episodes_per_run": EPISODES_PER_RUN, "policy_output": policy_output,
            "sources": [os.path.abspath(s) for s in sources], "command": sys.argv,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    text = tables_markdown(result, meta)
    print(text)
    os.makedirs(out, exist_ok=True)
    json_path, md_path = unique_paths(out, "table", [".json", ".md"])
    write_json(json_path, {"meta": meta, **result})
    with open(md_path, "x") as f:
        f.write(text)
    print(f"wrote {json_path} and {md_path}")
