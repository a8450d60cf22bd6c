"""Soak test: train as ``scripts/train.py`` does, with poisoned envs injected, and log the process's health after
every iteration to ``<log_dir>/soak.csv``; ``--report`` summarises a soak run (docs/reliability.md, "Soak").

    python scripts/soak.py --task thin_obstacle --num_envs 64 --seed 5 --max_iterations 100000 \
        --log_dir /path/run1 --set train.save_interval=50
    python scripts/soak.py --report /path/run1

Faults (``env.faults``): every control step each env gets a poisoned joint state with probability
``--state_fraction`` (default 0.01) and a poisoned depth frame with ``--depth_fraction`` (default 0.01); ``--set
env.faults.…`` after them wins. Each checkpoint is read back right after it is written (weights only, shapes
against the live models, finite values). The process runs on ``--threads`` torch threads (default 1).
"""

from __future__ import annotations

from loco_warp.cli import make_parser, non_negative_int, positive_int, run_main
from loco_warp.commands.soak import run


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("--report", metavar="DIR", default=None, help="print the summary of the soak run in DIR and exit")
    p.add_argument("--policy", default=None, help="as train.py (default: the task's)")
    p.add_argument("--max_iterations", type=positive_int, default=None, help="learning iterations")
    p.add_argument("--log_dir", default=None, help="run folder (required for training)")
    p.add_argument("--keep_checkpoints", type=non_negative_int, default=5, metavar="K",
                   help="keep the newest K checkpoints (0: all), as train.py")
    p.add_argument("--state_fraction", type=float, default=0.01,
                   help="env.faults.state_fraction: probability per env and step of a poisoned joint state")
    p.add_argument("--depth_fraction", type=float, default=0.01,
                   help="env.faults.depth_fraction: probability per env and step of a poisoned depth frame")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    run(p.parse_args())


if __name__ == "__main__":
    run_main(main)
