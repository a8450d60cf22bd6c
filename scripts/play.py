"""Play a trained policy headless and report episode return, distance, collisions and heading error (mean +- std).

    python scripts/play.py --task thin_obstacle [--checkpoint PATH | --load_run RUN [--checkpoint NAME]]
        [--episodes 10] [--num_envs 16] [--max_steps N] [--video FILE.mp4|FILE.gif [--video_env 0]
        [--video_steps N] [--video_every 2] [--video_size 320x240]] [--viewer usd FILE.usd]

Without --checkpoint or --load_run the newest checkpoint of the newest run of the task is used. Without --task a
--checkpoint plays on the task it was trained on (its config.json), else on thin_obstacle. A checkpoint trained on
one task can be evaluated on another with the same observation spaces (zero-shot transfer).

--video records a third-person color view following one env (ray traced, that env only) with its depth input
as an inset and its distance and collisions written on it, at 1 / (control dt x --video_every) fps; by default
until that env's first episode ends (or the --episodes are done). --viewer usd writes every control step of
all envs as a time-sampled USD (Newton's ViewerUSD).
"""

from __future__ import annotations

from loco_warp.cli import make_parser, positive_int, run_main
from loco_warp.commands.play import run
from loco_warp.video import parse_size


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("--checkpoint", default=None, help="checkpoint file or run folder; with --load_run a "
                   "checkpoint file name in that run (model_10.pt)")
    p.add_argument("--load_run", default=None, metavar="RUN",
                   help="run folder RUN under <log_root>/<task>/ (its newest checkpoint, or --checkpoint)")
    p.add_argument("--log_root", default="logs", help="where to look for the latest run")
    p.add_argument("--episodes", type=positive_int, default=10, help="episodes to evaluate")
    p.add_argument("--record", default=None, metavar="DIR", help="write depth / scene snapshots to DIR")
    p.add_argument("--max_steps", type=positive_int, default=None, help="stop after this many control steps")
    p.add_argument("--video", default=None, metavar="FILE", help="record a .mp4 or .gif of one env")
    p.add_argument("--video_env", type=int, default=0, help="env the video follows")
    p.add_argument("--video_steps", type=positive_int, default=None,
                   help="video frames (default: until the followed env's first episode ends)")
    p.add_argument("--video_every", type=positive_int, default=2, help="record every K-th control step")
    p.add_argument("--video_size", type=parse_size, default=(320, 240), metavar="WxH", help="video frame size")
    p.add_argument("--viewer", nargs=2, default=None, metavar=("KIND", "FILE"),
                   help="hand the rollout to a Newton viewer; only 'usd FILE.usd' (time-sampled USD)")
    p.add_argument("--stochastic", action="store_true",
                   help="sample the actions as in training instead of taking the mean action")
    p.add_argument("--noise_scale", type=float, default=None, metavar="S",
                   help="with sampled actions, multiply the action-noise std by S (implies --stochastic)")
    p.set_defaults(task=None)  # unset: the checkpoint's training task (thin_obstacle without a checkpoint)
    run(p.parse_args())


if __name__ == "__main__":
    run_main(main)
