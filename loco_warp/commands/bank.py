"""Banking a training run's progress in the repository (scripts/bank.py), so that it outlives the machine that
trained it: the newest checkpoint, the run's config, every segment's config and event files, and a record of
which iterations ran where (:func:`bank_run`)."""

from __future__ import annotations

import glob
import json
import os
import shutil

from ..checkpoints import checkpoint_iteration, load_checkpoint, resolve_checkpoint
from ..errors import UserError


def _segment_files(run_dir: str) -> tuple[str, list[str]]:
    cfg = os.path.join(run_dir, "config.json")
    if not os.path.isfile(cfg):
        raise UserError(f"'{run_dir}' has no config.json")
    events = sorted(glob.glob(os.path.join(run_dir, "events.out.tfevents*")))
    return cfg, events


def _load_record(bank: str) -> list[dict]:
    path = os.path.join(bank, "record.json")
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        return json.load(f)


def _write_record(bank: str, record: list[dict]) -> None:
    tmp = os.path.join(bank, "record.json.tmp")
    with open(tmp, "w") as f:
        json.dump(record, f, indent=2)
    os.replace(tmp, os.path.join(bank, "record.json"))
    lines = ["# Banked run", "", "| segment | where | envs | iterations | env-steps | wall-clock |",
             "|---|---|---:|---|---:|---:|"]
    total_steps = total_updates = 0
    for i, r in enumerate(record):
        n = _updates(r, first=i == 0)
        steps = n * r["num_envs"] * r["num_steps_per_env"]
        total_steps += steps
        total_updates += n
        lines.append(f"| {r['segment']} | {r['where']} | {r['num_envs']} | {r['iteration_from']} -> "
                     f"{r['iteration_to']} ({n}) | {steps:,} | {r['wall_clock_s'] / 60:.1f} min |")
    if record and record[-1].get("release"):
        lines += ["", "The banked checkpoint holds the weights only (`--release`): a resume starts a fresh optimizer."]
    lines += ["", "Iterations are checkpoint numbers, with the PPO updates each segment ran in brackets: a fresh run's "
              "model_N.pt has run N + 1 (0 ... N), a resumed one goes on at the next.", "",
              f"In all: {total_updates} PPO iterations, {total_steps:,} env-steps.", ""]
    with open(os.path.join(bank, "RECORD.md"), "w") as f:
        f.write("\n".join(lines))


def _updates(entry: dict, first: bool) -> int:
    """PPO updates a segment ran: a fresh run's ``model_N.pt`` holds iterations 0 ... N, a resumed run starts
    after its parent's checkpoint iteration (rsl-rl's ``learn``). Entries banked before ``updates`` was
    recorded: the first segment from iteration 0 is taken as fresh."""
    if "updates" in entry:
        return int(entry["updates"])
    fresh = first and entry["iteration_from"] == 0
    return entry["iteration_to"] - entry["iteration_from"] + int(fresh)


OPTIMIZER_KEY = "optimizer_state_dict"
"""The checkpoint entry ``--release`` leaves out (rsl-rl's optimizer state)."""


def bank_run(source: str, bank: str, where: str, release: bool = False) -> str:
    """File ``source`` (run folder or checkpoint) into ``bank``; returns the banked checkpoint's path. With
    ``release`` the banked file holds the weights only (no optimizer state)."""
    import torch

    ckpt_path = resolve_checkpoint(source)
    run_dir = source if os.path.isdir(source) else os.path.dirname(os.path.abspath(source))
    cfg_path, events = _segment_files(run_dir)
    ckpt = load_checkpoint(ckpt_path)  # refuses a truncated or corrupt file before anything is replaced
    it = int(ckpt.get("iter", checkpoint_iteration(ckpt_path)))
    with open(cfg_path) as f:
        cfg = json.load(f)
    os.makedirs(bank, exist_ok=True)
    record = _load_record(bank)
    segment = os.path.basename(os.path.normpath(run_dir))
    if segment == os.path.basename(os.path.normpath(bank)):
        raise UserError(f"run folder '{run_dir}' has the bank's own name; rename it first")
    resumed = cfg.get("resumed_from") if isinstance(cfg.get("resumed_from"), dict) else None
    earlier = [r for r in record if r["segment"] != segment]
    if resumed and earlier and resumed.get("run") not in {r["segment"] for r in earlier}:
        if resumed.get("run") == os.path.basename(os.path.normpath(bank)):
            resumed["run"] = earlier[-1]["segment"]  # resumed from the bank: its parent is the bank's newest segment
        else:  # resumed from a run banked under another name: the segment that ends where this one starts
            ends = [r["segment"] for r in earlier if r["iteration_to"] == int(resumed.get("iteration", -1))]
            if ends:
                resumed["run"] = ends[-1]
    if resumed and resumed.get("checkpoint"):
        resumed["checkpoint"] = os.path.basename(str(resumed["checkpoint"]))  # no machine's paths in the bank
    seg_dir = os.path.join(bank, "runs", segment)
    if os.path.isdir(seg_dir):
        shutil.rmtree(seg_dir)
    os.makedirs(seg_dir)
    with open(os.path.join(seg_dir, "config.json"), "w") as f:
        json.dump(cfg, f, indent=2)
    for e in events:
        shutil.copy2(e, seg_dir)
    # The new checkpoint lands under a temporary name, then replaces the old ones: never no checkpoint.
    dest = os.path.join(bank, f"model_{it}.pt")
    tmp = dest + ".tmp"
    if release:
        torch.save({k: v for k, v in ckpt.items() if k != OPTIMIZER_KEY}, tmp)
    else:
        shutil.copy2(ckpt_path, tmp)
    os.replace(tmp, dest)
    for old in glob.glob(os.path.join(bank, "model_*.pt")):
        if os.path.abspath(old) != os.path.abspath(dest):
            os.remove(old)
    with open(os.path.join(bank, "config.json"), "w") as f:
        json.dump(cfg, f, indent=2)
    start = int(resumed.get("iteration", 0)) if resumed else 0
    wall = float(ckpt.get("infos", {}).get("wall_clock_s", 0.0) or 0.0) if isinstance(ckpt.get("infos"), dict) else 0.0
    parent_wall = float(resumed.get("wall_clock_s", 0.0)) if resumed else 0.0
    ranks = int((cfg.get("distributed") or {}).get("world_size", 1))  # env.num_envs is per rank
    entry = {"segment": segment, "where": where, "num_envs": int(cfg["env"]["num_envs"]) * ranks,
             "num_steps_per_env": int(cfg["rsl_rl"]["num_steps_per_env"]),
             "iteration_from": start, "iteration_to": it, "updates": it - start + (0 if resumed else 1),
             "wall_clock_s": max(0.0, wall - parent_wall), "release": bool(release)}
    _write_record(bank, [*earlier, entry])
    return dest


def run(args) -> None:
    """scripts/bank.py: bank ``args.source`` into ``--into`` and say where the checkpoint went."""
    print(f"banked {bank_run(args.source, args.into, args.where, release=args.release)}")
