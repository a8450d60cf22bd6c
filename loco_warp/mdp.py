"""Reusable reward terms ``term(env, **params) -> [N]``; tasks compose them with weights in their config.

The paper's reward is ``1.0 * forward_velocity + 0.005 * (-||tau||^2) + 0.1 * alive``: use
``energy`` with a negative weight.
"""

from __future__ import annotations

import torch


def forward_velocity(env) -> torch.Tensor:
    """Base linear velocity along world +x [m/s]."""
    return env.base_lin_vel_world[:, 0]


def energy(env) -> torch.Tensor:
    """Squared norm of the applied joint torques ||tau||^2 [N^2*m^2] (give it a negative weight)."""
    return torch.sum(env.joint_torque**2, dim=-1)


def alive(env) -> torch.Tensor:
    """1 for every control step the robot is alive."""
    return torch.ones(env.num_envs, device=env.device)


def lateral_velocity(env) -> torch.Tensor:
    """Squared lateral base velocity [m^2/s^2] (optional shaping term)."""
    return env.base_lin_vel_world[:, 1] ** 2


def collision(env) -> torch.Tensor:
    """1 while the robot touches an obstacle (optional shaping term)."""
    obstacle_f, _ = env.sim.contact_forces()
    return (obstacle_f > env.cfg.terminations.collision_force).float()


def paper_rewards() -> dict:
    """The LocoMamba reward: forward velocity + 0.005 x (-||tau||^2) + 0.1 x alive."""
    from .config import RewardTerm

    return {
        "forward_velocity": RewardTerm(func=forward_velocity, weight=1.0),
        "energy": RewardTerm(func=energy, weight=-0.005),
        "alive": RewardTerm(func=alive, weight=0.1),
    }
