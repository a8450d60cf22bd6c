"""The LocoMamba paper's results tables from our evaluations, the paper's numbers beside ours
(``scripts/evaluate.py --table paper``).

* Table 2: trained and evaluated on ``thin_obstacle``.
* Table 3: trained on ``thin_obstacle``, evaluated zero-shot on ``dynamic_obstacle`` and ``thin_obstacle_rugged``.

Input: the ``runs`` entries of eval.json reports (scripts/evaluate.py; one checkpoint evaluated on one task each,
with every episode's values in ``per_episode``). Each checkpoint is scored with the paper's protocol
(:func:`loco_warp.evaluation.protocol_summary`: ``R`` runs of 3 episodes). Rows are policies (``policy`` of the
run, i.e. of its config.json), the checkpoints of one policy are its seeds, and a cell is mean +- std over the
seeds of each seed's mean over its runs (:func:`loco_warp.evaluation.protocol_over_seeds`); with one seed it is that
checkpoint's mean +- std over its runs. Runs trained on another task, or evaluated on a task outside the tables,
are left out. Missing values print as "—".
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence

import numpy as np

from .evaluation import DEFAULT_RUNS, EPISODES_PER_RUN, PROTOCOL_SELECTION, protocol_over_seeds, protocol_summary

TRAIN_TASK = "thin_obstacle"
"""The training task of every checkpoint the tables take."""

TABLES = (
    {"name": "Table 2", "tasks": ("thin_obstacle",),
     "title": "thin_obstacle (trained and evaluated on thin_obstacle)"},
    {"name": "Table 3", "tasks": ("dynamic_obstacle", "thin_obstacle_rugged"),
     "title": "zero-shot on dynamic_obstacle and thin_obstacle_rugged (trained on thin_obstacle)"},
)
"""The tables of ``--table paper``: name, the evaluation tasks (a column group each), title."""

TABLE_TASKS = tuple(t for table in TABLES for t in table["tasks"])

TABLE_METRICS = {"distance": "distance [m]", "collisions": "collisions"}
"""Metric -> column header; each is followed by the paper's value in the next column."""

POLICY_ORDER = ("mamba", "mamba_vision", "transformer", "concat", "proprio_mlp")
"""Row order; other policies follow in alphabetical order."""

PAPER_RESULTS: dict[str, dict] = {
    "mamba": {"row": "LocoMamba",
              "thin_obstacle": {"distance": (32.4, 5.2), "collisions": None},
              "dynamic_obstacle": {"distance": None, "collisions": None},
              "thin_obstacle_rugged": {"distance": None, "collisions": None}},
    "mamba_vision": {"row": None,
                     "thin_obstacle": {"distance": None, "collisions": None},
                     "dynamic_obstacle": {"distance": None, "collisions": None},
                     "thin_obstacle_rugged": {"distance": None, "collisions": None}},
    "transformer": {"row": "Transformer",
                    "thin_obstacle": {"distance": (24.9, None), "collisions": None},
                    "dynamic_obstacle": {"distance": None, "collisions": None},
                    "thin_obstacle_rugged": {"distance": None, "collisions": None}},
    "concat": {"row": None,
               "thin_obstacle": {"distance": None, "collisions": None},
               "dynamic_obstacle": {"distance": None, "collisions": None},
               "thin_obstacle_rugged": {"distance": None, "collisions": None}},
    "proprio_mlp": {"row": "Proprio-only",
                    "thin_obstacle": {"distance": (6.1, None), "collisions": None},
                    "dynamic_obstacle": {"distance": None, "collisions": None},
                    "thin_obstacle_rugged": {"distance": None, "collisions": None}},
}
"""The paper's numbers beside ours: LocoMamba paper (Wang and Tao, arXiv:2508.11849), Table 2/3.

Our policy name -> ``"row"`` (the paper's row name, None where not known here) and, per task of :data:`TABLES`,
metric -> ``(mean, std)`` as printed in the paper (std None where the paper's ± is not known here) or None where
the value is not known here. Only the values we know are filled in (Table 2 distances [m]); nothing is derived.
"""


# ---------------------------------------------------------------------------------------------------------------
def load_reports(paths: Sequence[str]) -> list[tuple[str, dict]]:
    """``(path, report)`` of eval.json files; a folder stands for its ``eval*.json`` files. Raises ValueError (one
    line) for a missing file or one that is not an evaluate.py report with per-episode values."""
    files: list[str] = []
    for p in paths:
        if os.path.isdir(p):
            found = sorted(os.path.join(p, f) for f in os.listdir(p) if f.startswith("eval") and f.endswith(".json"))
            if not found:
                raise ValueError(f"no eval*.json in '{p}'")
            files += found
        elif os.path.isfile(p):
            files.append(p)
        else:
            raise ValueError(f"'{p}' does not exist")
    out = []
    for f in files:
        try:
            with open(f) as fh:
                report = json.load(fh)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"'{f}' is not a JSON file ({type(e).__name__})") from None
        runs = report.get("runs") if isinstance(report, dict) else None
        if not isinstance(runs, list) or not all(isinstance(r, dict) and isinstance(r.get("per_episode"), dict)
                                                 for r in runs):
            raise ValueError(f"'{f}' is not an eval.json of scripts/evaluate.py (no runs with per_episode values)")
        out.append((f, report))
    return out


def _policy_key(policy: str) -> tuple:
    return (POLICY_ORDER.index(policy), "") if policy in POLICY_ORDER else (len(POLICY_ORDER), policy)


def _cell(summaries: list[dict], metric: str) -> dict:
    """One table cell: mean +- std over the seeds (their means over their runs) or, for one seed, over its runs."""
    with_value = [s for s in summaries if metric in s["stats"] and s["stats"][metric]["mean"] is not None]
    if len(summaries) == 1:
        st = summaries[0]["stats"].get(metric) or {"mean": None, "std": None, "n": 0}
        return {**st, "seeds": len(with_value), "std_over": "runs"}
    st = protocol_over_seeds(summaries).get(metric) or {"mean": None, "std": None, "n": 0}
    return {**st, "seeds": len(with_value), "std_over": "seeds"}


def paper_tables(runs: Sequence[dict], num_runs: int = DEFAULT_RUNS) -> dict:
    """The tables of :data:`TABLES` from eval.json ``runs`` entries (``task``, ``policy``, ``train_task``,
    ``checkpoint``, ``per_episode``; optional ``train_seed``, ``source``).

    Returns ``{"tables": [{"name", "title", "tasks", "rows": [{"policy", "paper_row", "checkpoints", "train_seeds",
    "cells": {task: {metric: {"mean", "std", "n", "seeds", "std_over"}}}, "paper": {task: {metric: [mean, std] |
    None}}}]}], "left_out": [run labels not in any table], "notes": [lines on checkpoints of one policy trained
    with one seed]}``; ``n`` counts runs (``std_over == "runs"``) or seeds.
    Raises ValueError when a checkpoint is given twice for one task, a run has too few episodes for ``num_runs``
    runs, or no run fits any table."""
    by_policy: dict[str, dict[str, list[dict]]] = {}
    seen: dict[tuple, str] = {}
    left_out = []
    for r in runs:
        label = f"{r.get('task')} | {r.get('policy')} | {r.get('run', r.get('checkpoint'))}"
        if r.get("train_task") != TRAIN_TASK or r.get("task") not in TABLE_TASKS:
            left_out.append(label)
            continue
        key = (r["task"], os.path.normpath(str(r["checkpoint"])))
        if key in seen:
            raise ValueError(f"checkpoint '{r['checkpoint']}' is evaluated on {r['task']} twice "
                             f"({seen[key]} and {r.get('source', '?')}); pass one evaluation of it")
        seen[key] = str(r.get("source", "?"))
        per = {k: np.asarray(v) for k, v in r["per_episode"].items()}
        try:
            summary = protocol_summary(per, num_runs)
        except ValueError as e:
            raise ValueError(f"{label} ({r.get('source', '?')}): {e}") from None
        summary.update(checkpoint=r["checkpoint"], train_seed=r.get("train_seed"))
        by_policy.setdefault(r["policy"], {}).setdefault(r["task"], []).append(summary)
    if not by_policy:
        raise ValueError(f"no evaluation of a checkpoint trained on {TRAIN_TASK} on {', '.join(TABLE_TASKS)} "
                         "among the inputs")
    notes = []
    for policy, per_task in by_policy.items():
        seeds = {}
        for s in (s for ss in per_task.values() for s in ss if s["train_seed"] is not None):
            seeds.setdefault(s["train_seed"], set()).add(s["checkpoint"])
        notes += [f"{policy}: {len(c)} checkpoints were trained with seed {seed}, yet count as seeds: "
                  f"{', '.join(sorted(map(str, c)))}" for seed, c in seeds.items() if len(c) > 1]
    tables = []
    for spec in TABLES:
        rows = []
        for policy in sorted(by_policy, key=_policy_key):
            per_task = by_policy[policy]
            if not any(t in per_task for t in spec["tasks"]):
                continue
            summaries = [s for t in spec["tasks"] for s in per_task.get(t, [])]
            checkpoints = list(dict.fromkeys(s["checkpoint"] for s in summaries))
            seeds = {s["checkpoint"]: s["train_seed"] for s in summaries}
            paper = PAPER_RESULTS.get(policy, {})
            rows.append({
                "policy": policy, "paper_row": paper.get("row"), "checkpoints": checkpoints,
                "train_seeds": [seeds[c] for c in checkpoints],
                "cells": {t: {m: _cell(per_task.get(t, []), m) if t in per_task else None for m in TABLE_METRICS}
                          for t in spec["tasks"]},
                "paper": {t: {m: (list(v) if (v := paper.get(t, {}).get(m)) is not None else None)
                              for m in TABLE_METRICS} for t in spec["tasks"]},
            })
        tables.append({**spec, "tasks": list(spec["tasks"]), "rows": rows})
    return {"tables": tables, "left_out": left_out, "notes": notes}


def _ours(cell: dict | None, row_seeds: int) -> str:
    if not cell or cell["mean"] is None:
        return "—"
    text = f"{cell['mean']:.2f} ± {cell['std']:.2f}"
    if cell["seeds"] != row_seeds:  # fewer of the row's checkpoints have a value here
        text += f" ({cell['seeds']} seed{'s' if cell['seeds'] != 1 else ''})"
    return text


def _paper(value) -> str:
    if value is None:
        return "—"
    mean, std = value
    return f"{mean:g}" if std is None else f"{mean:g} ± {std:g}"


def table_header(tasks: Sequence[str]) -> str:
    """The header line of a table over ``tasks`` (one column group per task; one task: no task prefix)."""
    cols = ["policy", "paper's row", "seeds"]
    for t in tasks:
        for header in TABLE_METRICS.values():
            cols += [header if len(tasks) == 1 else f"{t} {header}", "paper"]
    return "| " + " | ".join(cols) + " |"


def tables_markdown(result: dict, meta: dict) -> str:
    """Markdown of :func:`paper_tables`'s ``result``; ``meta`` gives ``runs`` and ``policy_output`` (how the
    policies acted, e.g. "deterministic policy": :func:`~loco_warp.evaluation.policy_output_label`)."""
    runs = f"{meta['runs']} run{'s' if meta['runs'] != 1 else ''}"
    out = [f"# The LocoMamba paper's Tables 2 and 3 with our checkpoints ({runs} of "
           f"{EPISODES_PER_RUN} episodes per checkpoint, {meta.get('policy_output', 'deterministic policy')})", "",
           f"Each checkpoint: the paper's protocol, R = {meta['runs']}: {PROTOCOL_SELECTION}. A policy's "
           "checkpoints are its seeds: mean ± std over the seeds of each seed's mean over its runs; with one seed, "
           "mean ± std over its runs. Collisions [control steps] over a run's episodes that met an obstacle. "
           "\"paper\": LocoMamba paper, Table 2/3; \"—\": no value (for the paper: not known here)."]
    for table in result["tables"]:
        out += ["", f"## {table['name']}: {table['title']}", ""]
        if not table["rows"]:
            out.append(f"(no checkpoint trained on {TRAIN_TASK} was evaluated on {', '.join(table['tasks'])})")
            continue
        n_cols = 3 + 2 * len(TABLE_METRICS) * len(table["tasks"])
        out += [table_header(table["tasks"]), "|---|---|" + "---:|" * (n_cols - 2)]
        for row in table["rows"]:
            cells = [row["policy"], row["paper_row"] or "—", str(len(row["checkpoints"]))]
            for t in table["tasks"]:
                for m in TABLE_METRICS:
                    cells += [_ours((row["cells"][t] or {}).get(m), len(row["checkpoints"])),
                              _paper(row["paper"][t][m])]
            out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"
