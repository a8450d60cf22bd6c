"""Export a trained actor for deployment: ONNX with explicit state inputs/outputs and TorchScript with reset().

    python scripts/export.py --task thin_obstacle [--checkpoint PATH] [--out DIR]
"""

from __future__ import annotations

from loco_warp.cli import make_parser, run_main
from loco_warp.commands.export import run


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("--checkpoint", default=None, help="checkpoint file or run folder")
    p.add_argument("--log_root", default="logs", help="where to look for the latest run")
    p.add_argument("--out", default=None, help="output folder (default: <run>/exported)")
    run(p.parse_args())


if __name__ == "__main__":
    run_main(main)
