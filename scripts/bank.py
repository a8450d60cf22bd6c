"""Bank a training run's progress in the repository, so that it outlives the machine that trained it.

    python scripts/bank.py RUN_DIR --into pretrained/thin_obstacle/mamba_s1 --where "NVIDIA H200" [--release]

``RUN_DIR`` is a run folder (``config.json``, event files, ``model_<it>.pt``), or a checkpoint file with a
``config.json`` and the event files beside it. The bank folder then holds:

- ``model_<it>.pt``: the newest checkpoint, with its optimizer state (``train.py --checkpoint BANK`` resumes it);
  the previous one is removed only after the new one is in place. ``--release`` keeps the policy's weights only
  (actor, critic, iteration, infos; a third of the size for the default mamba): for a run that is done
  training, so the repository does not grow by the optimizer's state (a resume from it starts a fresh
  optimizer);
- ``config.json``: the resolved config of the run that wrote it (``evaluate.py --checkpoint BANK`` reads it);
- ``runs/<segment>/``: ``config.json`` and event files of every banked segment, so ``plot.py BANK`` draws the
  whole run as one curve (each resumed segment names its parent segment in ``resumed_from``);
- ``RECORD.md`` / ``record.json``: which iterations ran where, with how many envs, for how long.

Banking the same segment again (a run that advanced since) replaces that segment's entry.
"""

from __future__ import annotations

import argparse

from loco_warp.cli import Parser, run_main
from loco_warp.commands.bank import run


def main() -> None:
    p = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", help="run folder or checkpoint file")
    p.add_argument("--into", required=True, help="bank folder, e.g. pretrained/thin_obstacle/mamba_s1")
    p.add_argument("--where", required=True, help="device that trained it, e.g. 'NVIDIA H200' or '2-core CPU'")
    p.add_argument("--release", action="store_true",
                   help="keep the weights only, no optimizer state (a run that is done training)")
    run(p.parse_args())


if __name__ == "__main__":
    run_main(main)
