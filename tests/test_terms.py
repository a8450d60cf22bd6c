"""A task adds its own curriculum term, interval event and observation terms (one in ``proprio``, a critic group),
and removes a default curriculum and observation group, with no library edit."""

from __future__ import annotations

import torch

import robots
from loco_warp import CurriculumTerm, EventTerm, ObservationGroup, ObservationTerm
from loco_warp.env import LocoEnv
from loco_warp.math_utils import roll_pitch_yaw, rotate_yaw_inverse
from loco_warp.mdp import curriculum_terms, event_terms
from loco_warp.observations import PROPRIO_FRAME, uniform_noise
from tasks.thin_walls.config import make_env_cfg


def count_resets(env, env_mask: torch.Tensor, step: int = 1) -> None:
    """Curriculum term of the test task: counts each env's resets in ``env.resets_seen [N]``."""
    if not hasattr(env, "resets_seen"):
        env.resets_seen = torch.zeros(env.num_envs, dtype=torch.long, device=env.device)
    env.resets_seen += env_mask.long() * step


def tick(env, env_mask: torch.Tensor) -> None:
    """Interval event of the test task: counts its runs and the envs it ran for."""
    env.ticks = getattr(env, "ticks", 0) + 1
    env.tick_envs = int(env_mask.sum())


def base_lin_vel(env) -> torch.Tensor:
    """Observation term of the test task: base linear velocity in the heading frame ``[N, 3]`` [m/s]."""
    _, _, yaw = roll_pitch_yaw(env.base_quat)
    return rotate_yaw_inverse(yaw, env.base_lin_vel_world)


def height_scan(env, points: int = 5, spacing: float = 0.2) -> torch.Tensor:
    """Critic term of the test task: ground height minus base height at ``points`` points ``spacing`` apart ahead
    of the base along +x ``[N, points]`` [m]."""
    x = env.base_pos[:, None, 0] + spacing * torch.arange(points, device=env.device)
    xy = torch.stack([x, env.base_pos[:, None, 1].expand_as(x)], dim=-1)
    return env.terrain.height_at(xy.reshape(-1, 2)).view(env.num_envs, points) - env.base_pos[:, 2:3]


def test_a_task_adds_a_curriculum_and_an_interval_event_and_removes_a_default():
    cfg = make_env_cfg()
    cfg.num_envs, cfg.device = 3, "cpu"
    cfg.camera.enabled = False
    cfg.obstacles.density = (0.5, 0.5)
    cfg.curricula = {"resets": CurriculumTerm(func=count_resets, params={"step": 2}), "obstacle_density": None}
    cfg.events = {"tick": EventTerm(func=tick, mode="interval", interval_steps=3)}
    noisy = ObservationTerm(func=base_lin_vel, noise=uniform_noise, noise_params={"low": -0.1, "high": 0.1})
    cfg.observation_terms = {"proprio": {"lin_vel": noisy}}
    critic = {"lin_vel": ObservationTerm(func=base_lin_vel), "height_scan": ObservationTerm(func=height_scan)}
    cfg.observations = {"depth": None, "critic": ObservationGroup(terms=critic, latency=False)}
    env = LocoEnv(cfg, robots.get_robot(cfg.robot))
    obs = env.get_observations()
    assert list(obs.keys()) == ["proprio", "critic"]
    assert obs["proprio"].shape == (3, 3 * (PROPRIO_FRAME + 3)) and obs["critic"].shape == (3, 8)
    assert env.observation_manager.layout("proprio")["lin_vel"] == slice(31, 34)
    assert list(env.curriculum_terms) == ["terrain_levels", "resets"]
    assert list(env.event_terms) == ["obstacles", "domain_rand", "moving_obstacles", "tick"]
    assert env.resets_seen.tolist() == [2, 2, 2]  # the first reset of every env
    assert env.obstacle_density == cfg.obstacles.density[0], "no ramp: the removed term never ran"
    for _ in range(7):
        env.step(torch.zeros(3, 12))
    assert env.ticks == 2 and env.tick_envs == 3  # steps 3 and 6, all envs
    env.delay.zero_()
    obs = env.step(torch.zeros(3, 12))[0]
    clean = base_lin_vel(env)
    assert torch.equal(obs["critic"], torch.cat([clean, height_scan(env)], dim=-1))
    noise = obs["proprio"][:, 31:34] - clean
    assert noise.abs().max() <= 0.1 + 1e-6 and noise.abs().min() > 0.0
    env._reset_envs(torch.tensor([True, False, False]))
    assert env.resets_seen[1:].tolist() == [2, 2] and env.resets_seen[0] >= 4


def test_default_terms_and_bad_modes():
    assert list(curriculum_terms({})) == ["obstacle_density", "terrain_levels"]
    assert list(event_terms({})) == ["obstacles", "domain_rand", "moving_obstacles"]
    import pytest

    with pytest.raises(ValueError, match="mode must be one of reset, interval"):
        event_terms({"x": EventTerm(func=tick, mode="every_step")})
    with pytest.raises(ValueError, match="interval_steps must be an integer >= 1"):
        event_terms({"x": EventTerm(func=tick, mode="interval", interval_steps=0)})
