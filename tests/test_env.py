"""Observation layout, resets, obstacles, domain randomization, rewards and the VecEnv contract."""

from __future__ import annotations

import numpy as np
import torch
from conftest import make_env
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from loco_warp.observations import PROPRIO_FRAME, PROPRIO_LAYOUT


def test_observation_shapes_and_93d_layout(env):
    obs = env.get_observations()
    assert isinstance(obs, TensorDict)
    assert obs["proprio"].shape == (4, 93) and obs["depth"].shape == (4, 4, 64, 64)
    env.delay.zero_()  # no latency: the newest frame is the current state
    actions = torch.linspace(-0.5, 0.5, 12).repeat(4, 1)
    obs, *_ = env.step(actions)
    prop = obs["proprio"]
    newest = prop[:, :PROPRIO_FRAME]
    assert torch.allclose(newest[:, PROPRIO_LAYOUT["quat"]], env.base_quat, atol=1e-6)
    assert torch.allclose(newest[:, PROPRIO_LAYOUT["ang_vel"]], env.base_ang_vel, atol=1e-5)
    assert torch.allclose(newest[:, PROPRIO_LAYOUT["joint_pos"]], env.joint_pos - env.default_joint_pos, atol=1e-6)
    assert torch.allclose(newest[:, PROPRIO_LAYOUT["action"]], actions)
    # Frame 1 holds the previous step's action, i.e. the first frame of the next observation shifts down.
    obs2, *_ = env.step(torch.zeros(4, 12))
    assert torch.allclose(obs2["proprio"][:, PROPRIO_FRAME:2 * PROPRIO_FRAME], newest, atol=1e-6)
    assert obs2["depth"].min() >= 0.0 and obs2["depth"].max() <= 1.0


def test_vecenv_contract(env):
    assert isinstance(env, VecEnv)
    assert env.num_actions == 12 and isinstance(env.max_episode_length, int)
    obs, rew, dones, extras = env.step(torch.zeros(env.num_envs, env.num_actions))
    assert rew.shape == (4,) and dones.shape == (4,) and dones.dtype == torch.bool
    assert extras["time_outs"].shape == (4,) and extras["time_outs"].dtype == torch.bool
    assert isinstance(extras["log"], dict)
    env.episode_length_buf = torch.full_like(env.episode_length_buf, env.max_episode_length - 1)
    _, _, dones, extras = env.step(torch.zeros(4, 12))
    assert dones.all() and extras["time_outs"].all()  # time-outs are truncations
    assert "return" in extras["log"] and "collisions" in extras["log"] and "distance" in extras["log"]
    assert (env.episode_length_buf == 0).all()


def test_reset_only_done_envs(env):
    for _ in range(3):
        env.step(torch.zeros(4, 12))
    before_q = env.sim.joint_q.clone()
    before_obst = env.sim.obstacle_state()[0].clone()
    before_len = env.episode_length_buf.clone()
    mask = torch.tensor([False, True, False, False])
    env._reset_envs(mask)
    after_q = env.sim.joint_q
    keep = ~mask
    assert torch.equal(after_q[keep], before_q[keep])
    assert torch.equal(env.sim.obstacle_state()[0][keep], before_obst[keep])
    assert torch.equal(env.episode_length_buf[keep], before_len[keep])
    assert env.episode_length_buf[1] == 0
    assert not torch.equal(env.sim.obstacle_state()[0][1], before_obst[1])
    assert torch.allclose(after_q[1, 0:2], env.origin[1, 0:2])


def test_obstacle_layouts_vary_and_follow_density(env):
    k = env.sim.num_obstacles
    xf0, half0 = (t.clone() for t in env.sim.obstacle_state())
    assert not torch.allclose(xf0[0, :, :2], xf0[1, :, :2])  # differ across envs
    env._reset_envs(torch.ones(4, dtype=torch.bool))
    xf1 = env.sim.obstacle_state()[0]
    assert not torch.allclose(xf0[:, :, :2], xf1[:, :, :2])  # differ across resets
    active = xf1[..., 2] > -1.0
    assert (active.sum(dim=1) == round(env.obstacle_density * k)).all()
    # Halfway through the ramp the default curriculum term gives the linear mid-point, exactly.
    oc = env.cfg.obstacles
    env.common_step_counter = (oc.density_ramp_iterations // 2) * env.cfg.steps_per_iteration
    env._reset_envs(torch.ones(4, dtype=torch.bool))
    frac = (oc.density_ramp_iterations // 2) / oc.density_ramp_iterations
    assert env.obstacle_density == oc.density[0] + (oc.density[1] - oc.density[0]) * frac
    # Later in training the curriculum raises the density.
    env.common_step_counter = 10 * env.cfg.obstacles.density_ramp_iterations * env.cfg.steps_per_iteration
    env._reset_envs(torch.ones(4, dtype=torch.bool))
    active = env.sim.obstacle_state()[0][..., 2] > -1.0
    assert env.obstacle_density == env.cfg.obstacles.density[1]
    assert (active.sum(dim=1) == round(env.cfg.obstacles.density[1] * k)).all()
    env.common_step_counter = 0
    oc = env.cfg.obstacles
    rel_x = xf1[..., 0] - env.origin[:, None, 0]
    assert (rel_x >= oc.x_range[0] - 1e-4).all() and (rel_x <= oc.x_range[1] + 1e-4).all()


def test_domain_randomization_in_range(env):
    dr = env.cfg.domain_rand
    env._reset_envs(torch.ones(4, dtype=torch.bool))
    for name, rng in [("kp", dr.kp), ("kd", dr.kd), ("motor_friction", dr.motor_friction),
                      ("motor_strength", dr.motor_strength), ("friction", dr.friction),
                      ("mass_scale", dr.mass_scale), ("inertia_scale", dr.inertia_scale)]:
        v = getattr(env, name)
        assert (v >= rng[0]).all() and (v <= rng[1]).all(), name
        assert v.flatten().unique().numel() > 1, f"{name} is not randomized per env"
    assert (env.delay >= 0).all() and (env.delay <= round(dr.latency[1] / env.control_dt)).all()
    # The values reach the model: gains, limits, masses, friction.
    ke = env.sim._dof_ke_full[:, env.sim.qd_idx]
    assert torch.allclose(ke, (env.kp * env.motor_strength)[:, None].expand_as(ke), rtol=1e-5)
    assert torch.allclose(env.sim._body_mass, env.sim.nominal_mass * env.mass_scale, rtol=1e-5)
    mu = env.sim._shape_mu[env.sim.robot_shape_idx]
    assert torch.allclose(mu, env.friction[:, None].expand_as(mu))


def test_mass_and_inertia_are_redrawn_at_most_once_per_interval():
    """Mass/inertia redraws (each one a solver set_const over all worlds) are rate-limited; gains are not."""
    env = make_env("thin_walls", 4, camera__enabled=False, domain_rand__inertial_interval=3)
    one = torch.tensor([True, False, False, False])
    mass, inertia, kp = env.mass_scale.clone(), env.inertia_scale.clone(), env.kp.clone()
    env._reset_envs(one)  # same control step as the initial reset: gains redrawn, mass and inertia kept
    assert torch.equal(env.mass_scale, mass) and torch.equal(env.inertia_scale, inertia)
    assert env.kp[0] != kp[0] and torch.equal(env.kp[1:], kp[1:])
    env.common_step_counter += 3
    env._reset_envs(one)  # the interval has passed: env 0 redrawn, the others untouched
    assert (env.mass_scale[0] != mass[0]).all() and (env.inertia_scale[0] != inertia[0]).all()
    assert torch.equal(env.mass_scale[1:], mass[1:]) and torch.equal(env.inertia_scale[1:], inertia[1:])
    assert torch.allclose(env.sim._body_mass, env.sim.nominal_mass * env.mass_scale, rtol=1e-5)
    mass = env.mass_scale.clone()
    env.cfg.domain_rand.inertial_interval = 1  # the default: every reset redraws, even twice on one step
    env._reset_envs(one)
    assert (env.mass_scale[0] != mass[0]).all()


def test_replayed_model_notifications_equal_eager_ones():
    """sim.graph_notify: the resets' solver notifications (set_const over all worlds) replayed from captured
    graphs give the same solver constants and the same trajectories as eager notifications."""
    envs = [make_env("thin_walls", 4, camera__enabled=False, sim__graph_notify=g) for g in (True, False)]
    mjw = [e.sim.solver.mjw_model for e in envs]
    names = ("body_mass", "body_inertia", "body_subtreemass", "dof_invweight0", "body_invweight0", "actuator_acc0",
             "actuator_gainprm", "geom_friction", "geom_pos", "geom_quat", "geom_size")
    gen = torch.Generator().manual_seed(0)
    for step in range(6):
        actions = torch.rand(4, 12, generator=gen) * 2 - 1
        mask = torch.rand(4, generator=gen) < 0.5
        for e in envs:
            e._reset_envs(mask)  # new masses, inertias, gains and friction for the envs in mask
            e.step(actions)
        for k in names:
            a, b = (getattr(m, k).numpy() for m in mjw)
            assert np.array_equal(a, b), (step, k)
        assert torch.equal(envs[0].sim.joint_q, envs[1].sim.joint_q), step
    assert len(envs[0].sim._notify_graphs) >= 1 and all(g is not None for g in envs[0].sim._notify_graphs.values())
    assert not envs[1].sim._notify_graphs
    assert not np.array_equal(mjw[0].dof_invweight0.numpy()[0], mjw[0].dof_invweight0.numpy()[1])  # per world


def test_nan_env_is_reset_and_counted(env):
    env.step(torch.zeros(4, 12))
    env.sim.joint_qd[2, 7] = float("nan")
    obs, rew, dones, extras = env.step(torch.zeros(4, 12))
    assert dones[2] and not extras["time_outs"][2]
    assert extras["log"]["nan_resets"] >= 1
    assert torch.isfinite(obs["proprio"]).all() and torch.isfinite(obs["depth"]).all()
    assert torch.isfinite(rew).all() and rew[2] == 0
    assert torch.isfinite(env.sim.joint_q).all() and torch.isfinite(env.sim.joint_qd).all()


def test_collision_is_counted_and_terminates_when_stuck():
    env = make_env("thin_walls", 2, domain_rand__enabled=False, terminations__stuck_steps=5)
    # A wall right in front of env 0's robot; env 1 has none nearby.
    xf, half = (t.clone() for t in env.sim.obstacle_state())
    xf[:, :, 2] = -20.0
    xf[0, 0, :3] = torch.tensor([env.origin[0, 0] + 0.20, env.origin[0, 1], 0.4])
    xf[0, 0, 3:] = torch.tensor([0.0, 0.0, 0.0, 1.0])
    half[0, 0] = torch.tensor([0.02, 0.6, 0.4])
    env.sim.set_obstacles(torch.ones(2, dtype=torch.bool), xf, half)
    env.sim.notify_shapes()
    terminated = torch.zeros(2, dtype=torch.bool)
    for _ in range(15):
        env.sim.joint_qd[0, 0] = 1.0  # keep pushing env 0's robot into the wall [m/s]
        _, _, dones, extras = env.step(torch.zeros(2, 12))
        if dones[0]:
            terminated[0] = True
            assert extras["log"]["collisions"] > 0
            break
        assert env.collisions[1] == 0
    assert terminated[0], "robot pressed into a wall was never counted as stuck"
