"""Learning curves from the tensorboard logs of training runs, as PNGs.

    python scripts/plot.py RUN [RUN ...] [--out DIR] [--group policy|run]

Each RUN is a run folder or a folder holding runs (e.g. logs/thin_obstacle). Writes three figures, each with four
panels (mean episode return, mean distance [m], mean episode length [steps], fall rate):
curves_env_steps.png against env-steps ((iteration + 1) x num_envs x num_steps_per_env),
curves_wall_clock.png against wall-clock since each run's start and curves_iterations.png against PPO
iterations (runs of different env counts side by side). With --group policy (default) runs of the same
task and policy (seeds) are drawn as their mean with a +- std band; --group run draws every run on its own.
A run resumed with train.py --checkpoint from another given run is drawn as that run's continuation (its
env-steps and training wall-clock go on from the checkpoint). --out defaults to the folder the runs have in
common; existing files are kept (curves_env_steps_1.png, ...).
"""

from __future__ import annotations

import argparse
import os

from loco_warp.cli import Parser, run_main, unique_paths
from loco_warp.errors import UserError
from loco_warp.plotting import PLOT_AXES, plot_curves
from loco_warp.runs import chain_runs, find_runs, group_runs, read_run


def main() -> None:
    p = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN", help="run folders or folders holding runs")
    p.add_argument("--out", default=None, metavar="DIR", help="where the PNGs go")
    p.add_argument("--group", choices=("policy", "run"), default="policy",
                   help="policy: mean +- std over the runs of one task and policy; run: one curve per run")
    args = p.parse_args()
    try:
        runs = chain_runs([read_run(r) for r in find_runs(args.runs)])
    except ValueError as e:
        raise UserError(str(e)) from None
    for r in runs:
        if len(r.get("chained", [])) > 1:
            print(f"{r['name']}: one curve of the resumed runs {' -> '.join(r['chained'])}")
    empty = [r["dir"] for r in runs if not r["curves"]]
    for d in empty:
        print(f"note: no episode statistics logged yet in {d}")
    if len(empty) == len(runs):
        raise UserError("none of the runs has logged episode statistics (Episode/return, ...) yet")
    groups = group_runs([r for r in runs if r["curves"]], args.group)
    out = args.out or os.path.commonpath([os.path.abspath(r["dir"]) for r in runs])
    os.makedirs(out, exist_ok=True)
    for label, rs in groups.items():
        print(f"{label}: {len(rs)} run(s)")
    for axis in PLOT_AXES:
        (path,) = unique_paths(out, f"curves_{axis}", [".png"])
        plot_curves(groups, axis, path)
        print(f"wrote {path}")


if __name__ == "__main__":
    run_main(main)
