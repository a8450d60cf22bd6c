"""Soak runs (scripts/soak.py): training as train.py does (:func:`~loco_warp.commands.train.start_training`) with
poisoned envs injected, a health row per iteration in ``<log_dir>/soak.csv``, every checkpoint read back right
after it is written, and the summary of a soak run (docs/reliability.md, "Soak")."""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time

from ..checkpoints import CheckpointError, check_state_dict, list_checkpoints, read_checkpoint
from ..errors import UserError

CSV_NAME = "soak.csv"
END_NAME = "soak_end.json"
COLUMNS = [
    "iteration",  # rsl-rl's learning iteration
    "wall_time",  # unix time [s] when the iteration's update finished
    "iteration_s",  # since the previous row (its logging and checkpoint included), or since learn() started [s]
    "rss_mb",  # VmRSS of /proc/self/status [MiB]
    "open_fds",  # entries of /proc/self/fd
    "nan_resets",  # envs reset as bad (NaN/Inf/huge state or overflow) during this iteration
    "nan_resets_total",
    "faults_total",  # state + depth + overflow faults injected so far
    "checkpoints_on_disk",  # model_*.pt in the run folder (this iteration's own checkpoint comes after the row)
    "state_faults_total",
    "depth_faults_total",
    "overflow_faults_total",
    "checkpoints_written",  # so far, by this process
    "checkpoint_failures",  # written checkpoints that did not read back, so far
    "mean_return",  # rsl-rl's mean episode return (last 100 episodes, up to the previous iteration); "" if none yet
]


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def check_checkpoint(path: str, runner=None) -> str | None:
    """None if ``path`` reads back with weights only, holds finite weights and (given ``runner``) fits its models;
    else what is wrong, in one line."""
    import torch

    try:
        ckpt = read_checkpoint(path)
        if runner is not None:
            check_state_dict(path, "actor", ckpt["actor_state_dict"], runner.alg.get_policy())
            check_state_dict(path, "critic", ckpt["critic_state_dict"], runner.alg._raw_critic)
    except (CheckpointError, UserError) as e:
        return str(e)
    for part in ("actor_state_dict", "critic_state_dict"):
        bad = [k for k, v in ckpt[part].items()
               if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all())]
        if bad:
            return f"checkpoint '{path}' holds non-finite values in {part} ({bad[0]})"
    return None


class SoakLog:
    """Iteration callback (rsl-rl's ``OnPolicyRunner.iteration_callbacks``) that appends one :data:`COLUMNS` row
    to ``<log_dir>/soak.csv``, and a wrapper of ``runner.save`` that reads each checkpoint back."""

    def __init__(self, runner, log_dir: str):
        self.runner, self.env, self.log_dir = runner, runner.env, log_dir
        self.path = os.path.join(log_dir, CSV_NAME)
        self.t_prev = time.time()
        self.nan_prev = int(self.env.nan_resets_total)
        self.written = self.failures = 0
        with open(self.path, "w", newline="") as f:
            csv.writer(f).writerow(COLUMNS)
        runner.iteration_callbacks.append(self)
        self._save = runner.save
        runner.save = self.save  # learn() calls self.save(...): the instance attribute wins

    def start(self) -> None:
        self.t_prev = time.time()

    def save(self, path: str, infos: dict | None = None) -> None:
        self._save(path, infos)
        self.written += 1
        problem = check_checkpoint(path, self.runner)
        if problem is not None:
            self.failures += 1
            print(f"soak: checkpoint check failed: {problem}", file=sys.stderr, flush=True)

    def __call__(self, runner, it: int, loss_dict: dict, stats_dict: dict) -> None:
        now = time.time()
        env, inj = self.env, self.env.faults
        nan_total = int(env.nan_resets_total)
        state, depth, overflow = int(inj.state_total), int(inj.depth_total), int(inj.overflow_total)
        rewards = runner.logger.step_buffers.get("Training/mean_reward")
        mean_return = f"{sum(rewards) / len(rewards):.4f}" if rewards else ""
        fds = open_fds()  # before the CSV file is opened
        row = [it, f"{now:.3f}", f"{now - self.t_prev:.3f}", f"{rss_mb():.1f}", fds, nan_total - self.nan_prev,
               nan_total, state + depth + overflow, len(list_checkpoints(self.log_dir)), state, depth, overflow,
               self.written, self.failures, mean_return]
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow(row)
        self.t_prev, self.nan_prev = now, nan_total


def write_end(log_dir: str, status: str, message: str = "") -> None:
    with open(os.path.join(log_dir, END_NAME), "w") as f:
        json.dump({"status": status, "message": message, "wall_time": time.time()}, f)


def train(args) -> None:
    """Train as train.py does (:func:`~loco_warp.commands.train.start_training`), with the faults of the flags
    and the health log; ``soak_end.json`` says how the run ended."""
    import torch

    from .train import start_training

    torch.set_num_threads(args.threads)
    if os.path.exists(os.path.join(args.log_dir, CSV_NAME)):
        raise UserError(f"log dir '{args.log_dir}' already holds a {CSV_NAME}; pick another --log_dir")
    faults = [f"env.faults.state_fraction={args.state_fraction}", f"env.faults.depth_fraction={args.depth_fraction}"]
    args.set = faults + list(args.set)  # the user's --set comes later and wins
    run = start_training(args)
    runner, log_dir, f = run.runner, run.log_dir, run.env_cfg.faults
    soak = SoakLog(runner, log_dir)
    print(f"soak: task {run.spec.name} | {run.env.num_envs} envs on {run.env.device} | policy {run.train_cfg.policy} | "
          f"{torch.get_num_threads()} torch thread(s) | faults state {f.state_fraction} depth {f.depth_fraction} "
          f"overflow {f.overflow_fraction} ({f.kind}) | logs {log_dir} | pid {os.getpid()}", flush=True)
    write_end(log_dir, "running")
    soak.start()
    try:
        runner.learn(run.train_cfg.max_iterations, init_at_random_ep_len=run.train_cfg.init_at_random_ep_len)
    except BaseException as e:
        write_end(log_dir, "stopped", f"{type(e).__name__}: {' '.join(str(e).split())}"[:2000])
        raise
    write_end(log_dir, "finished")


# --- report --------------------------------------------------------------------------------------------------
def slope(xs: list[float], ys: list[float]) -> float | None:
    """Least-squares slope of ys over xs; None for fewer than 2 distinct xs."""
    n = len(xs)
    if n < 2:
        return None
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    if sxx == 0:
        return None
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx


def read_rows(run_dir: str) -> list[dict]:
    path = os.path.join(run_dir, CSV_NAME)
    if not os.path.isfile(path):
        raise UserError(f"'{run_dir}' holds no {CSV_NAME} (not a soak run folder?)")
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("iteration")]
    if not rows:
        raise UserError(f"'{path}' has no iteration rows yet")
    return rows


def report(run_dir: str) -> list[str]:
    """The summary lines of the soak run in ``run_dir``."""
    rows = read_rows(run_dir)
    num = {k: [float(r[k]) for r in rows] for k in COLUMNS if k != "mean_return"}
    it, n = num["iteration"], len(rows)
    start = num["wall_time"][0] - num["iteration_s"][0]
    hours = (num["wall_time"][-1] - start) / 3600.0
    out = [f"run: {os.path.abspath(run_dir)}",
           f"duration: {hours:.2f} h, {n} iterations ({int(it[0])}..{int(it[-1])}), "
           f"mean {sum(num['iteration_s']) / n:.2f} s per iteration"]
    skip = 10 if n >= 12 else 0
    for key, unit, label in (("rss_mb", "MiB", "RSS"), ("open_fds", "fds", "open fds")):
        s = slope(it[skip:], num[key][skip:])
        growth = "n/a (fewer than 2 iterations)" if s is None else f"{100 * s:+.3f} {unit} per 100 iterations"
        out.append(f"{label}: {num[key][0]:.0f} -> {num[key][-1]:.0f} (max {max(num[key]):.0f}); growth {growth} "
                   f"(least squares, iterations after the first {skip})")
    state, depth, overflow = (int(num[k][-1]) for k in
                              ("state_faults_total", "depth_faults_total", "overflow_faults_total"))
    nan_total = int(num["nan_resets_total"][-1])
    unreset = max(0, state + overflow - nan_total)  # each state/overflow fault makes its env bad: reset, counted
    end_path = os.path.join(run_dir, END_NAME)
    end = {}
    if os.path.isfile(end_path):
        with open(end_path) as f:
            end = json.load(f)
    status = end.get("status", "unknown")
    if status == "running":
        age = time.time() - num["wall_time"][-1]
        status = f"running (or killed without a word: last row {age:.0f} s ago)"
    elif status == "stopped":
        status = f"stopped: {end.get('message', '')}"
    out.append(f"faults injected: {int(num['faults_total'][-1])} (joint state {state}, depth {depth}, overflow "
               f"{overflow}); NaN resets {nan_total} (max {int(max(num['nan_resets']))} in one iteration); "
               f"state/overflow faults without a reset: {unreset}")
    out.append(f"survived: {'yes' if unreset == 0 and not status.startswith('stopped') else 'NO'}; run {status}")
    k = max(1, n // 10)
    first, last = num["iteration_s"][:k], num["iteration_s"][-k:]
    a, b = sum(first) / k, sum(last) / k
    out.append(f"speed drift: {a:.2f} s per iteration (first {k}) -> {b:.2f} s (last {k}), "
               f"{100 * (b / a - 1) if a > 0 else math.nan:+.1f}%")
    ckpts = list_checkpoints(run_dir)
    bad = [p for p in ckpts if check_checkpoint(p) is not None]
    written, failed = int(num["checkpoints_written"][-1]), int(num["checkpoint_failures"][-1])
    out.append(f"checkpoints: {written} written before the last row, {failed} failed the read-back right after "
               f"writing; {len(ckpts)} on disk now, {len(ckpts) - len(bad)} load"
               + (f" (broken: {', '.join(os.path.basename(p) for p in bad)})" if bad else "")
               + f"; all load: {'yes' if not bad and failed == 0 else 'NO'}")
    return out


def run(args) -> None:
    """scripts/soak.py: ``--report DIR`` prints the summary of the soak run in DIR; otherwise a soak run into
    ``--log_dir`` (required)."""
    if args.report:
        print("\n".join(report(args.report)))
        return
    if not args.log_dir:
        raise UserError("--log_dir is required for a soak run")
    train(args)
