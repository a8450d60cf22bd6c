"""What ``scripts/benchmark.py`` measures (its docstring says what each figure is): the simulation stack's
throughput (:func:`run`), the PPO iteration alone (:func:`ppo_only`), the levers side by side (:func:`compare`)
and the scaling over processes (:func:`scaling`)."""


from __future__ import annotations

import json
import os
import sys
import time

import torch
import warp as wp

from ..benchmarks import compare_levers, format_table, parse_levers
from ..config import to_dict
from ..distributed import ranks_from_env, setup_rank, shutdown_process_group
from ..env import resolve_device
from ..errors import TrainingError, UserError
from ..runner import build_configs, make_env, make_runner

_KEYS = {"physics": "physics", "physics+depth": "physics_depth", "rollout policy step": "rollout_policy_step",
         "env step + policy": "env_step_policy",
         "env step + policy + 1% resets": "env_step_policy_resets", "PPO update": "ppo_update",
         "PPO iteration": "ppo_iteration"}


def _sync(device: str) -> None:
    wp.synchronize_device(device)
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _rate(fn, steps: int, n: int, device: str, what: str = "") -> tuple[float, float]:
    if what:
        print(f"measuring {what}...", flush=True)
    fn()  # warm-up (JIT, graph capture, allocator)
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    _sync(device)
    dt = (time.perf_counter() - t0) / steps
    return n / dt, dt * 1e3


def run(args) -> None:
    """The benchmark ``args`` (scripts/benchmark.py's flags) ask for."""
    if args.ranks is not None:
        scaling(args)
        return
    if args.concurrent is not None:
        concurrent(args)
        return
    if args.compare is not None or args.lever:
        compare(args)
        return
    ranks = ranks_from_env(args.distributed)
    if ranks is not None:
        args.ppo_only = True
    try:
        on_cpu = resolve_device(args.device) == "cpu"
    except ValueError as e:
        raise UserError(str(e)) from None
    args.num_envs = args.num_envs or (64 if on_cpu else 1024)
    args.steps = args.steps or (10 if on_cpu else 50)
    args.iterations = args.iterations or (1 if on_cpu else 2)
    print(f"benchmark: {args.task}, {args.num_envs} envs, {args.steps} steps per measurement, "
          f"{args.iterations} PPO iteration(s); building the env...", flush=True)
    _, env_cfg, train_cfg = build_configs(args)
    if ranks is not None:
        setup_rank(ranks, env_cfg, args.device)
    if args.count_ops:
        count_ops(env_cfg, train_cfg)
        return
    if args.time_parts:
        time_parts(env_cfg, train_cfg, args)
        return
    if args.ppo_only:
        try:
            ppo_only(env_cfg, train_cfg, args, ranks)
        finally:
            if ranks is not None:
                shutdown_process_group()  # a gloo group left to the teardown can abort a rank after its work
        return
    t0 = time.perf_counter()
    env = make_env(env_cfg)
    build_s = time.perf_counter() - t0
    dev, n, sim = env.device, env.num_envs, env.sim
    name = torch.cuda.get_device_name(torch.device(dev)) if dev.startswith("cuda") else "cpu"
    rows = {}
    rows["physics"] = _rate(sim.step, args.steps, n, dev, "physics")
    rows["physics+depth"] = _rate(lambda: (sim.step(), sim.render_depth()), args.steps, n, dev, "physics+depth")
    runner, _ = make_runner(env, train_cfg, log_dir=None)
    policy = runner.get_inference_policy(dev)
    state = {"obs": env.get_observations()}

    def env_step():
        with torch.inference_mode():
            actions = policy(state["obs"])
            state["obs"], _, dones, _ = env.step(actions)
            policy.reset(dones)

    def act():
        with torch.inference_mode():
            runner.alg.act(state["obs"])

    runner.alg.train_mode()
    rows["rollout policy step"] = _rate(act, args.steps, n, dev, "rollout policy step")
    runner.alg.eval_mode()
    rows["env step + policy"] = _rate(env_step, args.steps, n, dev, "env step + policy")
    n_reset = max(1, n // 100)

    def env_step_resets():
        mask = torch.zeros(n, dtype=torch.bool, device=dev)
        mask[torch.randperm(n, device=dev)[:n_reset]] = True
        env._reset_envs(mask)  # what env.step does for its done envs
        env_step()

    rows["env step + policy + 1% resets"] = _rate(env_step_resets, args.steps, n, dev, "env step + policy + 1% resets")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
            for _ in range(3):
                env_step()
            _sync(dev)
        print(prof.key_averages().table(sort_by="self_cuda_time_total", row_limit=20, max_name_column_width=60))
    if not args.skip_ppo:
        runner.alg.train_mode()
        print(f"measuring PPO iterations (1 warm-up + {args.iterations})...", flush=True)
        runner.learn(1)  # warm-up
        _sync(dev)
        t0 = time.perf_counter()
        runner.learn(args.iterations)
        _sync(dev)
        it_s = (time.perf_counter() - t0) / args.iterations
        samples = n * train_cfg.num_steps_per_env
        # The storage still holds the last rollout (clear() only rewinds its step counter): update on it again.
        t0 = time.perf_counter()
        runner.alg.update()
        _sync(dev)
        up_s = time.perf_counter() - t0
        rows["PPO update"] = (samples / up_s, up_s * 1e3)
        rows["PPO iteration"] = (samples / it_s, it_s * 1e3)

    # Peak of torch's allocator over the whole run (Warp's simulation buffers are not in it).
    peak_gib = torch.cuda.max_memory_allocated(torch.device(dev)) / 2**30 if dev.startswith("cuda") else None
    print(f"\n{env_cfg.task} | {n} envs | {name} | policy {train_cfg.policy} | build {build_s:.1f} s"
          + (f" | torch peak {peak_gib:.1f} GiB" if peak_gib is not None else ""))
    print(f"{'measurement':<30} {'env-steps/s':>14} {'ms / call':>12}")
    for k, (rate, ms) in rows.items():
        print(f"{k:<30} {rate:>14,.0f} {ms:>12.2f}")
    share = rows["PPO iteration"][0] / rows["physics+depth"][0] if "PPO iteration" in rows else None
    if share is not None:
        print(f"PPO iteration at {100 * share:.1f}% of the physics + depth ceiling")
    print(json.dumps({
        "task": env_cfg.task, "num_envs": n, "device": name, "policy": train_cfg.policy,
        "shared_trunk": train_cfg.shared_trunk, "mixed_precision": train_cfg.mixed_precision,
        "model": to_dict(train_cfg.model), "torch_peak_gib": None if peak_gib is None else round(peak_gib, 2),
        **{_KEYS[k]: round(v[0], 1) for k, v in rows.items()},
        "ms_per_call": {k: round(v[1], 3) for k, v in rows.items()},
        "ppo_iteration_share_of_physics_depth": None if share is None else round(share, 4),
    }))


def count_ops(env_cfg, train_cfg) -> None:
    """``--count_ops``: the torch ops of one env step without and with a reset, by part, and of one rollout step of
    the training loop (the policy's act, the env step, the storage and the logger; loco_warp/op_count.py), as
    tables and one JSON line."""
    from ..op_count import format_op_counts, graph_step_op_counts, rollout_op_counts, step_op_counts

    env_cfg.cuda_graph_step = False  # the ops the eager step launches (a replayed graph launches none)
    env = make_env(env_cfg)
    counts = step_op_counts(env)
    print(f"\n{env_cfg.task} | {env.num_envs} envs | {env.device} | top-level torch ops of one env step")
    print(format_op_counts(counts))
    runner, _ = make_runner(env, train_cfg, log_dir=None)
    rollout = rollout_op_counts(runner)
    ended = " (an episode ended: it holds a reset)" if rollout["episode_ended"] else " (no episode ends)"
    print(f"\npolicy {train_cfg.policy} | top-level torch ops of one rollout step{ended}")
    for part, ops in rollout["parts"].items():
        print(f"{part:<28} {ops:>9}")
    print(f"{'total':<28} {rollout['total']:>9}")
    print(f"{'host-to-device copies':<28} {rollout['host_copies']:>9}")
    graph = None
    if env.sync_free_resets:  # the step graph needs the sync-free step
        graph = graph_step_op_counts(env)
        print("\nthe step through the step graph (env.cuda_graph_step) | top-level torch ops by phase")
        for name, graphed in env.STEP_PHASES:
            print(f"{name + (' (graphed)' if graphed else ' (eager)'):<28} {graph['phases'][name]:>9}")
        print(f"{'step graph (own)':<28} {graph['own']:>9}")
        print(f"launched a step on CUDA: {graph['launched']} torch ops and {sum(g for _, g in env.STEP_PHASES)} "
              f"graph replays ({graph['graphed'] + graph['graph_copies']} ops captured, write-backs included)")
    print(json.dumps({"task": env_cfg.task, "num_envs": env.num_envs, "device": env.device, "op_counts": counts,
                      "policy": train_cfg.policy, "rollout_op_counts": rollout, "graph_step_op_counts": graph}))


def time_parts(env_cfg, train_cfg, args) -> None:
    """``--time_parts``: where a training iteration's time goes, every part synchronised
    (loco_warp/part_timing.py), with a log folder as train.py has one; with ``--profile`` also torch's profiler
    over one plain iteration (the top kernels by GPU time on a GPU, by host time on the CPU)."""
    import contextlib
    import io
    import tempfile

    from ..part_timing import format_parts
    from ..part_timing import time_parts as run_parts

    env_cfg.cuda_graph_step = False  # the parts are timed eagerly: a synchronisation cannot run inside a capture
    env = make_env(env_cfg)
    dev = env.device
    name = torch.cuda.get_device_name(torch.device(dev)) if dev.startswith("cuda") else "cpu"
    with tempfile.TemporaryDirectory() as log_dir:
        with contextlib.redirect_stdout(io.StringIO()):
            runner, _ = make_runner(env, train_cfg, log_dir=log_dir)
        print(f"timing the parts of {args.iterations} PPO iteration(s) after 1 warm-up...", flush=True)
        with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl's per-iteration console log
            result = run_parts(runner, iterations=args.iterations)
        if args.profile:
            from torch.profiler import ProfilerActivity, profile

            acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.startswith("cuda") else [])
            with profile(activities=acts) as prof, contextlib.redirect_stdout(io.StringIO()):
                runner.learn(1)
                _sync(dev)
            key = "self_cuda_time_total" if dev.startswith("cuda") else "self_cpu_time_total"
            print(prof.key_averages().table(sort_by=key, row_limit=30, max_name_column_width=70))
    print(f"\n{env_cfg.task} | {env.num_envs} envs | {name} | policy {train_cfg.policy} | "
          f"{args.iterations} iteration(s), every part synchronised")
    print(format_parts(result))
    result.update(task=env_cfg.task, num_envs=env.num_envs, device=name, policy=train_cfg.policy)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    print(json.dumps(result))


def ppo_only(env_cfg, train_cfg, args, ranks) -> None:
    """Time ``args.iterations`` PPO iterations (after one warm-up) and print one JSON line: env-steps/s of this
    process and, for a torchrun rank, of all ranks together (every rank waits for the slowest at the gradient
    all-reduce, so rank 0's wall-clock is the run's)."""
    env = make_env(env_cfg)
    dev, n = env.device, env.num_envs
    runner, _ = make_runner(env, train_cfg, log_dir=None)
    world = 1 if ranks is None else ranks.world_size
    runner.learn(1)  # warm-up: graph capture, allocator, first collectives
    _sync(dev)
    _wait_for_peers(os.environ.get(BARRIER_ENV))
    t0 = time.perf_counter()
    runner.learn(args.iterations)
    _sync(dev)
    it_s = (time.perf_counter() - t0) / args.iterations
    per_rank = n * train_cfg.num_steps_per_env / it_s
    name = torch.cuda.get_device_name(torch.device(dev)) if dev.startswith("cuda") else "cpu"
    print(json.dumps({"task": env_cfg.task, "policy": train_cfg.policy, "device": name, "num_envs_per_rank": n,
                      "world_size": world, "iteration_s": round(it_s, 4),
                      "env_steps_per_s_per_rank": round(per_rank, 1),
                      "env_steps_per_s": round(per_rank * world, 1)}), flush=True)


def compare(args) -> None:
    """``--compare`` / ``--lever``: the PPO iteration of every lever, in one process on one device."""
    if args.ranks is not None or args.distributed:
        raise UserError("--compare runs in one process; drop --ranks / --distributed")
    levers = parse_levers(args.compare, args.lever)
    try:
        device = resolve_device(args.device)
    except ValueError as e:
        raise UserError(str(e)) from None
    args.device = device
    args.num_envs = args.num_envs or (8 if device == "cpu" else 1024)
    iterations = args.iterations or (1 if device == "cpu" else 4)
    print(f"compare: {args.task}, {args.num_envs} envs, policy {args.policy}, {iterations} timed PPO "
          f"iteration(s) per lever on {device}: {', '.join(lv.name for lv in levers)}", flush=True)
    result = compare_levers(args, levers, build_configs, make_env, make_runner, iterations, device,
                            log=lambda line: print(line, flush=True))
    result.update(task=args.task, timed_iterations=iterations)
    print(f"\n{args.task} | {result['num_envs']} envs | {result['device']} | policy {result['policy']} | "
          f"{iterations} timed iteration(s) per lever, interleaved\n")
    print(format_table(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    if result["failed"] or not result["levers"]:
        raise TrainingError(f"lever(s) {', '.join(result['failed']) or 'none'} failed"
                            + ("" if result["levers"] else "; nothing was timed"))


BARRIER_ENV = "LOCO_BENCH_BARRIER"
"""``DIR:K``: a ``--ppo_only`` process started by ``--concurrent`` waits after its warm-up until K processes have
written their mark into DIR, so the K timed spans start together."""


def _wait_for_peers(barrier: str | None, timeout_s: float = 900.0) -> None:
    if not barrier:
        return
    folder, k = barrier.rsplit(":", 1)
    open(os.path.join(folder, f"ready.{os.getpid()}"), "w").close()
    t0 = time.perf_counter()
    while len([f for f in os.listdir(folder) if f.startswith("ready.")]) < int(k):
        if time.perf_counter() - t0 > timeout_s:
            raise TrainingError(f"--concurrent: the other processes were not ready after {timeout_s:.0f} s")
        time.sleep(0.05)


def concurrent(args) -> None:
    """``--concurrent``: K ``--ppo_only`` processes on one device at once, for each K; env-steps/s in all."""
    import subprocess
    import tempfile

    try:
        counts = sorted({int(k) for k in args.concurrent.split(",")})
    except ValueError:
        raise UserError(f"--concurrent expects comma-separated process counts, e.g. 1,2,4, got "
                        f"'{args.concurrent}'") from None
    if not counts or counts[0] < 1:
        raise UserError(f"--concurrent counts must be >= 1, got '{args.concurrent}'")
    if args.ranks is not None or args.distributed or args.compare is not None:
        raise UserError("--concurrent runs whole trainings side by side; drop --ranks / --distributed / --compare")
    common = [sys.executable, os.path.abspath(sys.argv[0]), *_ppo_only_args(args, with_seed=False)]
    seed = args.seed if args.seed is not None else 0
    rows = []
    for k in counts:
        print(f"timing {k} process(es) side by side...", flush=True)
        with tempfile.TemporaryDirectory() as folder:
            env = {**os.environ, BARRIER_ENV: f"{folder}:{k}"}
            procs = [subprocess.Popen([*common, "--seed", str(seed + i)], stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True, env=env) for i in range(k)]
            outs = [p.communicate() for p in procs]
        results = []
        for p, (out, err) in zip(procs, outs, strict=True):
            lines = [ln for ln in out.splitlines() if ln.startswith("{")]
            if p.returncode != 0 or not lines:
                raise UserError(f"a {k}-process benchmark failed (exit {p.returncode}): {_root_cause(err)}")
            results.append(json.loads(lines[-1]))
        rows.append({"processes": k, "device": results[0]["device"], "num_envs": results[0]["num_envs_per_rank"],
                     "iteration_s_each": [r["iteration_s"] for r in results],
                     "env_steps_per_s": round(sum(r["env_steps_per_s"] for r in results), 1)})
    base = rows[0]["env_steps_per_s"] / rows[0]["processes"]
    print(f"\n{args.task} | {rows[0]['num_envs']} envs per process | {rows[0]['device']} | policy {args.policy} | "
          f"the processes share one device")
    print(f"{'processes':>9} {'s / iteration, each':>28} {'env-steps/s in all':>19} {'vs one alone':>13}")
    for r in rows:
        r["vs_one"] = round(r["env_steps_per_s"] / base, 3)
        each = ", ".join(f"{t:.2f}" for t in r["iteration_s_each"])
        print(f"{r['processes']:>9} {each:>28} {r['env_steps_per_s']:>19,.0f} {r['vs_one']:>12.2f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"task": args.task, "policy": args.policy, "concurrent": rows}, f, indent=2)
    print(json.dumps({"concurrent": rows}))


def _ppo_only_args(args, with_seed: bool) -> list[str]:
    """The flags of a ``--ppo_only`` child process that times what ``args`` asks for (``--seed`` only if asked)."""
    out = ["--task", args.task, "--policy", args.policy, "--ppo_only"]
    flags = [("--num_envs", args.num_envs), ("--device", args.device), ("--iterations", args.iterations)]
    if with_seed:
        flags.append(("--seed", args.seed))
    for flag, value in flags:
        if value is not None:
            out += [flag, str(value)]
    for a in args.set or []:
        out += ["--set", a]
    return out


def _root_cause(stderr: str) -> str:
    """The line of a failed run's stderr that says why: for torchrun, the ranks' last words before its own failure
    report (a ``=====`` box naming signals and pids), else the last non-empty line."""
    lines = stderr.splitlines()
    report = next((i for i, ln in enumerate(lines) if "ChildFailedError" in ln), len(lines))
    lines = [ln.strip() for ln in lines[:report]
             if ln.strip() and not ln.startswith((" ", "Traceback", "W1", "E1", "I1"))]  # torchrun's log lines
    return lines[-1] if lines else "(no output)"


def scaling(args) -> None:
    """``--ranks``: the PPO iteration with 1 process, then under torchrun for each K, in this one call."""
    import subprocess

    try:
        counts = sorted({int(k) for k in args.ranks.split(",")})
    except ValueError:
        raise UserError(f"--ranks expects comma-separated process counts, e.g. 1,2,4, got '{args.ranks}'") from None
    if not counts or counts[0] < 1:
        raise UserError(f"--ranks counts must be >= 1, got '{args.ranks}'")
    if args.device != "cpu":
        have = torch.cuda.device_count()
        if counts[-1] > have:
            raise UserError(f"--ranks {args.ranks} needs {counts[-1]} GPUs, this host shows {have}")
    counts = sorted({1, *counts})
    script = os.path.abspath(sys.argv[0])  # scripts/benchmark.py, re-run per process count
    common = _ppo_only_args(args, with_seed=True)
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    results = []
    for k in counts:
        cmd = ([sys.executable, script, *common] if k == 1 else
               [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(k), script,
                *common, "--distributed"])
        print(f"timing the PPO iteration with {k} process(es)...", flush=True)
        r = subprocess.run(cmd, capture_output=True, text=True, env=env)
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        if r.returncode != 0 or not lines:
            tail = _root_cause(r.stderr)
            raise UserError(f"the {k}-process benchmark failed (exit {r.returncode}): {tail}")
        results.append(json.loads(lines[-1]))
    base = results[0]["env_steps_per_s"]
    print(f"\n{args.task} | {results[0]['num_envs_per_rank']} envs per process | {results[0]['device']} | "
          f"policy {args.policy}")
    print(f"{'processes':>9} {'s / iteration':>14} {'env-steps/s per process':>24} {'env-steps/s in all':>19} "
          f"{'speed-up':>9} {'efficiency':>11}")
    for r in results:
        w = r["world_size"]
        r["speedup"] = round(r["env_steps_per_s"] / base, 3)
        r["efficiency"] = round(r["speedup"] / w, 3)
        print(f"{w:>9} {r['iteration_s']:>14.3f} {r['env_steps_per_s_per_rank']:>24,.0f} "
              f"{r['env_steps_per_s']:>19,.0f} {r['speedup']:>8.2f}x {100 * r['efficiency']:>10.1f}%")
    print(json.dumps({"scaling": results}))
