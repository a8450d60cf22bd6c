"""Training runs as their tensorboard logs tell them (scripts/plot.py): finding the run folders, reading their
learning curves against env-steps and wall-clock, joining resumed runs to their parents, grouping seeds.

The curves are the scalars rsl-rl's logger writes per iteration: ``Episode/<key>`` of the env's
``extras["log"]``, and rsl-rl's own episode length (over its last 100 finished episodes: the env's logged length
also counts the random start offsets of the first episodes).
"""

from __future__ import annotations

import glob
import json
import os
from collections.abc import Sequence

import numpy as np

CURVES = {
    "Episode/return": "mean episode return",
    "Episode/distance": "mean distance [m]",
    "Training/mean_episode_length": "mean episode length [steps]",
    "Episode/term_fall": "fall rate",
}
"""The tensorboard tags a run is read for -> their panel title in the learning-curve figures."""


def _is_run(path: str) -> bool:
    return bool(glob.glob(os.path.join(path, "events.out.tfevents*")))


def find_runs(paths: Sequence[str]) -> list[str]:
    """Run folders (holding tensorboard event files) named by ``paths`` or found below them, in order; symlinked
    folders are followed (a folder of links to the runs of a comparison works like one holding the runs)."""
    runs: list[str] = []
    for p in paths:
        if not os.path.isdir(p):
            raise ValueError(f"'{p}' is not a folder")
        found = [p] if _is_run(p) else sorted(d for d, _, _ in os.walk(p, followlinks=True) if _is_run(d))
        if not found:
            raise ValueError(f"no tensorboard run (events.out.tfevents*) in or below '{p}'")
        runs += [os.path.normpath(r) for r in found if os.path.normpath(r) not in runs]
    return runs


def read_run(run_dir: str) -> dict:
    """A run's learning curves: ``{"task", "policy", "name", "bank", "curves": {tag: (env_steps, seconds,
    values)}}`` (``bank``: :func:`bank_of`).

    The x axes: env-steps = (iteration + 1) * num_envs * num_steps_per_env (* world_size for a distributed run;
    from ``config.json``; a resumed run
    counts from its parent's iterations), seconds = wall-clock since this run's tensorboard writer started, plus,
    for a resumed run, the training wall-clock its checkpoint carried (``config.json``'s ``resumed_from``).
    """
    from tensorboard.backend.event_processing.event_accumulator import SCALARS, EventAccumulator

    cfg_path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(cfg_path):
        raise ValueError(f"run '{run_dir}' has no config.json (needed for the env-steps axis)")
    with open(cfg_path) as f:
        cfg = json.load(f)
    try:
        per_iteration = (int(cfg["env"]["num_envs"]) * int(cfg["rsl_rl"]["num_steps_per_env"])
                         * int((cfg.get("distributed") or {}).get("world_size", 1)))
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"'{cfg_path}' lacks env.num_envs or rsl_rl.num_steps_per_env") from None
    acc = EventAccumulator(run_dir, size_guidance={SCALARS: 0})  # 0: keep every point
    acc.Reload()
    try:
        start = acc.FirstEventTimestamp()
    except ValueError:
        start = None
    tags = set(acc.Tags().get("scalars", []))
    resumed = cfg.get("resumed_from") if isinstance(cfg.get("resumed_from"), dict) else None
    offset = float(resumed.get("wall_clock_s", 0.0)) if resumed else 0.0
    curves = {}
    for tag in CURVES:
        if tag not in tags:
            continue
        events = acc.Scalars(tag)
        t0 = start if start is not None else events[0].wall_time
        steps = np.array([(e.step + 1) * per_iteration for e in events], dtype=np.float64)
        secs = np.array([e.wall_time - t0 + offset for e in events], dtype=np.float64)
        vals = np.array([e.value for e in events], dtype=np.float64)
        order = np.argsort(steps, kind="stable")
        curves[tag] = (steps[order], secs[order], vals[order])
    return {"dir": run_dir, "task": cfg.get("task", "?"), "policy": cfg.get("policy", "?"),
            "name": os.path.basename(os.path.normpath(run_dir)), "bank": bank_of(run_dir), "curves": curves,
            "resumed_from": resumed, "per_iteration": per_iteration}


def bank_of(run_dir: str) -> str | None:
    """The name of the bank (``bank.py``'s folder: ``record.json`` and ``runs/<segment>/``) that holds the segment
    ``run_dir``, None for a run outside a bank."""
    runs_dir = os.path.dirname(os.path.abspath(os.path.normpath(run_dir)))
    bank = os.path.dirname(runs_dir)
    if os.path.basename(runs_dir) == "runs" and os.path.isfile(os.path.join(bank, "record.json")):
        return os.path.basename(bank)
    return None


def chain_runs(runs: Sequence[dict]) -> list[dict]:
    """Join each resumed run to the run it resumed from (``resumed_from["run"]`` = that run's folder name) when
    both are given, so a training continued over several sessions is one curve: the parent's points up to the
    resumed iteration, then the child's. Runs without a given parent are returned as they are, in order."""
    by_name = {r["name"]: r for r in runs}
    parent_of = {r["name"]: r["resumed_from"]["run"] for r in runs
                 if r.get("resumed_from") and r["resumed_from"].get("run") in by_name
                 and r["resumed_from"]["run"] != r["name"]}
    out = []
    for r in runs:
        if r["name"] in parent_of:
            continue  # drawn as part of its root's chain
        chain, tip, seen = r, r["name"], {r["name"]}  # tip: the newest segment joined so far
        while True:
            kids = [k for k, p in parent_of.items() if p == tip and k not in seen]
            if not kids:
                break
            kid = by_name[kids[0]]
            seen.add(kid["name"])
            tip = kid["name"]
            cut = (int(kid["resumed_from"].get("iteration", 0)) + 1) * kid["per_iteration"]
            curves = {}
            for tag in set(chain["curves"]) | set(kid["curves"]):
                parts = []
                if tag in chain["curves"]:  # the parent up to the resumed iteration...
                    x, t, v = chain["curves"][tag]
                    parts.append((x[x <= cut], t[x <= cut], v[x <= cut]))
                if tag in kid["curves"]:  # ...then the resumed run
                    x, t, v = kid["curves"][tag]
                    parts.append((x[x > cut], t[x > cut], v[x > cut]))
                curves[tag] = tuple(np.concatenate([p[i] for p in parts]) for i in range(3))
            chain = {**chain, "curves": curves, "chained": chain.get("chained", [chain["name"]]) + [kid["name"]]}
        out.append(chain)
    return out


def group_runs(runs: Sequence[dict], by: str = "policy") -> dict[str, list[dict]]:
    """``by="policy"``: runs of one task and policy form a group (seeds, drawn as mean +- std); ``"run"``: one
    group per run, named by its bank and first segment for a banked run (``bank: segment``)."""
    groups: dict[str, list[dict]] = {}
    for r in runs:
        name = f"{r['bank']}: {r['name']}" if r.get("bank") else r["name"]
        key = f"{r['policy']} on {r['task']}" if by == "policy" else f"{name} ({r['policy']} on {r['task']})"
        groups.setdefault(key, []).append(r)
    return groups
