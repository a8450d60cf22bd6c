"""Reusable reward terms ``term(env, **params) -> [N]`` and the named reward presets built from them.

The paper's reward is ``r = v_x + 0.005 * (-||tau||^2) + 0.1 * alive``. Taken literally (``||tau||^2`` of the
instantaneous torques, in N^2*m^2), a standing A1 earns about -0.28 per control step and random actions about
-10 (energy alone), so every episode scores better the sooner it ends: PPO's nearest optimum is to fall. The
presets (``EnvCfg.reward_preset``):

=================== ==========================================================================================
``learnable``       (default) the paper's three terms with the energy as ``||tau||^2`` times the 5 ms physics step,
                    averaged over the control step's substeps [N^2*m^2*s] (as the reference code multiplies by its
                    time step; the paper's weight then costs ~-0.002 per step at rest, not -0.35), the forward
                    velocity capped at 1 m/s, and -20 for an episode that ends in a fall or stuck against an
                    obstacle. Measured on the CPU (proprio_mlp, 64 envs, 150k steps, README): with the energy
                    integrated over the whole 20 ms step instead (4x the cost), exploration noise alone costs
                    more than the alive bonus and the distance walked rose half as fast.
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
from collections.abc import Callable

import torch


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


def energy_integral(env) -> torch.Tensor:
    """``||tau||^2`` integrated over the control step, ``sum_substeps ||tau||^2 * dt`` [N^2*m^2*s]."""
    return env.torque_sq_integral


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


def lateral_velocity(env) -> torch.Tensor:
    """Squared lateral base velocity [m^2/s^2] (optional shaping term)."""
    return env.base_lin_vel_world[:, 1] ** 2


def collision(env) -> torch.Tensor:
    """1 while the robot touches an obstacle (optional shaping term)."""
    obstacle_f, _ = env.sim.contact_forces()
    return (obstacle_f > env.cfg.terminations.collision_force).float()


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
    """The terms of the public LocoTransformer code (REFERENCE_CODE_NOTES.md)."""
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

