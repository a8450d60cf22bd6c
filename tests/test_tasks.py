"""Every registered task builds and steps; configs are consistent; terrain is deterministic."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import make_env

from loco_warp.config import EnvCfg, TerrainCfg
from loco_warp.mdp import reward_terms
from loco_warp.registry import get_task, list_tasks, register_task
from loco_warp.terrain import Terrain, rugged_blocks
from loco_warp.train_cfg import TrainCfg, to_rsl_rl

PAPER_TASKS = {"thin_walls", "rugged", "dynamic_obstacle", "thin_obstacle_rugged"}


def test_paper_tasks_are_registered():
    assert set(list_tasks()) >= PAPER_TASKS


def test_registry_rejects_duplicates_and_unknown_names():
    with pytest.raises(ValueError, match="already registered"):
        register_task("thin_walls", make_env_cfg=EnvCfg, make_train_cfg=TrainCfg)
    with pytest.raises(KeyError, match="thin_walls"):
        get_task("no_such_task")


@pytest.mark.parametrize("name", list_tasks())
def test_every_task_builds_steps_and_has_consistent_configs(name):
    spec = get_task(name)
    for play in (False, True):
        cfg = spec.make_env_cfg(play=play)
        assert isinstance(cfg, EnvCfg) and cfg.task == name
        assert reward_terms(cfg.reward_preset, cfg.rewards), "a task needs reward terms"
    train = spec.make_train_cfg()
    assert isinstance(train, TrainCfg)
    rsl = to_rsl_rl(train, 4)
    assert rsl["actor"]["class_name"] == "loco_warp.models:TokenModel"
    assert rsl["algorithm"]["class_name"] == "loco_warp.models:SharedTrunkPPO"  # the paper's shared trunk
    assert spec.make_env_cfg() is not spec.make_env_cfg()  # factories give fresh objects
    env = make_env(name, 4)
    for _ in range(5):
        obs, rew, dones, extras = env.step(torch.rand(4, 12) * 2 - 1)
        assert obs["proprio"].shape == (4, 93) and obs["depth"].shape == (4, 4, 64, 64)
        assert torch.isfinite(obs["proprio"]).all() and torch.isfinite(obs["depth"]).all()
        assert rew.shape == (4,) and torch.isfinite(rew).all()
        assert dones.shape == (4,) and dones.dtype == torch.bool
        assert extras["time_outs"].shape == (4,)


def test_terrain_is_deterministic_per_seed_and_respects_max_height():
    cfg = TerrainCfg(generator=rugged_blocks, max_height=0.05, num_rows=3, num_cols=2, tile_length=4.0,
                     tile_width=2.0, seed=7)
    a, b = Terrain.generate(cfg), Terrain.generate(cfg)
    assert np.array_equal(a, b)
    cfg.seed = 8
    assert not np.array_equal(a, Terrain.generate(cfg))
    assert a.max() <= 0.05 + 1e-6 and a.min() >= 0.0
    ny = int(round(cfg.tile_width / cfg.cell_size))
    assert a[:ny].max() < a[2 * ny:3 * ny].max()  # harder rows are rougher


def test_rugged_spawns_on_tiles_and_curriculum_moves_rows():
    env = make_env("rugged", 8, domain_rand__enabled=False)
    assert (env.tile_row <= env.cfg.terrain.init_max_row).all()
    h = env.terrain.height_at(env.origin[:, :2])
    assert torch.allclose(env.origin[:, 2], h)
    rows = env.tile_row.clone()
    env.episode_length_buf[:] = 100
    # Fake progress: envs 0-3 walked far, envs 4-7 barely moved.
    env.sim.joint_q[:4, 0] = env.origin[:4, 0] + 0.6 * env.terrain.length
    env.sim.joint_q[4:, 0] = env.origin[4:, 0] + 0.1
    env._reset_envs(torch.ones(8, dtype=torch.bool))
    top = env.terrain.num_rows - 1
    assert (env.tile_row[:4] == (rows[:4] + 1).clamp(max=top)).all()
    assert (env.tile_row[4:] == (rows[4:] - 1).clamp(min=0)).all()


def test_dynamic_obstacles_move_and_static_ones_do_not():
    dyn = make_env("dynamic_obstacle", 2, domain_rand__enabled=False, obstacles__density=(1.0, 1.0))
    static = make_env("thin_walls", 2, domain_rand__enabled=False, obstacles__density=(1.0, 1.0))
    for env, moves in ((dyn, True), (static, False)):
        before = env.sim.obstacle_state()[0][..., :2].clone()
        for _ in range(5):
            env.step(torch.zeros(2, 12))
        after = env.sim.obstacle_state()[0][..., :2]
        moved = (after - before).norm(dim=-1)
        if moves:
            speed = moved / (5 * env.control_dt)
            lo, hi = env.cfg.obstacles.speed
            assert (speed > lo * 0.5).all() and (speed <= hi + 1e-3).all()
        else:
            assert torch.equal(after, before)

