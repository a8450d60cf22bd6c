"""Train a policy with rsl-rl's PPO on a registered task.

    python scripts/train.py --task thin_obstacle --num_envs 64 [--policy mamba] [--max_iterations N]
        [--resume | --checkpoint PATH | --load_run RUN [--checkpoint NAME]]
        [--video [--video_interval N] [--video_length T]] [--logger tensorboard|wandb|neptune]
        [--log_project_name NAME]
    torchrun --nproc_per_node 2 scripts/train.py --task thin_obstacle --num_envs 4096 --distributed

With ``--distributed`` every process (one per GPU) trains ``--num_envs`` envs of its own; rank 0 logs and
checkpoints (loco_warp/distributed.py). Ctrl-C (SIGINT) or SIGTERM finishes the iteration in progress, writes
its checkpoint and exits with 130 or 143. ``--video`` records a clip of env 0 (the play.py view) every N control
steps into ``<run>/videos/``; the git state of the code goes to ``<run>/git/``.
"""

from __future__ import annotations

from loco_warp.cli import make_parser, non_negative_int, positive_float, positive_int, run_main
from loco_warp.commands.train import run
from loco_warp.train_cfg import LOGGERS
from loco_warp.video import parse_size


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("--policy", default=None, help="mamba (default), transformer, concat, proprio_mlp, "
                   "mamba_vision, transformer_vision")
    p.add_argument("--max_iterations", type=positive_int, default=None, help="learning iterations")
    p.add_argument("--max_minutes", type=positive_float, default=None, metavar="M",
                   help="training time budget: stop after the first iteration that ends M minutes after training "
                        "began (env build and kernel compile not counted), with its checkpoint (train.max_minutes)")
    p.add_argument("--run_name", default=None, help="suffix of the run folder")
    p.add_argument("--log_dir", default=None, help="run folder (default logs/<task>/<timestamp>)")
    p.add_argument("--log_root", default="logs", help="root of the default run folders")
    p.add_argument("--resume", action="store_true", help="start from the latest checkpoint of this task")
    p.add_argument("--checkpoint", default=None, help="checkpoint file or run folder to start from; with "
                   "--load_run a checkpoint file name in that run (model_10.pt)")
    p.add_argument("--load_run", default=None, metavar="RUN",
                   help="start from run folder RUN under <log_root>/<task>/ (its newest checkpoint, or --checkpoint)")
    p.add_argument("--keep_checkpoints", type=non_negative_int, default=5, metavar="K",
                   help="keep the newest K checkpoints of the run, delete older ones (0: keep all)")
    p.add_argument("--logger", choices=LOGGERS, default=None,
                   help="log writer (train.logger; default tensorboard); wandb and neptune also write tensorboard")
    p.add_argument("--log_project_name", default=None, metavar="NAME",
                   help="W&B / Neptune project (train.wandb_project, train.neptune_project; default loco_warp)")
    p.add_argument("--video", action="store_true",
                   help="record clips of env 0 into <run>/videos/step_<N>.mp4 (.gif without imageio-ffmpeg)")
    p.add_argument("--video_interval", type=positive_int, default=2000, metavar="N",
                   help="with --video: a clip starts every N control steps (of all envs at once)")
    p.add_argument("--video_length", type=positive_int, default=200, metavar="T",
                   help="with --video: frames per clip, one per control step")
    p.add_argument("--video_size", type=parse_size, default=(320, 240), metavar="WxH",
                   help="with --video: frame size")
    p.add_argument("--distributed", action="store_true",
                   help="one process per GPU under torchrun; --num_envs is per GPU, rank r seeds seed + r")
    run(p.parse_args())


if __name__ == "__main__":
    run_main(main)
