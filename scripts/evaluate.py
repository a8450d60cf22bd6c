"""Evaluate trained policies: the deterministic policy over N full episodes per task, with the paper's metrics.

    python scripts/evaluate.py --checkpoint RUN [RUN ...] [--task T ...] [--episodes 256] [--seed S] [--out DIR]
                               [--stochastic] [--protocol {episodes,paper}] [--runs 10]
    python scripts/evaluate.py --table paper CHECKPOINT_OR_BANK [...] [--runs 10] [--out DIR]
    python scripts/evaluate.py --table paper --from_json EVAL_JSON [...] [--runs 10] [--out DIR]

Each RUN is a checkpoint file or a run folder (its newest checkpoint); without --checkpoint the newest run of
the (first) --task under --log_root. --task defaults to the training task(s) saved in the runs' config.json; a
checkpoint evaluates zero-shot on any task with the observation spaces it was trained with. Every episode runs
to its end (termination or time-out) and exactly --episodes are counted per run and task (fixed per-env quotas,
see loco_warp/evaluation.py). Reports mean +- std of return, distance [m], collisions per episode (over the
episodes that met an obstacle, as the paper does), fall rate, speed [m/s] and episode length, per run and, for
several runs of one policy (seeds), as mean +- std over runs. Writes eval.json (every episode's values too) and
eval.md to --out (default: the first checkpoint's run folder), never overwriting: eval_1.json, ... instead.
``--stochastic`` samples the actions as in training (seeded by --seed) instead of taking the mean action.
The heading error is the episode's mean |yaw| from +x [deg]. ``--trace`` adds the episodes' time course per 100
steps (the share still running, heading error, forward speed, distance, steps in obstacle contact) to eval.json
("trace" per run) and eval.md.

``--protocol paper`` adds the paper's scoring next to the per-episode statistics (eval.json's "protocol" section,
a table in eval.md): per checkpoint --runs R runs (default 10) of 3 episodes, reported as mean +- std over the runs,
and for several checkpoints of one policy mean +- std over the seeds of each seed's mean over its runs; the runs are
the first 3 R episodes in the order eval.json stores them (loco_warp/evaluation.py). --episodes defaults to 3 R.

``--table paper`` scores checkpoints trained on thin_obstacle that way on thin_obstacle, dynamic_obstacle and
thin_obstacle_rugged (or --task) and writes the paper's Table 2 and Table 3 layout (rows: policies, the checkpoints
of one policy its seeds; the paper's numbers beside ours) as table.md and table.json, next to eval.json and
eval.md; ``--from_json`` builds the tables from eval.json files (or folders of them) without running an episode
(loco_warp/tables.py).
"""

from __future__ import annotations

from loco_warp.cli import make_parser, non_negative_int, positive_int, run_main
from loco_warp.commands.evaluate import run
from loco_warp.evaluation import DEFAULT_RUNS, EPISODES_PER_RUN, PROTOCOLS


def main() -> None:
    p = make_parser(__doc__, several_tasks="tasks to evaluate on (default: the runs' training task)")
    p.add_argument("--checkpoint", nargs="+", default=None, metavar="RUN", help="checkpoint files or run folders")
    p.add_argument("--log_root", default="logs", help="where to look for the latest run without --checkpoint")
    p.add_argument("paths", nargs="*", metavar="CHECKPOINT_OR_BANK",
                   help="with --table: checkpoint files, run or bank folders (eval.json files with --from_json)")
    p.add_argument("--episodes", type=positive_int, default=None,
                   help="episodes per run and task (default 256; 3 x --runs with --protocol paper)")
    p.add_argument("--protocol", choices=PROTOCOLS, default=None,
                   help="episodes (default): statistics over episodes; paper: also the paper's runs of 3 episodes, "
                        "mean ± std over runs and over seeds")
    p.add_argument("--runs", type=positive_int, default=None,
                   help=f"--protocol paper / --table: runs of {EPISODES_PER_RUN} episodes per checkpoint "
                        f"(default {DEFAULT_RUNS})")
    p.add_argument("--table", choices=("paper",), default=None,
                   help="write the paper's Table 2 (thin_obstacle) and Table 3 (zero-shot on dynamic_obstacle and "
                        "thin_obstacle_rugged) from checkpoints trained on thin_obstacle; implies --protocol paper")
    p.add_argument("--from_json", action="store_true",
                   help="with --table: build the tables from eval.json files (the paths) without running episodes")
    p.add_argument("--out", default=None, metavar="DIR", help="where eval.json / eval.md go")
    p.add_argument("--stochastic", action="store_true",
                   help="sample the actions as in training instead of the deterministic mean action")
    p.add_argument("--noise_scale", type=float, default=None, metavar="S",
                   help="with sampled actions, multiply the policy's action-noise std by S (0 < S; implies "
                        "--stochastic): how much of the gait rides on the noise")
    p.add_argument("--state_reset_every", type=non_negative_int, default=None, metavar="K",
                   help="drop a recurrent policy's carried state for every env after every K steps (on top of the "
                        "episode ends), 0: never; default: the schedule it was trained with "
                        "(train.model.state_reset_every)")
    p.add_argument("--trace", action="store_true",
                   help="also report the episodes' time course per 100 steps: running share, heading error, forward "
                        "speed, distance, obstacle contact")
    run(p.parse_args())


if __name__ == "__main__":
    run_main(main)
