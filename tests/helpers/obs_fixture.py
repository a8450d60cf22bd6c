"""Seeded CPU rollouts whose observations are the reference of tests/test_observations.py.

``python tests/helpers/obs_fixture.py`` writes ``tests/data/obs_reference.npz``: for the tasks in :data:`TASKS`
(one per proprioceptive set), :data:`NUM_ENVS` envs with the task's defaults (domain randomization, so sensor
latency, and the depth salt noise on) run :data:`STEPS` control steps of fixed random actions; one env times out
at step :data:`RESET_STEP`, so a reset's history refill is in the rollout. Saved per task: the proprio group of
every observation (the first one, after the initial reset, and one per step) in full, the depth group of
:data:`DEPTH_ENVS` envs at :data:`DEPTH_STEPS` in full, a SHA-256 of every depth observation, and the per-env
latency ``env.delay`` at every observation. The values are exact float32 of the library and platform that wrote
them (written before observations became named terms: the terms must reproduce them bit for bit).
"""

from __future__ import annotations

import hashlib
import os
import sys

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PATH = os.path.join(ROOT, "tests", "data", "obs_reference.npz")
TASKS = ("thin_walls", "thin_obstacle")
"""thin_walls gives the "base" proprioceptive set, thin_obstacle the "paper" one."""
NUM_ENVS = 3
SEED = 5
"""Env seed; with it both tasks draw a mix of zero and non-zero sensor latencies."""
STEPS = 6
RESET_STEP = 3
"""Env 1 reaches its time-out on this step (1-based) and is reset."""
DEPTH_ENVS = 2
DEPTH_STEPS = (RESET_STEP, STEPS)
"""Observations (0: the initial one) whose depth of the first ``DEPTH_ENVS`` envs is stored in full."""


def digest(t: torch.Tensor) -> str:
    """SHA-256 of a tensor's float32 bytes."""
    return hashlib.sha256(t.detach().cpu().contiguous().numpy().tobytes()).hexdigest()


def rollout(task: str):
    """Run the seeded rollout of ``task``; ``(arrays saved for it (see the module docstring), the env)``."""
    sys.path.insert(0, ROOT)
    import robots
    from loco_warp.config import ActionCfg, CameraCfg
    from loco_warp.env import LocoEnv
    from loco_warp.registry import get_task

    cfg = get_task(task).make_env_cfg()
    cfg.num_envs, cfg.device, cfg.seed = NUM_ENVS, "cpu", SEED
    cfg.camera = CameraCfg()  # the camera both tasks had when the reference was written (thin_obstacle's is now the
    # reference code's; the terms' contract, not the camera, is what the recording pins)
    cfg.actions = ActionCfg()  # likewise the joint offsets (thin_obstacle's default is now the mirrored space)
    if "obstacles" in cfg.events and "pool_size" in cfg.events["obstacles"].params:
        cfg.events["obstacles"].params["pool_size"] = 0  # boxes thrown at every reset, as when it was written
    env = LocoEnv(cfg, robots.get_robot(cfg.robot))
    g = torch.Generator().manual_seed(7)
    obs = env.get_observations()
    proprio, depth, digests = [obs["proprio"].clone()], [], [digest(obs["depth"])]
    delays = [env.delay.clone()]
    if 0 in DEPTH_STEPS:
        depth.append(obs["depth"][:DEPTH_ENVS].clone())
    for step in range(1, STEPS + 1):
        if step == RESET_STEP:
            env.episode_length_buf[1] = env.max_episode_length - 1
        actions = torch.rand(NUM_ENVS, env.num_actions, generator=g) * 2 - 1
        obs, _, dones, _ = env.step(actions)
        if step == RESET_STEP:
            assert bool(dones[1]), "env 1 should have timed out"
        proprio.append(obs["proprio"].clone())
        digests.append(digest(obs["depth"]))
        delays.append(env.delay.clone())
        if step in DEPTH_STEPS:
            depth.append(obs["depth"][:DEPTH_ENVS].clone())
    arrays = {"proprio": torch.stack(proprio).numpy(), "depth": torch.stack(depth).numpy(),
              "depth_sha256": np.array(digests), "delay": torch.stack(delays).numpy()}
    return arrays, env


def main() -> None:
    arrays = {f"{task}/{k}": v for task in TASKS for k, v in rollout(task)[0].items()}
    os.makedirs(os.path.dirname(PATH), exist_ok=True)
    np.savez_compressed(PATH, **arrays)
    print(f"wrote {PATH} ({os.path.getsize(PATH) / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
