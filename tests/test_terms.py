"""A task adds its own curriculum term and interval event, and removes a default one, with no library edit."""

from __future__ import annotations

import torch

import robots
from loco_warp import CurriculumTerm, EventTerm
from loco_warp.env import LocoEnv
from loco_warp.mdp import curriculum_terms, event_terms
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


def test_a_task_adds_a_curriculum_and_an_interval_event_and_removes_a_default():
    cfg = make_env_cfg()
    cfg.num_envs, cfg.device = 3, "cpu"
    cfg.camera.enabled = False
    cfg.obstacles.density = (0.5, 0.5)
    cfg.curricula = {"resets": CurriculumTerm(func=count_resets, params={"step": 2}), "obstacle_density": None}
    cfg.events = {"tick": EventTerm(func=tick, mode="interval", interval_steps=3)}
    env = LocoEnv(cfg, robots.get_robot(cfg.robot))
    assert list(env.curriculum_terms) == ["terrain_levels", "resets"]
    assert list(env.event_terms) == ["obstacles", "domain_rand", "moving_obstacles", "tick"]
    assert env.resets_seen.tolist() == [2, 2, 2]  # the first reset of every env
    assert env.obstacle_density == cfg.obstacles.density[0], "no ramp: the removed term never ran"
    for _ in range(7):
        env.step(torch.zeros(3, 12))
    assert env.ticks == 2 and env.tick_envs == 3  # steps 3 and 6, all envs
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
