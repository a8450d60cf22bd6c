"""Config factory and reset event of the thin_obstacle task: the LocoMamba paper's Thin Obstacle as the public
LocoTransformer code (vision4leg), the code the paper builds on, lays it out.

* 50 boxes, re-laid at every reset: a 0.46 x 0.46 m footprint, 1.4 m tall, no yaw, centers in x in [2.5, 28.5] m
  and y in [-3, 3] m from the course origin, every two centers >= 1 m apart (the reference draws them by 2-D
  Poisson-disc sampling), all 50 present from the first iteration (the reference has no density curriculum);
* two fences centered at y = +-3.1 m, 0.31 m thick, from 15 m behind the origin to 45 m ahead of it (the
  reference's; a 999-step episode at the 1 m/s reward cap walks 40 m): a corridor 5.9 m wide between their faces;
* the robot spawns at the origin shifted by U(-1, 1) m in x and in y, small yaw; distances count from there;
* control every 40 ms (8 physics steps of 5 ms, the reference's 25 Hz), 999-step episodes;
* the reference's fall: base height below 0.2 m or its up axis' z below 0.6 (tilt > 53 deg); touching a box or a
  fence ends nothing (no ``stuck`` termination);
* the reference's depth camera (:func:`reference_camera`): 0.23 m ahead of the trunk, no pitch, 60 x 85.5 deg,
  depth clipped to 0.3-10 m and log-sqrt encoded;
* proprioception is the paper's 93-D (``EnvCfg.proprio = "paper"``: roll, pitch, their rates, joints, last action,
  base displacement; no yaw), normalized by a running mean and std in the policy (:func:`make_train_cfg`, as the
  reference normalizes it);
* the reference's action space (``ActionCfg.space = "mirrored"``): 6 outputs, absolute (hip, thigh, calf) targets
  of the front legs, copied to the diagonal rear legs.

The 52 obstacle slots of every world are ``ObstacleCfg`` slots: slots ``0 .. 49`` are the boxes, the last two the
fences (+y, then -y). The task's event :func:`corridor_layout` takes the place of the library's ``obstacles`` event
(``mdp.reset_obstacles``, whose uniform layout this one replaces): it draws the box sizes from ``ObstacleCfg`` (all
0.46 x 0.46 x 1.4 m here), places the boxes >= 1 m apart, ``round(density * 50)`` of them active, and writes the
two fences, always active.
"""

from __future__ import annotations

import math
import weakref

import torch

from loco_warp import mdp
from loco_warp.config import ActionCfg, CameraCfg, EnvCfg, EventTerm, ObstacleCfg, RewardTerm, TerminationTerm
from loco_warp.sim import PARK_Z
from loco_warp.train_cfg import TrainCfg

NUM_BOXES = 50
"""Box slots per world (the reference's 50 boxes)."""
NUM_WALLS = 2
"""Fence slots per world, the last two obstacle slots: the fence at +y, then the fence at -y."""
BOX_SIZE = 0.46
"""Footprint edge of a box [m]: the reference's collision box, ``2 * (1.7 * 0.3 / (2 * sqrt(2)) + 0.05)``."""
BOX_HEIGHT = 1.4
"""Box height [m] (the reference's half height 0.7)."""
MIN_SPACING = 1.0
"""Smallest distance between two box centers [m] (the reference's Poisson-disc radius)."""
WALL_Y = 3.1
"""Distance of the fence centers from the course origin along y [m]."""
WALL_THICKNESS = 0.31
"""Full fence thickness [m]: the reference's collision box, ``2 * (0.3 / (2 * sqrt(2)) + 0.05)``; the corridor is
``2 * WALL_Y - WALL_THICKNESS`` = 5.89 m wide between the fence faces."""
WALL_X = (-15.0, 45.0)
"""Extent of the fences along x from the course origin [m], the reference's: past the 40 m that a 999-step episode
of 40 ms steps walks at the 1 m/s reward cap."""
WALL_LENGTH = WALL_X[1] - WALL_X[0]
"""Full fence length [m]."""
WALL_HEIGHT = 1.4
"""Fence height [m] (as tall as the boxes; the depth camera sees nothing higher than ~0.5 m within its 3 m range)."""
CONTROL_SUBSTEPS = 8
"""Physics steps of 5 ms per control step: 40 ms, the reference's control period (25 Hz)."""
SPAWN_XY_RANGE = 1.0
"""The robot spawns within +-1 m of the course origin in x and in y (the reference's U(-1, 1))."""
OBSTACLE_FRICTION = 0.5
"""Friction of robot-box and robot-fence contacts: the reference's PyBullet multiplies the two bodies' frictions,
its boxes' 0.5 by the robot's randomized 0.5-1.25, i.e. 0.25-0.63."""
FALL_HEIGHT = 0.2
"""The reference's fall: base height below this [m] ..."""
FALL_TILT = math.acos(0.6)
"""... or the base's up axis with a world-z component below 0.6, a tilt above this [rad] (53.1 deg)."""
FAR = 1.0e6
"""Coordinate of a point not placed yet [m]: farther from every candidate than any spacing."""


def dart_throwing(num_envs: int, num_points: int, x_range: tuple[float, float], y_range: tuple[float, float],
                  min_dist: float, candidates: int, device, generator: torch.Generator
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Points >= ``min_dist`` apart in the rectangle ``x_range`` x ``y_range`` [m], ``num_points`` per env, by batched
    sequential dart throwing (random sequential adsorption), all envs at once.

    Point ``i`` of an env is the first of ``candidates`` points drawn uniformly in the rectangle that lies at least
    ``min_dist`` from the points ``0 .. i-1`` of that env; one loop over the points, each step a torch op over
    ``[num_envs, candidates, i]``, no loop over envs and no host synchronisation. Every two placed points are
    >= ``min_dist`` apart by construction. A point none of whose candidates fits is left out (``placed`` False), so
    the spacing holds whatever the draw and the count is the one thing that can fall short: for 50 points 1 m apart
    in the 26 x 6 m field of this task at least 24% of the field is still free after 49 points (the least of 512
    layouts), and 16 candidates per point left out 4e-4 of 1,024,000 points, 32 candidates none; the default
    64 is for a margin.

    The reference samples by Bridson's Poisson-disc algorithm (it fills the field, ~100 points, and keeps a random
    50 of them); dart throwing gives the same guarantee (no two centers closer than ``min_dist``) with a loop over
    the points only.

    Returns ``x [N, P]``, ``y [N, P]`` [m] (meaningless where not placed) and ``placed [N, P]`` (bool).
    """
    n, p, m = num_envs, num_points, candidates
    x = torch.full((n, p), FAR, device=device)
    y = torch.full((n, p), FAR, device=device)
    placed = torch.zeros(n, p, dtype=torch.bool, device=device)
    r2 = min_dist * min_dist
    for i in range(p):
        cx = x_range[0] + (x_range[1] - x_range[0]) * torch.rand(n, m, device=device, generator=generator)
        cy = y_range[0] + (y_range[1] - y_range[0]) * torch.rand(n, m, device=device, generator=generator)
        if i == 0:
            free = torch.ones(n, m, dtype=torch.bool, device=device)
        else:
            dx = cx[:, :, None] - x[:, None, :i]  # [N, M, i]; points not placed sit at FAR
            dy = cy[:, :, None] - y[:, None, :i]
            free = (dx * dx + dy * dy).amin(dim=-1) >= r2
        first = free.to(torch.uint8).argmax(dim=1, keepdim=True)  # the first free candidate (0 if none)
        ok = free.any(dim=1)
        x[:, i] = torch.where(ok, cx.gather(1, first)[:, 0], x[:, i])
        y[:, i] = torch.where(ok, cy.gather(1, first)[:, 0], y[:, i])
        placed[:, i] = ok
    return x, y, placed


class LayoutPool:
    """Box layouts drawn ahead by :func:`dart_throwing`, ``size`` at a time, so that a reset takes one instead of
    throwing its own: :func:`dart_throwing` loops over the boxes in small torch ops, most of a reset's launches,
    and a rollout resets some env at almost every step (docs/benchmarking.md#where-does-the-collection-go).

    :meth:`draw` gives every env a layout of the pool picked uniformly at random, mirrored at random in x and in y
    within the field (a mirror keeps every distance, so the spacing holds): each episode's layout has the
    distribution of a fresh throw. The pool is thrown anew after ``refresh`` draws (a host-side count, no
    synchronisation) and whenever the layout's settings change (e.g. a density curriculum changes the number of
    boxes). By default (``corridor_layout``) the pool holds one layout per env and is thrown anew every 24 draws,
    one PPO iteration's steps at most (exactly one where the reset path runs at every step,
    ``EnvCfg.sync_free_resets``)."""

    def __init__(self, size: int, refresh: int):
        if size < 1 or refresh < 1:
            raise ValueError(f"thin_obstacle: the layout pool needs size >= 1 and refresh >= 1, got {size}, {refresh}")
        self.size, self.refresh = size, refresh
        self.key = None
        """Settings of the layouts in the pool (None: none thrown yet)."""
        self.draws = 0
        """Draws since the pool was thrown."""
        self.x = self.y = self.placed = None
        """``[size, P]`` layouts of the pool (:func:`dart_throwing`'s outputs)."""

    def draw(self, num_envs: int, num_points: int, x_range: tuple[float, float], y_range: tuple[float, float],
             min_dist: float, candidates: int, device, generator: torch.Generator
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One layout per env, as :func:`dart_throwing` returns them (``x [N, P]``, ``y [N, P]``, ``placed [N, P]``),
        taken from the pool (thrown first where it is stale)."""
        key = (num_points, tuple(x_range), tuple(y_range), min_dist, candidates, str(device))
        if key != self.key or self.draws >= self.refresh:
            self.x, self.y, self.placed = dart_throwing(self.size, num_points, x_range, y_range, min_dist, candidates,
                                                        device, generator)
            self.key, self.draws = key, 0
        self.draws += 1
        pick = torch.randint(0, self.size, (num_envs,), device=device, generator=generator)
        flip = torch.rand(num_envs, 2, 1, device=device, generator=generator) < 0.5  # [N, (x, y), 1]
        x, y = self.x[pick], self.y[pick]
        x = torch.where(flip[:, 0], (x_range[0] + x_range[1]) - x, x)
        y = torch.where(flip[:, 1], (y_range[0] + y_range[1]) - y, y)
        return x, y, self.placed[pick]


_POOLS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""env -> its :class:`LayoutPool` (made at its first reset; gone with the env)."""


def layout_pool(env, size: int, refresh: int) -> LayoutPool:
    """The :class:`LayoutPool` of ``env`` (a new one where the env has none or its size or refresh changed)."""
    pool = _POOLS.get(env)
    if pool is None or (pool.size, pool.refresh) != (size, refresh):
        pool = _POOLS[env] = LayoutPool(size, refresh)
    return pool


def corridor_layout(env, env_mask: torch.Tensor, *, min_spacing: float = MIN_SPACING, candidates: int = 64,
                    pool_size: int | None = None, pool_refresh: int = 24,
                    wall_y: float = WALL_Y, wall_x: tuple[float, float] = WALL_X,
                    wall_thickness: float = WALL_THICKNESS, wall_height: float = WALL_HEIGHT) -> None:
    """Reset event (``EnvCfg.events["obstacles"]``, in the place of the library's uniform layout): lay out the
    corridor of the envs in ``env_mask [N]`` (bool); the other envs are left untouched.

    * Boxes, slots ``0 .. K-3`` (K = ``ObstacleCfg.num_obstacles``): the first ``round(env.obstacle_density *
      (K - 2))`` are active, their centers drawn by :func:`dart_throwing` in ``ObstacleCfg.x_range`` x ``y_range``
      from the course origin (``env.origin``), every two >= ``min_spacing`` apart [m]; square footprints of
      edge ``ObstacleCfg.thickness`` and height ``ObstacleCfg.height`` (uniform in the ranges), no yaw; they stand
      on the ground under their center. The other box slots are parked at ``PARK_Z``. The centers come from the
      env's :class:`LayoutPool` of ``pool_size`` layouts (None: as many as envs), thrown anew every
      ``pool_refresh`` calls of this event; ``pool_size=0`` throws them at every reset instead (the same
      distribution per episode, several times the torch ops of a reset).
    * Fences, slots ``K-2`` (+y) and ``K-1`` (-y): always active, axis-aligned boxes from ``wall_x[0]`` to
      ``wall_x[1]`` along x, ``wall_thickness`` x ``wall_height`` [m], centered ``wall_y`` to either side of the
      origin.

    A fence's front face lies behind the spawn point, so the env's "met an obstacle" metric (the nearest obstacle
    front ahead of the spawn) never takes it for the first obstacle; a contact with a fence counts as a collision,
    as in the reference.

    ``env.obstacle_active`` is True for the active boxes and the fences. The course is static: moving obstacles
    (``ObstacleCfg.speed`` > 0) are refused, as the library's mover would push the fences into the box field.
    """
    oc = env.cfg.obstacles
    k = env.sim.num_obstacles
    num_boxes = k - NUM_WALLS
    if num_boxes < 0:
        raise ValueError(f"thin_obstacle: obstacles.num_obstacles must be >= {NUM_WALLS} (the last "
                         f"{NUM_WALLS} slots are the side walls), got {k}")
    if oc.speed[1] > 0.0:
        raise ValueError(f"thin_obstacle: the course is static, obstacles.speed must be (0, 0), "
                         f"got {oc.speed}")
    n, dev = env.num_envs, env.device
    xform, half = env.sim.obstacle_state()  # [N, K, 7] (pos, quat xyzw), [N, K, 3]: copies
    edge, height = env.uniform(oc.thickness, n, num_boxes), env.uniform(oc.height, n, num_boxes)
    half[:, :num_boxes] = 0.5 * torch.stack([edge, edge, height], dim=-1)
    # Scalar fills below, not torch.tensor(list, device): a host -> device copy waits for the GPU's queue.
    xform[..., 3:6] = 0.0  # quaternion (x, y, z, w) = (0, 0, 0, 1): no yaw, boxes and walls
    xform[..., 6] = 1.0
    ox, oy = env.origin[:, 0:1], env.origin[:, 1:2]  # [N, 1] course origin [m]

    active = torch.zeros(n, k, dtype=torch.bool, device=dev)
    n_active = round(env.obstacle_density * num_boxes)
    if n_active > 0:
        size = n if pool_size is None else pool_size
        if size < 0:
            raise ValueError(f"thin_obstacle: pool_size must be >= 0 (0: a throw at every reset), got {pool_size}")
        if size > 0:
            bx, by, placed = layout_pool(env, size, pool_refresh).draw(
                n, n_active, oc.x_range, oc.y_range, min_spacing, candidates, dev, env.gen)
        else:
            bx, by, placed = dart_throwing(n, n_active, oc.x_range, oc.y_range, min_spacing, candidates, dev,
                                           env.gen)
        xform[:, :n_active, 0] = torch.where(placed, ox + bx, xform[:, :n_active, 0])
        xform[:, :n_active, 1] = torch.where(placed, oy + by, xform[:, :n_active, 1])
        active[:, :n_active] = placed

    xform[:, num_boxes:, 0] = ox + 0.5 * (wall_x[0] + wall_x[1])
    xform[:, num_boxes, 1] = oy[:, 0] + wall_y  # slot K-2 at +y
    xform[:, num_boxes + 1, 1] = oy[:, 0] - wall_y  # slot K-1 at -y
    half[:, num_boxes:, 0] = 0.5 * (wall_x[1] - wall_x[0])
    half[:, num_boxes:, 1] = 0.5 * wall_thickness
    half[:, num_boxes:, 2] = 0.5 * wall_height
    active[:, num_boxes:] = True

    ground = env.terrain.height_at(xform[..., :2].reshape(-1, 2)).view(n, k)
    xform[..., 2] = torch.where(active, ground + half[..., 2], torch.full_like(ground, PARK_Z))
    env.sim.set_obstacles(env_mask, xform, half)
    env.obstacle_active = torch.where(env_mask[:, None], active, env.obstacle_active)
    env.shapes_changed = True  # the env notifies the solver once after the events


def reference_camera() -> CameraCfg:
    """The reference code's depth camera on a 64 x 64 image, 4 frames stacked, 3-29 salt pixels (its "blinding
    spots") per frame: mounted 0.23 m ahead of the trunk origin looking along the base's +x with no pitch; 60 deg
    vertical field of view with a projection aspect of 1.6, i.e. 2 atan(1.6 tan 30 deg) = 85.5 deg across; depth
    clipped to [0.3, 10] m and encoded by its ``sqrt(log(d + 1))``, rescaled to [0, 1]. (The reference's camera
    takes world-up as its up vector; this one is fixed to the base, so it rolls with it.)"""
    return CameraCfg(pos=(0.23, 0.0, 0.0), pitch_deg=0.0, vfov_deg=60.0,
                     hfov_deg=math.degrees(2.0 * math.atan(1.6 * math.tan(math.radians(30.0)))),
                     min_range=0.3, max_range=10.0, encoding="log_sqrt", salt_min=3, salt_max=29)


def make_env_cfg(play: bool = False) -> EnvCfg:
    """The paper's Thin Obstacle (module docstring): flat ground, 50 boxes (0.46 x 0.46 x 1.4 m) >= 1 m apart in x
    in [2.5, 28.5] m, y in [-3, 3] m, between two fences at y = +-3.1 m; full density in training and play (the
    reference trains at full density); 40 ms control; the reference's fall; no stuck ending; the reference's
    camera; the paper's 93-D proprioception; the reference's mirrored action space. ``play`` changes nothing:
    training already runs the evaluated course."""
    cfg = EnvCfg(
        task="thin_obstacle",
        obstacles=ObstacleCfg(
            num_obstacles=NUM_BOXES + NUM_WALLS,
            x_range=(2.5, 28.5),
            y_range=(-3.0, 3.0),
            thickness=(BOX_SIZE, BOX_SIZE),  # the boxes' square footprint edge (corridor_layout)
            height=(BOX_HEIGHT, BOX_HEIGHT),
            density=(1.0, 1.0),
            density_ramp_iterations=0,
            friction=OBSTACLE_FRICTION,
        ),
        # in the place of the library's uniform obstacle layout, before domain randomization
        events={"obstacles": EventTerm(func=corridor_layout,
                                       params={"min_spacing": MIN_SPACING, "candidates": 64,
                                               "pool_size": None, "pool_refresh": 24})},
        proprio="paper",
        camera=reference_camera(),
        # the reference's 6 outputs, the setting of the run that walked 20 m
        # (docs/learning.md#does-the-16-token-run-reach-20-m)
        actions=ActionCfg(space="mirrored"),
        spawn_xy_range=SPAWN_XY_RANGE,
        # A shaping term beyond the paper's reward, off (weight 0) and logged: a robot pressed against a box for
        # the rest of its episode is what the learnable reward trains here
        # (docs/learning.md#why-does-the-mamba-stop-at-the-first-box);
        # switch it on with --set "env.reward_weights={'obstacle_contact': -0.2}".
        rewards={"obstacle_contact": RewardTerm(func=mdp.obstacle_contact, weight=0.0)},
    )
    cfg.sim.substeps = CONTROL_SUBSTEPS
    cfg.terminations.terms = {
        "fall": TerminationTerm(func=mdp.base_fallen, params=dict(
            min_base_height=FALL_HEIGHT, max_tilt=FALL_TILT, trunk_contact_force=None)),
        "stuck": None,
    }
    return cfg


def make_train_cfg() -> TrainCfg:
    """The library's training defaults with the proprioception normalized by a running mean and std
    (``train.model.proprio_normalization``), as the reference code does: the recipe of the one run that walked 20 m
    here (docs/learning.md#does-the-16-token-run-reach-20-m)."""
    cfg = TrainCfg()
    cfg.model.proprio_normalization = True
    return cfg
