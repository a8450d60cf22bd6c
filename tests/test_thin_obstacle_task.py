"""thin_obstacle, the paper's Thin Obstacle as the LocoTransformer code lays it out: 50 boxes >= 1 m apart in the
field, two fences always active, a new layout at every reset, spawn within +-1 m, 40 ms control, 999 steps, the
reference's fall and no stuck ending, the paper's 93-D proprioception (yaw-invariant), the paper's collision count."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import make_env

from loco_warp.registry import list_tasks
from loco_warp.sim import PARK_Z
from tasks.thin_obstacle.config import (
    BOX_HEIGHT,
    BOX_SIZE,
    NUM_BOXES,
    NUM_WALLS,
    WALL_HEIGHT,
    WALL_LENGTH,
    WALL_THICKNESS,
    WALL_X,
    WALL_Y,
    LayoutPool,
    corridor_layout,
    dart_throwing,
    layout_pool,
)

TOL = 1e-4
"""Float32 rounding of world coordinates [m]."""


@pytest.fixture(scope="module")
def env():
    """4 envs of the play config (full density), CPU."""
    return make_env("thin_obstacle", 4, play=True)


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
    mid = 0.5 * (WALL_X[0] + WALL_X[1])
    assert torch.allclose(rel_wall, torch.tensor([[mid, WALL_Y], [mid, -WALL_Y]]).expand(n, 2, 2), atol=TOL)
    assert torch.allclose(walls[..., 2], torch.tensor(WALL_HEIGHT / 2))
    assert torch.allclose(walls[..., 3:], torch.tensor([0.0, 0.0, 0.0, 1.0]))
    assert torch.allclose(wall_half, torch.tensor([WALL_LENGTH / 2, WALL_THICKNESS / 2, WALL_HEIGHT / 2]))
    # The fences run from 15 m behind the origin to 45 m ahead (past the 40 m of a 999-step episode at the 1 m/s
    # reward cap) and leave a corridor about 5.9 m wide.
    assert torch.allclose(rel_wall[..., 0] - wall_half[..., 0], torch.tensor(-15.0), atol=TOL)
    assert torch.allclose(rel_wall[..., 0] + wall_half[..., 0], torch.tensor(45.0), atol=TOL)
    width = (rel_wall[:, 0, 1] - wall_half[:, 0, 1]) - (rel_wall[:, 1, 1] + wall_half[:, 1, 1])
    assert torch.allclose(width, torch.tensor(5.9), atol=0.05)


def test_task_is_registered_with_the_papers_time_base_and_endings(env):
    assert "thin_obstacle" in list_tasks()
    assert "thin_obstacle_corridor" not in list_tasks(), "merged into thin_obstacle"
    assert math.isclose(env.control_dt, 0.040, abs_tol=1e-9)  # 40 ms, 25 Hz
    assert env.cfg.sim.dt * 2 <= env.cfg.obstacles.contact_timeconst + 1e-12
    assert env.max_episode_length == 999
    assert set(env.termination_terms) == {"fall", "time_out"}, "no stuck ending"
    fall = env.termination_terms["fall"].params
    assert fall["min_base_height"] == 0.2 and math.isclose(math.cos(fall["max_tilt"]), 0.6)
    assert env.cfg.obstacles.density == (1.0, 1.0), "full density from the first iteration"
    assert env.cfg.proprio == "paper" and env.get_observations()["proprio"].shape == (4, 93)
    weights = {name: t.weight for name, t in env.reward_terms.items()}
    assert weights == {"forward_velocity": 1.0, "energy": -0.005, "alive": 0.1, "failure": -20.0,
                       "obstacle_contact": 0.0}, "the learnable reward; the contact shaping term is off"


def test_spawn_within_one_metre_and_distance_from_the_spawn(env):
    spawns = []
    for _ in range(4):
        env.restart_all_episodes()
        rel = env.spawn_pos[:, :2] - env.origin[:, :2]
        assert (rel.abs() <= 1.0 + TOL).all()
        assert torch.allclose(env.base_pos[:, :2], env.spawn_pos[:, :2], atol=TOL)
        assert torch.allclose(env.progress, torch.zeros(4), atol=TOL)
        spawns.append(rel)
    spread = torch.cat(spawns)
    assert spread.abs().max() > 0.5, "the spawn point is drawn, not fixed"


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


def min_spacing(x, y, placed) -> float:
    """Smallest distance between two placed points of one env [m], over all envs (``[N, P]`` inputs)."""
    p = torch.stack([x, y], dim=-1)
    d = torch.cdist(p, p, compute_mode="donot_use_mm_for_euclid_dist")
    pair = placed[:, :, None] & placed[:, None, :] & ~torch.eye(placed.shape[1], dtype=torch.bool)
    return float(d[pair].min())


def test_dart_throwing_keeps_the_spacing_even_where_points_do_not_fit():
    g = torch.Generator().manual_seed(0)
    x, y, placed = dart_throwing(256, NUM_BOXES, (2.5, 28.5), (-3.0, 3.0), 1.0, 64, "cpu", g)
    assert placed.all()
    # 12 points 1 m apart cannot fit in a 1.5 x 1.5 m square: some are left out, the rest stay apart.
    sx, sy, splaced = dart_throwing(64, 12, (0.0, 1.5), (0.0, 1.5), 1.0, 64, "cpu", g)
    assert splaced[:, 0].all() and not splaced.all()
    for xx, yy, ok in ((x, y, placed), (sx, sy, splaced)):
        assert min_spacing(xx, yy, ok) >= 1.0


def test_layout_pool_hands_out_mirrored_pool_layouts_and_throws_anew_after_refresh():
    g = torch.Generator().manual_seed(1)
    xr, yr = (2.5, 28.5), (-3.0, 3.0)
    pool = LayoutPool(8, 2)
    x, y, placed = pool.draw(64, 20, xr, yr, 1.0, 64, "cpu", g)
    assert x.shape == y.shape == placed.shape == (64, 20) and placed.all()
    assert min_spacing(x, y, placed) >= 1.0 - 1e-5, "a mirror keeps the spacing"
    assert (x >= xr[0]).all() and (x <= xr[1]).all() and (y >= yr[0]).all() and (y <= yr[1]).all()
    # every env's layout is one of the pool's, as thrown or mirrored in x and/or y
    variants = torch.stack([torch.stack([px, py], -1) for px in (pool.x, 31.0 - pool.x)
                            for py in (pool.y, -pool.y)], 1)  # [8, 4, 20, 2]
    got = torch.stack([x, y], -1)[:, None, None]  # [64, 1, 1, 20, 2]
    match = ((got - variants[None]).abs().amax(dim=(-1, -2)) < 1e-5)  # [64, 8, 4]
    assert match.flatten(1).any(dim=1).all()
    assert match.any(dim=1).any(dim=0).all(), "all four mirrors occur"
    assert len({int(i) for i in match.any(dim=2).float().argmax(dim=1)}) > 4, "layouts picked across the pool"
    first = pool.x.clone()
    pool.draw(64, 20, xr, yr, 1.0, 64, "cpu", g)
    assert torch.equal(pool.x, first), "the second draw of a refresh of 2 takes the same pool"
    pool.draw(64, 20, xr, yr, 1.0, 64, "cpu", g)
    assert not torch.equal(pool.x, first), "the third throws it anew"
    pool.draw(64, 10, xr, yr, 1.0, 64, "cpu", g)
    assert pool.x.shape == (8, 10), "new settings (e.g. fewer boxes) throw it anew at once"
    with pytest.raises(ValueError, match="size >= 1"):
        LayoutPool(0, 1)


def test_the_env_keeps_one_pool_and_pool_size_zero_throws_at_every_reset(env):
    env.restart_all_episodes()
    pool = layout_pool(env, 4, 24)
    assert pool.key is not None and pool.x.shape == (4, NUM_BOXES), "the task's default: one layout per env"
    assert layout_pool(env, 4, 24) is pool
    mask = torch.ones(4, dtype=torch.bool)
    draws = pool.draws
    corridor_layout(env, mask)
    assert pool.draws == draws + 1
    corridor_layout(env, mask, pool_size=0)
    assert pool.draws == draws + 1, "pool_size=0 leaves the pool alone"
    check_layout(env, NUM_BOXES)
    with pytest.raises(ValueError, match="pool_size must be >= 0"):
        corridor_layout(env, mask, pool_size=-1)
    env.restart_all_episodes()


def sensed(env) -> torch.Tensor:
    """The sensed (latency-delayed) terms of the ``proprio`` group at the current state, concatenated ``[N, 19]``,
    for envs that did not just restart (the displacement is measured from ``env.prev_base_pos``)."""
    env.observation_manager.restarted = torch.zeros(env.num_envs, dtype=torch.bool)
    terms = env.observation_groups["proprio"].terms.values()
    return torch.cat([t.func(env, **t.params) for t in terms if t.latency], dim=-1)


def test_paper_proprioception_is_yaw_invariant(env):
    """The same state turned about world z, and moved with its heading, reads the same 93 values."""
    from loco_warp.math_utils import quat_rotate

    env.restart_all_episodes()
    actions = torch.rand(4, env.num_actions) * 2 - 1
    for _ in range(3):
        obs = env.step(actions)[0]
    assert obs["proprio"][:, 28:31].abs().sum() > 0, "a step moves the base: the displacement part is not zero"
    sim = env.sim
    q0, qd0 = sim.joint_q.clone(), sim.joint_qd.clone()
    prev0 = q0[:, 0:3] - torch.tensor([0.03, -0.01, 0.002])  # where the base was one step ago
    env.prev_base_pos = prev0.clone()
    reference = sensed(env)
    yaw = torch.tensor([0.7, -2.0, 3.0, 1.2])
    rot = torch.stack([torch.zeros(4), torch.zeros(4), torch.sin(yaw / 2), torch.cos(yaw / 2)], dim=-1)

    def turn(v):
        return quat_rotate(rot, v)

    x1, y1, z1, w1 = rot.unbind(-1)
    x2, y2, z2, w2 = q0[:, 3:7].unbind(-1)
    quat = torch.stack([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2], dim=-1)
    q = q0.clone()
    q[:, 0:3] = turn(q0[:, 0:3])
    q[:, 3:7] = quat
    qd = qd0.clone()
    qd[:, 0:3], qd[:, 3:6] = turn(qd0[:, 0:3]), turn(qd0[:, 3:6])
    sim.joint_q[:], sim.joint_qd[:] = q, qd
    env.prev_base_pos = turn(prev0)
    turned = sensed(env)
    sim.joint_q[:], sim.joint_qd[:] = q0, qd0
    assert torch.allclose(turned, reference, atol=1e-4), (turned - reference).abs().max()
    assert reference[:, 16:19].abs().sum() > 0, "the displacement part moved"
    env.restart_all_episodes()


def test_paper_collision_count_matches_hand_built_contacts(env):
    """A leg on a box and the trunk on the ground each count one collision step; a foot on the ground does not."""
    env.restart_all_episodes()
    sim = env.sim
    f = sim.force_matrix
    labels = list(env.robot.foot_shapes)
    assert sim.foot_shape_mask.sum() == len(labels) == 4
    saved = f.clone()
    obstacle_col = sim._is_obstacle_col[0, 0].nonzero()[0, 0]
    ground_col = sim._is_ground_col[0, 0].nonzero()[0, 0]
    foot = sim.foot_shape_mask.nonzero()[0, 0]
    shin = (~sim.foot_shape_mask & ~sim.base_shape_mask).nonzero()[-1, 0]
    trunk = sim.base_shape_mask.nonzero()[0, 0]
    f.zero_()
    f[0, shin, obstacle_col, 0] = 5.0  # env 0: a leg on a box
    f[1, trunk, ground_col, 2] = 50.0  # env 1: the trunk on the ground
    f[2, foot, ground_col, 2] = 80.0  # env 2: a foot on the ground, as in walking
    touch_obstacle, body_on_ground = sim.contact_touches()
    assert touch_obstacle.tolist() == [True, False, False, False]
    assert body_on_ground.tolist() == [False, True, False, False]
    env.collisions.zero_()
    env.collisions_force.zero_()
    env._update_contacts()  # reads the sensor's buffer as it stands
    f.copy_(saved)
    assert env.collisions.tolist() == [1.0, 1.0, 0.0, 0.0]
    assert env.collisions_force.tolist() == [1.0, 0.0, 0.0, 0.0], "the force count sees obstacles only"
    env.restart_all_episodes()


def test_a_checkpoints_camera_replaces_the_tasks(capsys):
    """A run saved before the camera had a mount of its own (no pos, pitch, fov, encoding keys) plays with the
    camera it rendered with: the robot's mount, linear depth to its saved 3 m; a run saved with the reference
    camera keeps it."""
    from types import SimpleNamespace

    from loco_warp.config import CameraCfg
    from loco_warp.runner import restore_camera
    from tasks.thin_obstacle.config import reference_camera

    old = {"env": {"camera": {"enabled": True, "width": 64, "height": 64, "max_range": 3.0, "stack": 4,
                              "salt_min": 3, "salt_max": 30}}}
    cfg = SimpleNamespace(camera=reference_camera())
    restore_camera(cfg, old, "old/model_1.pt")
    assert cfg.camera == CameraCfg(), cfg.camera
    assert "max_range 3.0 (task: 10.0)" in capsys.readouterr().out
    from loco_warp.config import to_dict

    new = {"env": {"camera": to_dict(reference_camera())}}
    cfg = SimpleNamespace(camera=reference_camera())
    restore_camera(cfg, new, "new/model_1.pt")
    assert cfg.camera == reference_camera() and capsys.readouterr().out == ""
    cfg = SimpleNamespace(camera=CameraCfg(enabled=False))
    restore_camera(cfg, None, "bare.pt")  # no run config: nothing to restore
    assert cfg.camera == CameraCfg(enabled=False)
    # what the command line sets stays (a mismatch is then the observation check's to refuse)
    from loco_warp.runner import camera_overrides

    keep = camera_overrides(SimpleNamespace(set=["env.camera.stack=2", "train.seed=1", "env.camera.max_range = 5"]))
    assert keep == {"stack", "max_range"}
    cfg = SimpleNamespace(camera=reference_camera())
    cfg.camera.stack = 2
    restore_camera(cfg, old, "old/model_1.pt", keep=keep)
    assert cfg.camera.stack == 2 and cfg.camera.max_range == 10.0 and cfg.camera.encoding == "linear"
