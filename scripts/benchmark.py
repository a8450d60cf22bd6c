"""Throughput of the simulation stack, in env-steps/s (one env-step = one 50 Hz control step of one env).

    python scripts/benchmark.py --task thin_obstacle --num_envs 4096 [--policy mamba] [--steps 50]

Defaults are sized for the device: 1024 envs, 50 steps, 2 PPO iterations on a GPU; 64 envs, 10 steps, 1
iteration on a CPU (about 2 minutes on 2 cores). Prints each measurement as it starts.

Measures, in one run on one device: (1) physics alone, (2) physics + depth rendering (the simulator's ceiling),
(3) the rollout policy step alone (PPO's act: actor sample + value, num_envs envs, carried state), (4) the full
env step with the deterministic policy, (4b) the same with 1% of the envs reset every step (a training rollout
resets envs on almost every step; the first steps of a benchmark reset none), (5) the PPO update alone (all
epochs and mini-batches over one rollout), (6) a full PPO iteration (rollout of num_steps_per_env steps +
update), and the iteration's share of the physics + depth ceiling. Prints a table and a JSON line. A
benchmark, not a test: run it on the machine you want figures for.

Several GPUs (docs/benchmarking.md#several-gpus):

    python scripts/benchmark.py --task thin_obstacle --num_envs 4096 --ranks 1,2,4

times the full PPO iteration with 1 process, then under ``torchrun --nproc_per_node K`` (``train.py
--distributed``'s set-up: ``--num_envs`` per GPU, gradients all-reduced) for every K of ``--ranks``, one after
another in this call, and prints env-steps/s per GPU and in all and the scaling efficiency against 1 process.
With ``--device cpu`` the ranks are CPU processes (gloo).

Levers, same device, one call (docs/benchmarking.md#levers):

    python scripts/benchmark.py --num_envs 1024 --ppo_only --iterations 4 --compare default,amp,compile

times ``--iterations`` PPO iterations of every lever (presets in ``loco_warp.benchmarks.LEVERS``; ad hoc with
``--lever NAME=PATH=VALUE;PATH=VALUE``), one warm-up each, interleaved in rounds, and prints a markdown table:
iteration, collection and update seconds, the phases' shares, env-steps/s and the speed-up over the first lever
(``--json PATH`` writes the figures too). ``--compare`` times only PPO iterations (``--ppo_only`` is implied).

Torch ops of the env step (docs/benchmarking.md#where-does-the-collection-go), on any device, no timing:

    python scripts/benchmark.py --task thin_obstacle --num_envs 16 --device cpu --count_ops

counts the top-level torch ops of one env step without and one with a reset, by env method and reset event, and
the host-to-device copies among them (loco_warp/op_count.py): at a thousand envs on a GPU most of them are
launch-bound kernels.

Several runs on one device (docs/benchmarking.md#several-runs-on-one-gpu):

    python scripts/benchmark.py --task thin_obstacle --num_envs 1024 --concurrent 1,2,4

starts K ``--ppo_only`` processes side by side on the device for each K (seeds --seed .. --seed + K - 1, from 0
by default), their timed iterations starting together after every warm-up, and prints each one's seconds per
iteration and the env-steps/s of all together against one alone.

Where a training iteration's time goes (docs/benchmarking.md#where-does-a-training-iterations-time-go):

    python scripts/benchmark.py --task thin_obstacle --num_envs 1024 --time_parts [--profile] [--json parts.json]

trains one warm-up iteration and ``--iterations`` plain ones (their phases timed), then ``--iterations`` more with
the device synchronised around every part (env terms, reset events, physics, render, notifications, the policy's
act, storage, logger, returns, the update's forward passes and optimizer step), and prints each part's own seconds
per iteration (loco_warp/part_timing.py); ``--profile`` adds torch's profiler table of one more iteration.
"""

from __future__ import annotations

from loco_warp.benchmarks import LEVERS
from loco_warp.cli import make_parser, positive_int, run_main
from loco_warp.commands.benchmark import run


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("--policy", default="mamba")
    p.add_argument("--steps", type=positive_int, default=None,
                   help="timed control steps per measurement (default 50 GPU, 10 CPU)")
    p.add_argument("--iterations", type=positive_int, default=None, help="timed PPO iterations (default 2 GPU, 1 CPU)")
    p.add_argument("--skip_ppo", action="store_true", help="skip the PPO-iteration measurement")
    p.add_argument("--profile", action="store_true", help="print the top kernels of one env step + policy")
    p.add_argument("--time_parts", action="store_true",
                   help="time every part of a training iteration (env terms, physics, render, resets, act, update), "
                        "the device synchronised around each")
    p.add_argument("--count_ops", action="store_true",
                   help="count the torch ops of one env step without and with a reset, by part (no timing)")
    p.add_argument("--ranks", default=None, metavar="K,K,...",
                   help="scaling over processes: time the PPO iteration with 1 process and under torchrun with K "
                        "(one per GPU) for each K, e.g. 1,2,4")
    p.add_argument("--concurrent", default=None, metavar="K,K,...",
                   help="several runs on one device: K --ppo_only processes side by side for each K, e.g. 1,2,4, "
                        "and their env-steps/s in all")
    p.add_argument("--ppo_only", action="store_true", help="time only the PPO iteration (what --ranks runs)")
    p.add_argument("--distributed", action="store_true", help="one rank of a torchrun benchmark (set by --ranks)")
    p.add_argument("--compare", default=None, metavar="NAME,NAME,...",
                   help="time the PPO iteration of each lever on this device, e.g. default,amp,compile (presets: "
                        f"{', '.join(LEVERS)}); the first is the baseline of the speed-ups")
    p.add_argument("--lever", action="append", default=[], metavar="NAME=PATH=VALUE;PATH=VALUE",
                   help="an ad-hoc lever for --compare, e.g. 'chunk32=train.model.scan.chunk=32' (repeatable)")
    p.add_argument("--json", default=None, metavar="PATH",
                   help="with --compare, --time_parts or --concurrent: also write the figures as JSON")
    run(p.parse_args())


if __name__ == "__main__":
    run_main(main)
