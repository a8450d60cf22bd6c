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

PAPER_TASKS = {"thin_obstacle", "dynamic_obstacle", "thin_obstacle_rugged", "thin_walls", "rugged"}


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
    assert rsl["algorithm"]["class_name"] == "loco_warp.algorithms:SharedTrunkPPO"  # the paper's shared trunk
    assert spec.make_env_cfg() is not spec.make_env_cfg()  # factories give fresh objects
    env = make_env(name, 4)
    for _ in range(5):
        obs, rew, dones, extras = env.step(torch.rand(4, env.num_actions) * 2 - 1)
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


def test_dynamic_obstacles_move_like_the_references_and_the_fences_stay():
    """dynamic_obstacle: boxes move 0.015-0.019 m per 40 ms step or stand (4 of 20 directions), inside the field;
    the fences do not move; thin_obstacle's boxes stand still."""
    from tasks.dynamic_obstacle.config import REDRAW_STEPS, STEP_RANGE
    from tasks.thin_obstacle.config import NUM_BOXES

    dyn = make_env("dynamic_obstacle", 4, domain_rand__enabled=False)
    static = make_env("thin_obstacle", 2, domain_rand__enabled=False)
    assert "moving_obstacles" not in dyn.event_terms and dyn.event_terms["move_boxes"].mode == "interval"
    for env, moves in ((dyn, True), (static, False)):
        before = env.sim.obstacle_state()[0][..., :2].clone()
        for _ in range(5):
            env.step(torch.zeros(env.num_envs, env.num_actions))
        after = env.sim.obstacle_state()[0][..., :2]
        moved = (after - before).norm(dim=-1)  # [N, 52]
        if not moves:
            assert torch.equal(after, before)
            continue
        assert torch.equal(moved[:, NUM_BOXES:], torch.zeros_like(moved[:, NUM_BOXES:])), "the fences stay"
        per_step = moved[:, :NUM_BOXES] / 5
        still = per_step < 1e-6
        assert still.any() and (~still).any(), "some boxes stand, most move"
        assert (still.float().mean() < 0.5).item()
        fast = per_step[~still]  # a box that bounced off the field's border moved less
        assert (fast <= STEP_RANGE[1] + 1e-4).all() and ((fast >= STEP_RANGE[0] - 1e-4).float().mean() > 0.9), fast
        rel = after[:, :NUM_BOXES] - env.origin[:, None, :2]
        assert (rel[..., 1].abs() <= env.cfg.obstacles.y_range[1] + 1e-4).all()
    # at the 150th step of an episode a box turns back or takes a new direction
    vel = dyn.obstacle_vel.clone()
    dyn.episode_length_buf[:] = REDRAW_STEPS - 1
    dyn.step(torch.zeros(4, dyn.num_actions))
    changed = (dyn.obstacle_vel[:, :NUM_BOXES] - vel[:, :NUM_BOXES]).norm(dim=-1) > 1e-6
    assert changed.float().mean() > 0.3


def test_thin_obstacle_rugged_is_the_paper_course_on_blocks():
    from tasks.thin_obstacle.config import NUM_BOXES

    env = make_env("thin_obstacle_rugged", 2, domain_rand__enabled=False)
    h = env.terrain.heights
    assert h.max() > 0.08 and h.max() <= 0.10 + 1e-6 and h.min() >= 0.0, "blocks 0-10 cm"
    foot = env.terrain.max_height_near(env.spawn_pos[:, :2], env.cfg.spawn_footprint)
    assert torch.allclose(env.spawn_pos[:, 2], foot), "the base spawns above the highest block of its footprint"
    assert (foot >= env.terrain.height_at(env.spawn_pos[:, :2])).all()
    xf, half = env.sim.obstacle_state()
    ground = env.terrain.height_at(xf[:, :NUM_BOXES, :2].reshape(-1, 2)).view(2, NUM_BOXES)
    assert torch.allclose(xf[:, :NUM_BOXES, 2] - half[:, :NUM_BOXES, 2], ground), "boxes stand on the blocks"
    assert env.cfg.proprio == "paper" and abs(env.control_dt - 0.04) < 1e-9


def test_max_height_near_is_the_highest_sample_of_the_square():
    env = make_env("thin_obstacle_rugged", 2, domain_rand__enabled=False, camera__enabled=False)
    t = env.terrain
    g = torch.Generator().manual_seed(0)
    xy = torch.rand(20, 2, generator=g) * torch.tensor([20.0, 5.0]) + torch.tensor([0.0, -2.5])
    got = t.max_height_near(xy, 0.3)
    h = t.heights_np
    for (x, y), m in zip(xy.tolist(), got.tolist(), strict=True):  # brute force: the samples nearest the square
        ix0, ix1 = round((x - 0.3 - t.x0) / t.cell), round((x + 0.3 - t.x0) / t.cell)
        iy0, iy1 = round((y - 0.3 - t.y0) / t.cell), round((y + 0.3 - t.y0) / t.cell)
        assert abs(m - float(h[iy0 : iy1 + 1, ix0 : ix1 + 1].max())) < 1e-6
    assert torch.equal(t.max_height_near(xy, 0.0), t.height_at(xy))


def test_no_robot_starts_inside_the_blocks():
    """Standing in the default pose just after a reset on the blocks: no fall in the first 5 control steps (with the
    base placed over the ground under the spawn point alone, legs started inside higher blocks and the contact
    solver threw robots over at once). The joint offsets' zero is the default pose (the task's mirrored space
    holds the reference's centre targets instead)."""
    env = make_env("thin_obstacle_rugged", 16, camera__enabled=False, actions__space="joint")
    fell = torch.zeros(16, dtype=torch.bool)
    for _ in range(5):
        env.step(torch.zeros(16, env.num_actions))
        fell |= env.term_fall
    assert not fell.any(), fell.nonzero().flatten().tolist()
