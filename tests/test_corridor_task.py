"""thin_obstacle_corridor: the LocoTransformer layout -- 50 boxes >= 1 m apart in the field, two side walls always
active, a new layout at every reset, the density curriculum on the boxes only."""

from __future__ import annotations

import pytest
import torch
from conftest import make_env

from loco_warp.registry import list_tasks
from loco_warp.sim import PARK_Z
from tasks.thin_obstacle_corridor.config import (
    BOX_HEIGHT,
    BOX_SIZE,
    NUM_BOXES,
    NUM_WALLS,
    WALL_HEIGHT,
    WALL_LENGTH,
    WALL_THICKNESS,
    WALL_Y,
    corridor_layout,
    dart_throwing,
)

TOL = 1e-4
"""Float32 rounding of world coordinates [m]."""


@pytest.fixture(scope="module")
def env():
    """4 envs of the play config (full density), CPU."""
    return make_env("thin_obstacle_corridor", 4, play=True)


def box_centers(env) -> tuple[torch.Tensor, torch.Tensor]:
    """Box centers relative to the spawn point ``[N, 50, 2]`` [m] and which boxes are active ``[N, 50]``."""
    xf, _ = env.sim.obstacle_state()
    return xf[:, :NUM_BOXES, :2] - env.origin[:, None, :2], env.obstacle_active[:, :NUM_BOXES]


def check_layout(env, num_active: int) -> None:
    """The corridor of every env, read back from the simulation: ``num_active`` boxes in the field, >= 1 m apart,
    the others parked, the two walls in place; ``env.obstacle_active`` agrees with the poses."""
    oc = env.cfg.obstacles
    xf, half = env.sim.obstacle_state()  # [N, 52, 7], [N, 52, 3]
    n, k = xf.shape[:2]
    assert k == NUM_BOXES + NUM_WALLS == env.sim.num_obstacles
    standing = xf[..., 2] > PARK_Z + 1.0
    assert torch.equal(standing, env.obstacle_active), "obstacle_active must match the poses"

    rel, active = box_centers(env)
    assert (active.sum(1) == num_active).all(), active.sum(1)
    x, y = rel[..., 0][active], rel[..., 1][active]
    assert (x >= oc.x_range[0] - TOL).all() and (x <= oc.x_range[1] + TOL).all()
    assert (y >= oc.y_range[0] - TOL).all() and (y <= oc.y_range[1] + TOL).all()
    d = torch.cdist(rel, rel, compute_mode="donot_use_mm_for_euclid_dist")  # [N, 50, 50]
    pair = active[:, :, None] & active[:, None, :] & ~torch.eye(NUM_BOXES, dtype=torch.bool)
    assert pair.any() == (num_active > 1)
    if num_active > 1:
        assert d[pair].min() >= 1.0 - TOL, f"box centers {float(d[pair].min()):.4f} m apart"
    box_half = torch.tensor([BOX_SIZE / 2, BOX_SIZE / 2, BOX_HEIGHT / 2])
    assert torch.allclose(half[:, :NUM_BOXES], box_half.expand(n, NUM_BOXES, 3))
    assert torch.allclose(xf[:, :NUM_BOXES, 2][active], torch.tensor(BOX_HEIGHT / 2))  # on the flat ground
    assert torch.allclose(xf[:, :NUM_BOXES, 3:][active], torch.tensor([0.0, 0.0, 0.0, 1.0]))  # no yaw

    walls, wall_half = xf[:, NUM_BOXES:], half[:, NUM_BOXES:]
    assert env.obstacle_active[:, NUM_BOXES:].all()
    rel_wall = walls[..., :2] - env.origin[:, None, :2]
    assert torch.allclose(rel_wall, torch.tensor([[0.0, WALL_Y], [0.0, -WALL_Y]]).expand(n, 2, 2), atol=TOL)
    assert torch.allclose(walls[..., 2], torch.tensor(WALL_HEIGHT / 2))
    assert torch.allclose(walls[..., 3:], torch.tensor([0.0, 0.0, 0.0, 1.0]))
    assert torch.allclose(wall_half, torch.tensor([WALL_LENGTH / 2, WALL_THICKNESS / 2, WALL_HEIGHT / 2]))
    # The walls run from behind the spawn point to past the field and leave a corridor about 5.9 m wide.
    assert (rel_wall[..., 0] - wall_half[..., 0] <= -1.5).all()
    assert (rel_wall[..., 0] + wall_half[..., 0] >= oc.x_range[1] + 1.0).all()
    width = (rel_wall[:, 0, 1] - wall_half[:, 0, 1]) - (rel_wall[:, 1, 1] + wall_half[:, 1, 1])
    assert torch.allclose(width, torch.tensor(5.9), atol=0.05)


def test_corridor_task_is_registered():
    assert "thin_obstacle_corridor" in list_tasks()


def test_full_density_layout_and_a_new_one_at_every_reset(env):
    check_layout(env, NUM_BOXES)
    before, _ = box_centers(env)
    before = before.clone()
    env.restart_all_episodes()
    check_layout(env, NUM_BOXES)
    after, _ = box_centers(env)
    assert ((after - before).norm(dim=-1) > 1e-3).any(dim=1).all(), "every env gets a new layout"


def test_walls_do_not_count_as_met_and_a_partial_reset_keeps_the_others(env):
    env.restart_all_episodes()
    assert not env._met_obstacle().any(), "walls alongside the spawn must not count as an obstacle met"
    xf0 = env.sim.obstacle_state()[0].clone()
    mask = torch.tensor([True, False, False, False])
    env._reset_envs(mask)
    xf1 = env.sim.obstacle_state()[0]
    assert torch.equal(xf1[1:], xf0[1:])
    assert not torch.equal(xf1[0, :NUM_BOXES], xf0[0, :NUM_BOXES])
    check_layout(env, NUM_BOXES)


def test_density_curriculum_thins_the_boxes_and_keeps_the_walls(env):
    density = env.cfg.obstacles.density
    try:
        env.cfg.obstacles.density = (0.5, 0.5)
        env.restart_all_episodes()
        check_layout(env, round(0.5 * NUM_BOXES))
        env.cfg.obstacles.density = (0.0, 0.0)
        env.restart_all_episodes()
        check_layout(env, 0)
    finally:
        env.cfg.obstacles.density = density
        env.restart_all_episodes()


def test_moving_obstacles_are_refused(env):
    speed = env.cfg.obstacles.speed
    try:
        env.cfg.obstacles.speed = (0.2, 1.0)
        with pytest.raises(ValueError, match="static"):
            corridor_layout(env, torch.ones(4, dtype=torch.bool))
    finally:
        env.cfg.obstacles.speed = speed


def test_dart_throwing_keeps_the_spacing_even_where_points_do_not_fit():
    g = torch.Generator().manual_seed(0)
    x, y, placed = dart_throwing(256, NUM_BOXES, (2.5, 28.5), (-3.0, 3.0), 1.0, 64, "cpu", g)
    assert placed.all()
    # 12 points 1 m apart cannot fit in a 1.5 x 1.5 m square: some are left out, the rest stay apart.
    sx, sy, splaced = dart_throwing(64, 12, (0.0, 1.5), (0.0, 1.5), 1.0, 64, "cpu", g)
    assert splaced[:, 0].all() and not splaced.all()
    for xx, yy, ok in ((x, y, placed), (sx, sy, splaced)):
        p = torch.stack([xx, yy], dim=-1)
        d = torch.cdist(p, p, compute_mode="donot_use_mm_for_euclid_dist")
        pair = ok[:, :, None] & ok[:, None, :] & ~torch.eye(ok.shape[1], dtype=torch.bool)
        assert d[pair].min() >= 1.0
