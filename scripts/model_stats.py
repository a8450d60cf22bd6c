"""Efficiency report of a policy (the paper's Table 4): parameters, FLOPs per control step, memory and latency.

    python scripts/model_stats.py --policy mamba [--tokens 16] [--num_envs 4096] [--ppo_update] [--separate]

The model is the default shared trunk (policy and value heads on one backbone); ``--separate`` measures a
separate critic backbone instead. Reports, on the current device: parameters of actor and critic; FLOPs of one
control step per env (matmuls/convs counted by torch's FlopCounterMode plus the scan, counted analytically);
latency and peak memory of an actor+critic rollout step for --num_envs envs with carried state; latency and
peak memory of a training mini-batch (fwd+bwd of actor and critic over --train_trajectories padded 24-step
trajectories); the size of the stored hidden states; and with --ppo_update, the wall time of a full rsl-rl PPO
update over num_envs x 24 steps. CPU defaults are small (64 envs, 16 trajectories).
"""

from __future__ import annotations

import torch

from loco_warp.cli import Parser, positive_int, run_main
from loco_warp.commands.model_stats import run
from loco_warp.models import POLICIES
from loco_warp.models.scan import REDUCTIONS, STATE_SPLITS
from loco_warp.train_cfg import SCAN_IMPLS, ExperimentalScanCfg, ModelCfg


def main() -> None:
    p = Parser(description=__doc__)
    p.add_argument("--policy", default="mamba", help=", ".join(POLICIES))
    p.add_argument("--tokens", type=int, default=ModelCfg().num_tokens, choices=[16, 32, 64, 256],
                   help="visual tokens (default: the model default)")
    p.add_argument("--num_envs", type=positive_int, default=None, help="rollout batch (default 4096 GPU, 64 CPU)")
    p.add_argument("--train_trajectories", type=positive_int, default=None,
                   help="trajectories per training mini-batch (default 512 = 12288 samples on GPU, 16 on CPU)")
    p.add_argument("--separate", action="store_true", help="separate critic backbone instead of the shared trunk")
    p.add_argument("--amp", action="store_true", help="bf16 autocast of the trunk (train.mixed_precision)")
    p.add_argument("--layer_checkpointing", action="store_true",
                   help="recompute every Mamba layer in backward instead of keeping its activations (GPU)")
    p.add_argument("--steps", type=positive_int, default=24, help="steps per trajectory")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--repeats", type=positive_int, default=10)
    p.add_argument("--ppo_update", action="store_true", help="time a full rsl-rl PPO update")
    p.add_argument("--mini_batch_size", type=positive_int, default=None, help="samples per PPO mini-batch")
    p.add_argument("--profile", action="store_true", help="print the top CUDA kernels (CPU: operators)")
    p.add_argument("--scan_impl", default="auto", choices=[i for i in SCAN_IMPLS if i != "reference"],
                   help="selective-scan implementation of the Mamba layers")
    p.add_argument("--scan_block", type=positive_int, default=256,
                   help="channels per block of the fused scan's backward (scan_impl fused)")
    p.add_argument("--scan_chunk", type=positive_int, default=16,
                   help="tokens between the states the fused scan stores for its backward (scan_impl fused)")
    p.add_argument("--scan_fast_math", action="store_true",
                   help="CUDA fast math (approximate exp/log/division) for the Warp scan kernels")
    p.add_argument("--scan_reduce", default=ExperimentalScanCfg().reduce, choices=list(REDUCTIONS),
                   help="how the fused scan's backward sums dB/dC over channels")
    p.add_argument("--scan_state_split", type=int, default=1, choices=list(STATE_SPLITS),
                   help="passes of the fused scan's backward over the 16 states (fewer registers per thread)")
    p.add_argument("--scan_max_registers", type=int, default=0, choices=[0, *range(32, 256)], metavar="{0,32..255}",
                   help="register cap per thread of the fused scan's backward (32..255; 0: the compiler's choice)")
    run(p.parse_args())


if __name__ == "__main__":
    run_main(main)
