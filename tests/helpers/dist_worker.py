"""One rank of the 2-process CPU (gloo) training of tests/test_distributed.py, started by torchrun.

    python -m torch.distributed.run --standalone --nproc_per_node 2 tests/helpers/dist_worker.py OUT_DIR

Builds the env and runner through the library as scripts/train.py does (rank 0 with a run folder, the others
without), trains 2 iterations and writes ``OUT_DIR/rank<r>.json``: a SHA-256 of every parameter after each
update, and at each log what this rank had collected and what rank 0 logged after merging the ranks.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

from loco_warp.distributed import (  # noqa: E402
    _sum_count,
    init_process_group,
    rank_device,
    ranks_from_env,
    shutdown_process_group,
)
from loco_warp.runner import build_configs, make_env, make_runner  # noqa: E402


def main() -> None:
    out = sys.argv[1]
    ranks = ranks_from_env(True)
    args = argparse.Namespace(task="thin_walls", num_envs=4, seed=5, device="cpu", policy=None, max_iterations=2,
                              set=["env.episode_length=12", "train.save_interval=1"])
    _, env_cfg, train_cfg = build_configs(args)
    env_cfg.device = rank_device(ranks, "cpu")
    env_cfg.seed += ranks.rank
    init_process_group(ranks, env_cfg.device)
    log_dir = os.path.join(out, "run") if ranks.is_main else None
    if log_dir:
        os.makedirs(log_dir)
    env = make_env(env_cfg)
    runner, _ = make_runner(env, train_cfg, log_dir)
    record = {"rank": ranks.rank, "params": [], "local": [], "merged": [], "lengths": []}

    def fingerprint(runner, it, loss_dict, stats_dict):
        h = hashlib.sha256()
        for p in runner.alg.optimizer.param_groups[0]["params"]:
            h.update(p.detach().cpu().numpy().tobytes())
        record["params"].append(h.hexdigest())

    runner.iteration_callbacks.insert(0, fingerprint)
    logger = runner.logger
    merge = logger.merge_ranks

    def spy():
        logger._flush_pending_sums()
        record["local"].append(_sum_count(logger.ep_extras))
        record["lengths"].append({"before": len(logger.length_buffer)})
        merge()
        record["lengths"][-1]["after"] = len(logger.length_buffer)
        record["merged"].append({k: float(v) for info in logger.ep_extras for k, v in info.items()})

    logger.merge_ranks = spy
    runner.learn(2, init_at_random_ep_len=True)
    with open(os.path.join(out, f"rank{ranks.rank}.json"), "w") as f:
        json.dump(record, f)
    shutdown_process_group()


if __name__ == "__main__":
    main()
