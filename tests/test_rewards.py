"""Reward presets: every term of each preset on hand-set states, and the env's reward path."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from loco_warp import mdp
from loco_warp.config import RewardTerm


def _state():
    """4 envs: fast walker, slow walker, standing, walking backwards (falling)."""
    tau = torch.zeros(4, 12)
    tau[:, 0] = torch.tensor([0.0, 10.0, 2.0, 1.0])
    return SimpleNamespace(
        num_envs=4, device="cpu",
        base_lin_vel_world=torch.tensor([[1.6, 0.0, 0.2], [0.5, 0.3, 0.0], [0.0, 0.0, 0.0], [-0.2, 0.0, -1.0]]),
        joint_torque=tau,
        torque_sq_integral=torch.tensor([0.0, 2.0, 0.08, 0.02]),
        term_fall=torch.tensor([False, False, False, True]),
        term_stuck=torch.tensor([False, False, True, False]),
    )


def _total(preset, env):
    return sum(t.weight * t.func(env, **t.params) for t in mdp.reward_terms(preset, {}).values())


def test_paper_literal_is_the_printed_formula():
    env = _state()
    expected = env.base_lin_vel_world[:, 0] - 0.005 * env.joint_torque.pow(2).sum(-1) + 0.1
    assert set(mdp.reward_terms("paper_literal", {})) == {"forward_velocity", "energy", "alive"}
    assert torch.allclose(_total("paper_literal", env), expected)


def test_learnable_default_terms():
    env = _state()
    v = torch.tensor([1.0, 0.5, 0.0, -0.2])  # capped at 1 m/s
    failed = torch.tensor([0.0, 0.0, 1.0, 1.0])  # stuck or fallen
    env.cfg = SimpleNamespace(sim=SimpleNamespace(substeps=4))
    expected = v - 0.005 * env.torque_sq_integral / 4 + 0.1 - 20.0 * failed
    assert torch.allclose(_total("learnable", env), expected)


def test_locotransformer_terms():
    env = _state()
    v = torch.tensor([1.0, 0.5, 0.0, -0.2])
    forward = 1.0 - (v - 1.0) ** 2  # = 2v - v^2 below the 1 m/s target
    expected = (forward - env.base_lin_vel_world[:, 2] ** 2 - 0.005 * 0.0025 * env.joint_torque.pow(2).sum(-1)
                - 0.05 - 20.0 * env.term_fall.float())
    assert torch.allclose(_total("locotransformer", env), expected)


def test_falling_is_worse_than_standing_under_the_default():
    """Per-step values: standing still must beat an immediate fall (the literal reward gets this wrong)."""
    env = _state()
    stand = SimpleNamespace(**{**vars(env), "base_lin_vel_world": torch.zeros(4, 3),
                               "term_fall": torch.zeros(4, dtype=torch.bool),
                               "term_stuck": torch.zeros(4, dtype=torch.bool),
                               "torque_sq_integral": torch.full((4,), 1.5),  # ~ ||tau||^2 of 75 over 20 ms
                               "cfg": SimpleNamespace(sim=SimpleNamespace(substeps=4))})
    fall = SimpleNamespace(**{**vars(stand), "term_fall": torch.ones(4, dtype=torch.bool)})
    assert (_total("learnable", stand) > 0).all()
    assert (_total("learnable", fall) < -19).all()


def test_task_terms_add_to_and_replace_preset_terms():
    extra = {"lateral": RewardTerm(func=mdp.lateral_velocity, weight=-0.1),
             "alive": RewardTerm(func=mdp.alive, weight=0.5)}
    terms = mdp.reward_terms("learnable", extra)
    assert {"forward_velocity", "energy", "failure", "lateral"} <= set(terms) and terms["alive"].weight == 0.5
    assert set(mdp.reward_terms("none", extra)) == {"lateral", "alive"}
    with pytest.raises(ValueError, match="unknown reward preset 'nope'"):
        mdp.reward_terms("nope", {})
    with pytest.raises(ValueError, match="no reward terms"):
        mdp.reward_terms("none", {})


def test_reward_weights_override_by_name():
    terms = mdp.reward_terms("learnable", {}, {"energy": -1e-3, "failure": 0})
    assert terms["energy"].weight == -1e-3 and terms["failure"].weight == 0.0
    assert mdp.reward_terms("learnable", {})["energy"].weight != -1e-3  # presets are built fresh every time
    with pytest.raises(ValueError, match="no term 'energyy'"):
        mdp.reward_terms("learnable", {}, {"energyy": 1.0})


def test_env_reward_path_sums_the_preset_terms(env, monkeypatch):
    """The env adds weight x term per preset term, zeroes NaN terms and logs every term per episode."""
    from loco_warp.env import LocoEnv

    tau = torch.zeros(4, 12)
    tau[:, 0] = torch.tensor([0.0, 10.0, 2.0, float("nan")])
    monkeypatch.setattr(LocoEnv, "joint_torque", property(lambda self: tau))
    monkeypatch.setattr(env, "reward_terms", mdp.reward_terms("paper_literal", {}))
    monkeypatch.setattr(env, "episode_sums", {k: torch.zeros(4) for k in env.reward_terms})
    env.sim.joint_qd[:, 0] = torch.tensor([1.0, 0.5, 0.0, -0.2])
    r = env._compute_rewards()
    energy = torch.nan_to_num(tau.pow(2).sum(-1), 0.0)
    assert torch.allclose(r, torch.tensor([1.0, 0.5, 0.0, -0.2]) - 0.005 * energy + 0.1, atol=1e-5)
    assert torch.allclose(env.episode_sums["alive"], torch.full((4,), 0.1))
    env._reset_envs(torch.ones(4, dtype=torch.bool))


def test_obstacle_contact_counts_steps_above_the_collision_force():
    env = SimpleNamespace(obstacle_force=torch.tensor([0.0, 0.5, 1.5, 40.0]),
                          cfg=SimpleNamespace(terminations=SimpleNamespace(collision_force=1.0)))
    assert mdp.obstacle_contact(env).tolist() == [0.0, 0.0, 1.0, 1.0]
