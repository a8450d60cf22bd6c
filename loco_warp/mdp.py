"""The MDP's named terms: reward terms and presets, termination terms, reset events.

* reward terms ``term(env, **params) -> [N]`` float, weighted and summed (:func:`reward_terms`);
* termination terms ``term(env, **params) -> [N]`` bool, each a failure or a time-out (:func:`termination_terms`;
  defaults :func:`default_terminations`);
* events ``event(env, env_mask, **params)``: reset events run in order for the envs being reset, interval
  events every few control steps for all envs (:func:`event_terms`; defaults :func:`default_events`);
* curricula ``curriculum(env, env_mask, **params)``, run at every reset before the events
  (:func:`curriculum_terms`; defaults :func:`default_curricula`).

A task adds, replaces (same name) or removes (None, for terminations, events and curricula) terms in its config:
``EnvCfg.rewards``, ``EnvCfg.terminations.terms``, ``EnvCfg.events``, ``EnvCfg.curricula``. Terms are batched
over envs (torch) and must not synchronise with the host.

Rewards
-------

The paper's reward is ``r = v_x + 0.005 * (-||tau||^2) + 0.1 * alive``. Taken literally (``||tau||^2`` of the
instantaneous torques, in N^2*m^2), the energy term outweighs the alive bonus even for a standing robot, so every
episode scores better the sooner it ends: PPO's nearest optimum is to fall (per-step figures of every preset:
docs/design.md#reward-presets). The presets (``EnvCfg.reward_preset``):

=================== ==========================================================================================
``learnable``       (default) the paper's three terms with the energy as ``||tau||^2`` times the 5 ms physics step,
                    averaged over the control step's substeps [N^2*m^2*s] (as the reference code multiplies by its
                    time step), the forward velocity capped at 1 m/s, and -20 for an episode that ends in a fall
                    or stuck against an obstacle. Why the 5 ms step and not the 20 ms control step:
                    docs/learning.md#which-reward-is-learnable.
``paper_literal``   exactly the formula as printed: ``v_x - 0.005 ||tau||^2 + 0.1``.
``locotransformer`` the public LocoTransformer code the paper builds on: ``v_t^2 - (min(v_x, v_t) - v_t)^2``
                    with v_t = 1 m/s, minus ``v_z^2``; energy ``-0.005 * 0.0025 s * ||tau||^2``; alive -0.05;
                    fall -20.
=================== ==========================================================================================

Torques are the applied (clamped) joint torques. Task configs may add or replace terms through
``EnvCfg.rewards``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import torch

from .math_utils import yaw_quat


def forward_velocity(env, max_speed: float | None = None) -> torch.Tensor:
    """Base linear velocity along world +x [m/s], optionally capped at ``max_speed``."""
    v = env.base_lin_vel_world[:, 0]
    return v if max_speed is None else v.clamp(max=max_speed)


def capped_forward_progress(env, target_speed: float = 1.0) -> torch.Tensor:
    """LocoTransformer's forward term ``v_t^2 - (min(v_x, v_t) - v_t)^2`` (= 2 v v_t - v^2 below v_t) [m^2/s^2]."""
    v = env.base_lin_vel_world[:, 0].clamp(max=target_speed)
    return target_speed**2 - (v - target_speed) ** 2


def vertical_velocity(env) -> torch.Tensor:
    """Squared vertical base velocity [m^2/s^2] (give it a negative weight)."""
    return env.base_lin_vel_world[:, 2] ** 2


def energy(env) -> torch.Tensor:
    """Squared norm of the applied joint torques of the last physics step ||tau||^2 [N^2*m^2]."""
    return torch.sum(env.joint_torque**2, dim=-1)


def energy_dt(env) -> torch.Tensor:
    """Mean ``||tau||^2`` over the control step times the physics step, ``mean_substeps ||tau||^2 * dt``
    [N^2*m^2*s]: the LocoTransformer code's ``||tau||^2 * time_step``, averaged over the substeps."""
    return env.torque_sq_integral / env.cfg.sim.substeps


def alive(env) -> torch.Tensor:
    """1 for every control step the robot is alive."""
    return torch.ones(env.num_envs, device=env.device)


def fall(env) -> torch.Tensor:
    """1 on the control step an episode ends in a fall."""
    return env.term_fall.float()


def failure(env) -> torch.Tensor:
    """1 on the control step an episode ends in a fall or stuck against an obstacle (not on time-outs)."""
    return (env.term_fall | env.term_stuck).float()


def terminated_by(env, terms: tuple[str, ...] | None = None) -> torch.Tensor:
    """1 on the control step an episode ends by one of the termination terms named in ``terms`` (None: by any
    failure term, i.e. not a time-out; an episode's end is credited to one term, see :func:`termination_terms`)."""
    if terms is None:
        return env.term_failure.float()
    out = torch.zeros(env.num_envs, device=env.device)
    for name in terms:
        out += env.term_dones[name].float()
    return out


def lateral_velocity(env) -> torch.Tensor:
    """Squared lateral base velocity [m^2/s^2] (optional shaping term)."""
    return env.base_lin_vel_world[:, 1] ** 2


def obstacle_contact(env) -> torch.Tensor:
    """1 on control steps whose robot-obstacle contact force exceeds ``terminations.collision_force`` [N] (the
    ``collisions_force`` count's steps; give it a negative weight)."""
    return (env.obstacle_force > env.cfg.terminations.collision_force).float()


def _term(func, weight, **params):
    from .config import RewardTerm

    return RewardTerm(func=func, weight=weight, params=params)


def learnable_rewards() -> dict:
    """Default: the paper's terms, energy integrated over the control step, capped speed, failure penalty."""
    return {
        "forward_velocity": _term(forward_velocity, 1.0, max_speed=1.0),
        "energy": _term(energy_dt, -0.005),
        "alive": _term(alive, 0.1),
        "failure": _term(failure, -20.0),
    }


def paper_literal_rewards() -> dict:
    """The LocoMamba reward exactly as printed: forward velocity + 0.005 x (-||tau||^2) + 0.1 x alive."""
    return {
        "forward_velocity": _term(forward_velocity, 1.0),
        "energy": _term(energy, -0.005),
        "alive": _term(alive, 0.1),
    }


def locotransformer_rewards() -> dict:
    """The terms of the public LocoTransformer code (the code LocoMamba builds on)."""
    return {
        "forward_velocity": _term(capped_forward_progress, 1.0, target_speed=1.0),
        "vertical_velocity": _term(vertical_velocity, -1.0),
        "energy": _term(energy, -0.005 * 0.0025),  # ||tau||^2 x the configured 2.5 ms time step
        "alive": _term(alive, -0.05),
        "fall": _term(fall, -20.0),
    }


REWARD_PRESETS: dict[str, Callable[[], dict]] = {
    "learnable": learnable_rewards,
    "paper_literal": paper_literal_rewards,
    "locotransformer": locotransformer_rewards,
    "none": dict,
}
"""Reward presets by name (``EnvCfg.reward_preset``); ``none`` leaves only the task's ``EnvCfg.rewards``."""


def reward_terms(preset: str, extra: dict, weights: dict[str, float] | None = None) -> dict:
    """Terms of ``preset`` with the task's ``extra`` terms added (same name: the task's term wins), then the
    ``weights`` given by name replacing those terms' weights."""
    if preset not in REWARD_PRESETS:
        raise ValueError(f"unknown reward preset '{preset}'; available: {', '.join(REWARD_PRESETS)}")
    terms = {**REWARD_PRESETS[preset](), **extra}
    if not terms:
        raise ValueError("no reward terms: reward preset 'none' and an empty EnvCfg.rewards")
    for name, w in (weights or {}).items():
        if name not in terms:
            raise ValueError(f"reward_weights: no term '{name}' (terms: {', '.join(terms)})")
        terms[name] = dataclasses.replace(terms[name], weight=float(w))
    return terms



# ---------------------------------------------------------------------------------------------------------------
# Termination terms: ``term(env, **params) -> [N]`` bool
def base_fallen(env, min_base_height: float, max_tilt: float, trunk_contact_force: float | None) -> torch.Tensor:
    """The base is lower than ``min_base_height`` above the ground under it [m], tilted more than ``max_tilt``
    from world up [rad], or the trunk touches the ground with more than ``trunk_contact_force`` [N] (None: the
    trunk's contacts are not looked at)."""
    fallen = (env.base_height < min_base_height) | (env.base_tilt > max_tilt)
    if trunk_contact_force is not None:
        fallen |= env.trunk_ground_force > trunk_contact_force
    return fallen


def stuck_at_obstacle(env, steps: int, distance: float) -> torch.Tensor:
    """In obstacle contact for ``steps`` consecutive control steps while the base moved less than ``distance``
    along +x since the contact began [m] (the env's contact tracker, ``env.contact_steps``)."""
    return (env.contact_steps >= steps) & (env.base_pos[:, 0] - env.contact_start_x < distance)


def episode_time_out(env) -> torch.Tensor:
    """The episode reached ``env.max_episode_length`` control steps (``EnvCfg.episode_length``); a time-out term."""
    return env.episode_length_buf >= env.max_episode_length


def default_terminations(tc) -> dict:
    """The default termination terms with the thresholds of ``tc`` (:class:`~loco_warp.config.TerminationCfg`):
    ``fall`` (:func:`base_fallen`) and ``stuck`` (:func:`stuck_at_obstacle`) terminate, ``time_out``
    (:func:`episode_time_out`) truncates."""
    from .config import TerminationTerm

    return {
        "fall": TerminationTerm(func=base_fallen, params=dict(
            min_base_height=tc.min_base_height, max_tilt=tc.max_tilt, trunk_contact_force=tc.trunk_contact_force)),
        "stuck": TerminationTerm(func=stuck_at_obstacle, params=dict(steps=tc.stuck_steps,
                                                                     distance=tc.stuck_distance)),
        "time_out": TerminationTerm(func=episode_time_out, time_out=True),
    }


EPISODE_KEYS = ("done", "return", "distance", "collisions", "collisions_force", "heading", "length", "nan",
                "met_obstacle")
"""Keys of ``extras["episodes"]`` that are not termination terms (a term may not take one of these names)."""


def termination_terms(tc) -> dict:
    """The default terms (:func:`default_terminations`) with the task's ``tc.terms`` applied by name: a new name
    is added after the defaults, a known one is replaced in its place, None removes it.

    The env evaluates every term after each control step. An episode ends where any term fires; its end is
    credited to one term: the first failure term that fired in this order, else the first time-out term. A
    NaN/overflow env ("nan") is credited to none."""
    terms = default_terminations(tc)
    for name, term in tc.terms.items():
        if name in EPISODE_KEYS:
            raise ValueError(f"termination term '{name}': the name is taken by an episode metric "
                             f"({', '.join(EPISODE_KEYS)})")
        if term is None:
            terms.pop(name, None)
        else:
            terms[name] = term
    return terms


# ---------------------------------------------------------------------------------------------------------------
# Reset events: ``event(env, env_mask, **params)``
def reset_obstacles(env, env_mask: torch.Tensor) -> None:
    """Lay out the obstacles of the envs in ``env_mask`` anew (``EnvCfg.obstacles``): ``env.obstacle_density`` of
    the slots active at random, centers uniform in ``x_range`` x ``y_range`` from the spawn point (off the
    ``clear_radius`` circle), sizes and yaw uniform, standing on the ground; the rest parked underground; with
    ``speed`` > 0 a random velocity per obstacle."""
    k = env.sim.num_obstacles
    if k == 0:
        return
    from .sim import PARK_Z

    oc, n, dev, g, u, mask = env.cfg.obstacles, env.num_envs, env.device, env.gen, env.uniform, env_mask
    n_active = round(env.obstacle_density * k)
    rank = torch.argsort(torch.rand(n, k, device=dev, generator=g), dim=1).argsort(dim=1)
    active = rank < n_active
    dx, dy = u(oc.x_range, n, k), u(oc.y_range, n, k)
    # clear_radius: a center inside the circle around the spawn point moves along +x onto the circle.
    r2 = oc.clear_radius**2
    dx = torch.where(dx * dx + dy * dy < r2, torch.sqrt((r2 - dy * dy).clamp(min=0.0)), dx)
    x = env.origin[:, None, 0] + dx
    y = env.origin[:, None, 1] + dy
    thick = u(oc.thickness, n, k)
    height = u(oc.height, n, k)
    is_pole = torch.arange(k, device=dev)[None, :] < round(oc.pole_fraction * k)
    length = torch.where(is_pole, thick, u(oc.wall_length, n, k))
    yaw = torch.where(is_pole, torch.zeros_like(thick), u((-oc.yaw_range, oc.yaw_range), n, k))
    ground = env.terrain.height_at(torch.stack([x, y], -1).view(-1, 2)).view(n, k)
    z = torch.where(active, ground + 0.5 * height, torch.full_like(height, PARK_Z))
    half = torch.stack([0.5 * thick, 0.5 * length, 0.5 * height], dim=-1)
    xform = torch.cat([torch.stack([x, y, z], -1), yaw_quat(yaw.view(-1)).view(n, k, 4)], dim=-1)
    env.sim.set_obstacles(mask, xform, half)
    env.obstacle_active = torch.where(mask[:, None], active, env.obstacle_active)
    if oc.speed[1] > 0.0:
        speed = u(oc.speed, n, 1)
        heading = u((-math.pi, math.pi), n, k)
        vel = torch.stack([torch.cos(heading), torch.sin(heading)], -1) * speed[..., None]
        env.obstacle_vel = torch.where(mask[:, None, None], vel, env.obstacle_vel)
    env.shapes_changed = True  # the env notifies the solver once after the events, unless an event did


def randomize_physics(env, env_mask: torch.Tensor) -> None:
    """Domain randomization (``EnvCfg.domain_rand``; nothing when it is disabled): draw PD gains, motor friction
    and strength, robot friction, sensor latency and, at most once per ``inertial_interval`` control steps, link
    masses and inertias for the envs in ``env_mask``, and write them into the model (one solver notification)."""
    dr, n, r, u, mask = env.cfg.domain_rand, env.num_envs, env.robot, env.uniform, env_mask
    if not dr.enabled:
        return

    b = env.sim.bodies_per_world
    sel = lambda new, old: torch.where(mask.view(-1, *([1] * (new.dim() - 1))), new, old)
    env.kp = sel(u(dr.kp, n), env.kp)
    env.kd = sel(u(dr.kd, n), env.kd)
    env.motor_friction = sel(u(dr.motor_friction, n), env.motor_friction)
    env.motor_strength = sel(u(dr.motor_strength, n), env.motor_strength)
    env.friction = sel(u(dr.friction, n), env.friction)
    # Mass and inertia: at most one redraw per inertial_interval steps (the solver's set_const is costly).
    step = env.common_step_counter
    last = env.last_inertial_step
    redraw = dr.inertial_interval <= 1 or last is None or step - last >= dr.inertial_interval
    if redraw:
        env.last_inertial_step = step
        env.mass_scale = sel(u(dr.mass_scale, n, b), env.mass_scale)
        env.inertia_scale = sel(u(dr.inertia_scale, n, b), env.inertia_scale)
    steps = torch.round(u(dr.latency, n) / env.control_dt).long().clamp(0, env.max_delay)
    env.delay = sel(steps, env.delay)
    j = env.robot.num_joints
    s = env.motor_strength[:, None].expand(n, j)
    env.sim.set_physics_params(
        mask,
        kp=env.kp[:, None] * s,
        kd=env.kd[:, None] * s + env.motor_friction[:, None],
        effort=r.effort_limit * s,
        mass_scale=env.mass_scale,
        inertia_scale=env.inertia_scale,
        friction=env.friction,
        inertial=redraw,
    )
    env.shapes_changed = False  # set_physics_params notified the solver of shape changes too


def move_obstacles(env, env_mask: torch.Tensor) -> None:
    """Interval event: advance moving obstacles (``EnvCfg.obstacles.speed`` > 0, velocities drawn by
    :func:`reset_obstacles` in ``env.obstacle_vel [N, K, 2]`` [m/s]) by one control step; they bounce off the
    borders of the course (``x_range`` x ``y_range`` from the env origin) and follow the ground. Nothing when
    the obstacles are static. The envs outside ``env_mask`` keep their obstacles where they are."""
    oc = env.cfg.obstacles
    if oc.speed[1] <= 0.0 or env.sim.num_obstacles == 0:
        return
    xform, half = env.sim.obstacle_state()
    rel = xform[..., :2] - env.origin[:, None, :2] + env.obstacle_vel * env.control_dt
    lo, hi = env.course_lo, env.course_hi
    out = (rel < lo) | (rel > hi)
    env.obstacle_vel = torch.where(out, -env.obstacle_vel, env.obstacle_vel)
    rel = torch.minimum(torch.maximum(rel, lo), hi)
    xy = rel + env.origin[:, None, :2]
    ground = env.terrain.height_at(xy.reshape(-1, 2)).view_as(xy[..., 0])
    z = torch.where(env.obstacle_active, ground + half[..., 2], xform[..., 2])
    new = torch.cat([xy, z[..., None], xform[..., 3:]], dim=-1)
    new = torch.where(env.obstacle_active[..., None], new, xform)
    env.sim.set_obstacles(env_mask, new, half)
    env.sim.notify_shapes()


def default_events() -> dict:
    """The default events, in order: the reset events ``obstacles`` (:func:`reset_obstacles`) and
    ``domain_rand`` (:func:`randomize_physics`), the interval event ``moving_obstacles`` (:func:`move_obstacles`,
    every control step). Their settings are ``EnvCfg.obstacles`` and ``EnvCfg.domain_rand``."""
    from .config import EventTerm

    return {"obstacles": EventTerm(func=reset_obstacles), "domain_rand": EventTerm(func=randomize_physics),
            "moving_obstacles": EventTerm(func=move_obstacles, mode="interval")}


EVENT_MODES = ("reset", "interval")
"""When an event runs (``EventTerm.mode``)."""


def event_terms(extra: dict) -> dict:
    """The default events with the task's ``extra`` applied by name: a new name runs after the defaults, a known
    one is replaced in its place, None removes it. ValueError for an unknown mode or an interval below 1."""
    terms = default_events()
    for name, term in extra.items():
        if term is None:
            terms.pop(name, None)
        else:
            terms[name] = term
    for name, term in terms.items():
        if term.mode not in EVENT_MODES:
            raise ValueError(f"event '{name}': mode must be one of {', '.join(EVENT_MODES)}, got '{term.mode}'")
        if not isinstance(term.interval_steps, int) or term.interval_steps < 1:
            raise ValueError(f"event '{name}': interval_steps must be an integer >= 1, got {term.interval_steps!r}")
    return terms


# ---------------------------------------------------------------------------------------------------------------
# Curricula: ``curriculum(env, env_mask, **params)``
def obstacle_density_ramp(env, env_mask: torch.Tensor) -> None:
    """``env.obstacle_density`` (one value for all envs) ramps linearly from ``ObstacleCfg.density[0]`` to
    ``density[1]`` over ``density_ramp_iterations`` learning iterations (``env.learning_iteration``)."""
    oc = env.cfg.obstacles
    frac = min(1.0, env.learning_iteration / max(1, oc.density_ramp_iterations))
    env.obstacle_density = oc.density[0] + (oc.density[1] - oc.density[0]) * frac


def terrain_levels(env, env_mask: torch.Tensor, promote: float = 0.5, demote: float = 0.25) -> None:
    """legged_gym's terrain curriculum (``TerrainCfg.curriculum``; nothing on flat ground): an env of
    ``env_mask`` that walked more than ``promote`` of a tile's length moves one tile row up (harder), one that
    walked less than ``demote`` of it one row down."""
    tc = env.cfg.terrain
    if env.terrain.flat or not tc.curriculum:
        return
    walked = env.progress
    up = env_mask & (walked > promote * env.terrain.length) & (env.episode_length_buf > 0)
    down = env_mask & (walked < demote * env.terrain.length) & (env.episode_length_buf > 0) & ~up
    row = env.tile_row + up.long() - down.long()
    env.tile_row = torch.where(env_mask, row.clamp(0, env.terrain.num_rows - 1), env.tile_row)


def default_curricula() -> dict:
    """The default curricula, in order: ``obstacle_density`` (:func:`obstacle_density_ramp`) and
    ``terrain_levels`` (:func:`terrain_levels`)."""
    from .config import CurriculumTerm

    return {"obstacle_density": CurriculumTerm(func=obstacle_density_ramp),
            "terrain_levels": CurriculumTerm(func=terrain_levels)}


def curriculum_terms(extra: dict) -> dict:
    """The default curricula with the task's ``extra`` applied by name: a new name runs after the defaults, a
    known one is replaced in its place, None removes it."""
    terms = default_curricula()
    for name, term in extra.items():
        if term is None:
            terms.pop(name, None)
        else:
            terms[name] = term
    return terms
