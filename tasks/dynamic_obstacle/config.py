"""Config factory and events of the dynamic_obstacle task: the paper's Moving Obstacle as the public
LocoTransformer code lays it out: the course of ``thin_obstacle`` (50 boxes between two fences, 40 ms control,
the paper's 93-D proprioception) with the boxes moving.

Each box moves by a fixed step of U(0.015, 0.019) m per 40 ms control step (0.38-0.48 m/s) in one of 20
directions, 4 of which stand still; every 150 steps of the episode each box either takes a new direction or
turns back (even odds). Boxes bounce off the borders of the box field (x 2.5-28.5 m, |y| <= 3 m from the
origin); the fences stay where they are. The motion is two events: :func:`draw_box_motion` (reset) and
:func:`move_boxes` (interval, every control step); the library's own mover (``moving_obstacles``, for
``ObstacleCfg.speed``) is not used.
"""

from __future__ import annotations

import math

import torch

from loco_warp.config import EnvCfg, EventTerm
from tasks.thin_obstacle.config import NUM_BOXES
from tasks.thin_obstacle.config import make_env_cfg as make_thin_obstacle_cfg

STEP_RANGE = (0.015, 0.019)
"""Distance a moving box covers per control step [m] (the reference's)."""
NUM_DIRECTIONS = 20
"""Directions a box draws from, uniformly; the last :data:`STATIC_DIRECTIONS` of them stand still."""
STATIC_DIRECTIONS = 4
"""Of the :data:`NUM_DIRECTIONS`, how many mean "no motion"; the others are evenly spaced headings."""
REDRAW_STEPS = 150
"""Every this many control steps of an episode each box takes a new direction or turns back."""


def _draw_velocity(env, shape: tuple[int, int], step_range: tuple[float, float], num_directions: int,
                   static_directions: int) -> torch.Tensor:
    """Velocities ``[*shape, 2]`` [m/s]: a direction of ``num_directions`` (the last ``static_directions`` zero)
    and a speed of ``step_range`` [m] per control step."""
    moving = num_directions - static_directions
    k = torch.randint(0, num_directions, shape, device=env.device, generator=env.gen)
    heading = 2.0 * math.pi * k.float() / max(1, moving)
    speed = env.uniform(step_range, *shape) / env.control_dt
    speed = torch.where(k < moving, speed, torch.zeros_like(speed))
    return torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1) * speed[..., None]


def draw_box_motion(env, env_mask: torch.Tensor, *, step_range: tuple[float, float] = STEP_RANGE,
                    num_directions: int = NUM_DIRECTIONS, static_directions: int = STATIC_DIRECTIONS) -> None:
    """Reset event, after the layout: a velocity for every box of the envs in ``env_mask [N]`` (bool), kept in
    ``env.obstacle_vel [N, K, 2]`` [m/s]; the fence slots get none."""
    n, k = env.num_envs, env.sim.num_obstacles
    vel = torch.zeros(n, k, 2, device=env.device)
    vel[:, :NUM_BOXES] = _draw_velocity(env, (n, NUM_BOXES), step_range, num_directions, static_directions)
    env.obstacle_vel = torch.where(env_mask[:, None, None], vel, env.obstacle_vel)


def move_boxes(env, env_mask: torch.Tensor, *, redraw_steps: int = REDRAW_STEPS,
               step_range: tuple[float, float] = STEP_RANGE, num_directions: int = NUM_DIRECTIONS,
               static_directions: int = STATIC_DIRECTIONS) -> None:
    """Interval event, every control step: the boxes of the envs in ``env_mask`` move by ``obstacle_vel *
    control_dt``, bouncing off the field's borders (``ObstacleCfg.x_range`` x ``y_range`` from the origin); at
    every ``redraw_steps``-th step of an episode each box takes a new velocity or turns back (even odds)."""
    n = env.num_envs
    redraw = env_mask & (env.episode_length_buf % redraw_steps == 0)  # [N]
    turn = torch.rand(n, NUM_BOXES, device=env.device, generator=env.gen) < 0.5
    new = _draw_velocity(env, (n, NUM_BOXES), step_range, num_directions, static_directions)
    vel = env.obstacle_vel[:, :NUM_BOXES]
    vel = torch.where((redraw[:, None] & turn)[..., None], -vel, torch.where(redraw[:, None, None], new, vel))

    xform, half = env.sim.obstacle_state()  # [N, K, 7], [N, K, 3]
    rel = xform[:, :NUM_BOXES, :2] - env.origin[:, None, :2] + vel * env.control_dt
    lo, hi = env.course_lo, env.course_hi
    out = (rel < lo) | (rel > hi)
    vel = torch.where(out, -vel, vel)
    rel = torch.minimum(torch.maximum(rel, lo), hi)
    xy = rel + env.origin[:, None, :2]
    active = env.obstacle_active[:, :NUM_BOXES]
    ground = env.terrain.height_at(xy.reshape(-1, 2)).view(n, NUM_BOXES)
    boxes = torch.cat([xy, (ground + half[:, :NUM_BOXES, 2])[..., None], xform[:, :NUM_BOXES, 3:]], dim=-1)
    xform[:, :NUM_BOXES] = torch.where(active[..., None], boxes, xform[:, :NUM_BOXES])
    env.obstacle_vel = torch.cat([vel, env.obstacle_vel[:, NUM_BOXES:]], dim=1)
    env.sim.set_obstacles(env_mask, xform, half)
    env.sim.notify_shapes()


def make_env_cfg(play: bool = False) -> EnvCfg:
    """``thin_obstacle``'s course and MDP with the reference's moving boxes (module docstring)."""
    cfg = make_thin_obstacle_cfg(play=play)
    cfg.task = "dynamic_obstacle"
    cfg.events["box_motion"] = EventTerm(func=draw_box_motion)  # after the layout
    cfg.events["move_boxes"] = EventTerm(func=move_boxes, mode="interval")
    cfg.events["moving_obstacles"] = None  # the library's mover (ObstacleCfg.speed) is not used
    return cfg
