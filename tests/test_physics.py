"""Physics the policy cannot cheat: applied torques stay within the per-env limit, the energy integral sums the
substeps, thin walls stay solid (also under a held push), and no obstacle is laid out inside ``clear_radius`` of
the spawn point."""

from __future__ import annotations

import math

import newton
import numpy as np
import pytest
import torch
import warp as wp
from conftest import make_env

from loco_warp.math_utils import quat_rotate
from loco_warp.sim import PARK_Z

WALL_X, WALL_THICK, WALL_HALF_LEN, WALL_HEIGHT = 0.55, 0.03, 0.5, 1.0


@pytest.fixture(scope="module")
def wall_env():
    """2 envs, no randomization or camera; obstacles may lie in [-1, 2] x [-1, 1] m around the spawn point."""
    return make_env(
        "thin_walls", 2, domain_rand__enabled=False, camera__enabled=False, spawn_yaw_range=0.0,
        init_joint_noise=0.0, obstacles__num_obstacles=16, obstacles__x_range=(-1.0, 2.0),
        obstacles__y_range=(-1.0, 1.0), obstacles__density=(1.0, 1.0), obstacles__clear_radius=1.0,
    )


def _robot_surface_points(sim) -> tuple[torch.Tensor, torch.Tensor]:
    """Points on the surface of every robot collision shape, in its body frame: (points ``[P, 3]``, body ``[P]``)."""
    m = sim.model
    kind, body = m.shape_type.numpy(), m.shape_body.numpy()
    xform, scale = m.shape_transform.numpy(), m.shape_scale.numpy()
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(600, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    pts, owner = [], []
    for s in range(sim.robot_shapes_per_world):
        t, (a, b, c) = int(kind[s]), scale[s]
        if t in (int(newton.GeoType.CAPSULE), int(newton.GeoType.CYLINDER)):  # axis z, radius a, half height b
            th = np.linspace(0.0, 2.0 * math.pi, 48, endpoint=False)
            z = np.linspace(-b, b, 41)
            p = np.stack(np.broadcast_arrays(a * np.cos(th)[:, None], a * np.sin(th)[:, None], z[None]), -1)
            p = [p.reshape(-1, 3)]
            if t == int(newton.GeoType.CAPSULE):
                p += [a * sphere + [0.0, 0.0, b], a * sphere - [0.0, 0.0, b]]
            else:
                disc = np.concatenate([np.stack([r * np.cos(th), r * np.sin(th), 0 * th], -1)
                                       for r in np.linspace(0.0, a, 8)])
                p += [disc + [0.0, 0.0, b], disc - [0.0, 0.0, b]]
            p = np.concatenate(p)
        elif t == int(newton.GeoType.SPHERE):
            p = a * sphere
        elif t == int(newton.GeoType.BOX):
            g = np.linspace(-1.0, 1.0, 31)
            u, v = (x.ravel() for x in np.meshgrid(g, g, indexing="ij"))
            faces = []
            for axis in range(3):
                for sign in (-1.0, 1.0):
                    f = np.zeros((u.size, 3))
                    f[:, axis] = sign
                    f[:, [i for i in range(3) if i != axis]] = np.stack([u, v], -1)
                    faces.append(f)
            p = np.concatenate(faces) * [a, b, c]
        else:
            raise AssertionError(f"robot shape type {t} not handled by this test")
        p = torch.tensor(p, dtype=torch.float32)
        q = torch.tensor(xform[s, 3:], dtype=torch.float32).expand(len(p), 4)
        pts.append(quat_rotate(q, p) + torch.tensor(xform[s, :3], dtype=torch.float32))
        owner.append(torch.full((len(p),), int(body[s]) % sim.bodies_per_world))
    return torch.cat(pts), torch.cat(owner)


def test_no_obstacle_center_inside_clear_radius(wall_env):
    env, r = wall_env, wall_env.cfg.obstacles.clear_radius
    env.obstacle_density = 1.0
    moved = 0
    for _ in range(4):
        env._reset_envs(torch.ones(env.num_envs, dtype=torch.bool, device=env.device))
        xform, _ = env.sim.obstacle_state()
        rel = xform[..., :2] - env.origin[:, None, :2]
        dist = torch.linalg.vector_norm(rel, dim=-1)
        assert bool((xform[..., 2] > PARK_Z + 1.0).all()), "density 1: every slot is laid out"
        assert dist.min() >= r - 1e-5
        on_circle = (dist - r).abs() < 1e-4
        assert bool((rel[..., 0][on_circle] >= 0.0).all()), "offenders move along +x"
        moved += int(on_circle.sum())
    # [-1, 2] x [-1, 1] puts about half of the 128 sampled centers inside the circle: they must have moved out.
    assert moved >= 10


def _place_wall(env) -> None:
    """Reset every env to the spawn pose at rest, one 3 cm wall WALL_X ahead of it, the other slots parked."""
    sim, dev = env.sim, env.device
    everyone = torch.ones(env.num_envs, dtype=torch.bool, device=dev)
    env._reset_envs(everyone)
    xform, half = (t.clone() for t in sim.obstacle_state())
    xform[..., 2] = PARK_Z - torch.arange(sim.num_obstacles, dtype=torch.float32, device=dev)
    xform[:, 0, :3] = env.origin + torch.tensor([WALL_X, 0.0, 0.5 * WALL_HEIGHT], device=dev)
    xform[:, 0, 3:] = torch.tensor([0.0, 0.0, 0.0, 1.0], device=dev)
    half[:, 0] = torch.tensor([0.5 * WALL_THICK, WALL_HALF_LEN, 0.5 * WALL_HEIGHT], device=dev)
    sim.set_obstacles(everyone, xform, half)
    sim.notify_shapes()


def _push_into_wall(env, speed: torch.Tensor, steps: int, stand_steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Drive each env's robot into the wall of :func:`_place_wall`, joints held at the default pose: its base x
    velocity re-set to ``speed [N]`` (y velocity to 0) before each of ``steps`` ``sim.step()`` calls. Returns
    (depth ``[T, N]``: deepest robot surface point past the wall's near face [m], -1 where none lies in front of
    the wall; robot-obstacle force ``[T, N]`` [N])."""
    sim, n, dev = env.sim, env.num_envs, env.device
    _place_wall(env)
    near = env.origin[:, 0] + WALL_X - 0.5 * WALL_THICK  # [N]
    pts, owner = (t.to(dev) for t in _robot_surface_points(sim))
    order = torch.argsort(owner, stable=True)  # points grouped by body: one small matmul per body
    chunks = torch.split(pts[order], torch.bincount(owner, minlength=sim.bodies_per_world).tolist())
    basis = torch.eye(3, device=dev)

    def world_points() -> torch.Tensor:  # [N, P, 3]
        q = sim.body_q[..., 3:].reshape(-1, 4)
        rot = torch.stack([quat_rotate(q, basis[i].expand(len(q), 3)) for i in range(3)], -1)
        rot = rot.view(n, sim.bodies_per_world, 3, 3)
        return torch.cat([c @ rot[:, b].transpose(1, 2) + sim.body_q[:, b, None, :3]
                          for b, c in enumerate(chunks) if len(c)], 1)

    sim.target_q[:, 7:] = env.default_joint_pos
    for _ in range(stand_steps):
        sim.step()
    depth, force = [], []
    for _ in range(steps):
        sim.joint_qd[:, 0] = speed
        sim.joint_qd[:, 1] = 0.0
        sim.step()
        p = world_points()
        in_wall = ((p[..., 1] - env.origin[:, None, 1]).abs() < WALL_HALF_LEN) & (p[..., 2] > 0.0) & (
            p[..., 2] < WALL_HEIGHT)
        depth.append(torch.where(in_wall, p[..., 0] - near[:, None], torch.full_like(p[..., 0], -1.0)).amax(1))
        force.append(sim.contact_forces()[0])
    assert bool((torch.isfinite(sim.joint_q)).all())
    return torch.stack(depth), torch.stack(force)


def test_thin_wall_stays_solid(wall_env):
    """Driven into a 3 cm wall (base velocity re-set every control step, joints held): env 0 at 4 m/s, env 1 at
    2 m/s. Both reach the contact margin; no robot shape gets 1 cm into the wall."""
    margin = wall_env.cfg.obstacles.contact_margin
    depth, force = _push_into_wall(wall_env, torch.tensor([4.0, 2.0]), steps=40, stand_steps=10)
    assert bool((force.amax(0) > 100.0).all()) and bool((depth.amax(0) > -margin - 0.005).all()), "both hit"
    assert depth.max() < 0.01, f"penetration, re-set every control step: {depth.amax(0).tolist()} m"


@pytest.fixture(scope="module")
def push_env():
    """2 envs, no randomization or camera, one physics step per ``sim.step()`` (``sim.substeps = 1``)."""
    return make_env(
        "thin_walls", 2, domain_rand__enabled=False, camera__enabled=False, spawn_yaw_range=0.0,
        init_joint_noise=0.0, obstacles__num_obstacles=2, obstacles__density=(1.0, 1.0), sim__substeps=1,
    )


def test_thin_wall_stays_solid_under_held_push(push_env):
    """Base velocity held at 2 and 4 m/s against a 3 cm wall, re-set before every physics step for 1.5 s: no
    robot shape gets 0.7 cm into the wall (0.43 and 0.56 cm measured on Newton 1.9, 0.43 and 0.13 cm on Newton 1.8;
    0.99 and 2.99 cm with contact_margin 0 and MuJoCo's default solimp, docs/design.md#solid-obstacles). Obstacle
    geoms carry the margin, the others none."""
    env = push_env
    oc = env.cfg.obstacles
    margin = env.sim.solver.mjw_model.geom_margin.numpy()[0]  # [ngeom] of one world (ground, obstacles, robot)
    assert oc.contact_margin > 0.0 and margin.max() == pytest.approx(oc.contact_margin)
    assert int((margin > 0.0).sum()) == oc.num_obstacles, "only obstacle geoms carry a margin"
    steps = round(1.5 / env.cfg.sim.dt)
    depth, force = _push_into_wall(env, torch.tensor([2.0, 4.0]), steps=steps, stand_steps=40)
    assert bool((force.amax(0) > 100.0).all()) and bool((depth.amax(0) > -oc.contact_margin - 0.005).all())
    assert bool((force[steps // 2 :] > 100.0).float().mean(0).gt(0.9).all()), "pushed against it throughout"
    assert depth.max() < 0.007, f"penetration under a held push at 2, 4 m/s: {depth.amax(0).tolist()} m"


@pytest.fixture(scope="module")
def gain_env():
    """8 envs, domain randomization on with high gains (Kp up to 110 x motor strength 1.2)."""
    return make_env("thin_walls", 8, camera__enabled=False, domain_rand__kp=(90.0, 110.0))


def test_torque_integral_at_rest(gain_env):
    """At rest (captured graph), the 4 substeps carry the same torque: integral = control_dt * ||tau||^2."""
    env = gain_env
    zero = torch.zeros(env.num_envs, env.num_actions, device=env.device)
    for _ in range(60):  # settle (1.3% torque change across a control step left)
        env.step(zero)
    integral = env.torque_sq_integral.clone()
    expected = env.control_dt * env.joint_torque.pow(2).sum(-1)
    assert bool((expected > 0.2).all())  # standing takes torque
    # A missed substep would read 25% low, a missed restart of the sum 100% high.
    torch.testing.assert_close(integral, expected, rtol=0.05, atol=0.0)
    env.step(zero)
    torch.testing.assert_close(env.torque_sq_integral, integral, rtol=0.05, atol=0.0)


def test_applied_torque_within_randomized_limit(gain_env):
    """Bang-bang actions: the reported torque never exceeds the per-env limit and reaches it; the unclamped
    actuator output (what the energy term read before) does exceed it."""
    env, n = gain_env, gain_env.num_envs
    ratio, raw_ratio = [], []
    for i in range(40):
        limit = env.torque_limit.clone()  # a reset after the physics step re-samples it
        env.step(torch.full((n, env.num_actions), 1.0 if (i // 3) % 2 == 0 else -1.0, device=env.device))
        ratio.append((env.joint_torque.abs() / limit).amax(1))
        raw_ratio.append((env.sim.actuator_force.abs() / limit).amax(1))
        bound = env.control_dt * limit.pow(2).sum(-1)
        assert bool((env.torque_sq_integral <= bound * (1 + 1e-4)).all())
    ratio, raw_ratio = torch.stack(ratio), torch.stack(raw_ratio)
    assert ratio.max() <= 1.0 + 1e-4
    assert ratio.max() >= 0.999 and (ratio >= 0.999).float().mean() > 0.2
    assert raw_ratio.max() > 1.5
    strength = env.torque_limit / env.robot.effort_limit
    torch.testing.assert_close(strength, env.motor_strength[:, None].expand_as(strength))


def test_torque_per_substep_matches_pd_law_and_integral(gain_env, monkeypatch):
    """Step without the graph and check every substep: tau = clamp(Kp (target - q) - Kd qd, +-limit) per joint, in
    policy order, and the integral is the sum of ||tau||^2 * dt over the substeps."""
    env, sim = gain_env, gain_env.sim
    original, log = sim.solver.step, []

    def step(state_in, state_out, control, contacts, dt, **kw):
        q = wp.to_torch(state_in.joint_q).view(env.num_envs, -1)[:, 7:].clone()
        qd = wp.to_torch(state_in.joint_qd).view(env.num_envs, -1)[:, 6:].clone()
        original(state_in, state_out, control, contacts, dt, **kw)
        lim = env.torque_limit
        kp = (env.kp * env.motor_strength)[:, None]  # the DR definition of the drive gains
        kd = (env.kd * env.motor_strength + env.motor_friction)[:, None]
        expected = torch.maximum(torch.minimum(kp * (sim.target_q[:, 7:] - q) - kd * qd, lim), -lim)
        log.append((env.joint_torque.clone(), expected, dt))

    monkeypatch.setattr(sim.solver, "step", step)
    monkeypatch.setattr(sim, "graph", None)
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        log.clear()
        env.step((torch.rand(env.num_envs, env.num_actions, generator=g) * 2 - 1).to(env.device))
        assert len(log) == env.cfg.sim.substeps
        for tau, expected, _ in log:
            torch.testing.assert_close(tau, expected, rtol=0.0, atol=2e-3)
        total = sum(dt * tau.pow(2).sum(-1) for tau, _, dt in log)
        torch.testing.assert_close(env.torque_sq_integral, total, rtol=1e-5, atol=1e-4)


def test_obstacle_contact_parameters_win():
    """Robot-obstacle contacts take the obstacle's solref, solimp and friction (geom priority), not an average of
    both geoms' nor the larger friction (the robot's is 1.0 here, the obstacle's 0.3): held against the wall, every
    such contact reads the obstacle's values."""
    env = make_env(
        "thin_walls", 2, domain_rand__enabled=False, camera__enabled=False, spawn_yaw_range=0.0,
        init_joint_noise=0.0, obstacles__num_obstacles=2, obstacles__density=(1.0, 1.0), sim__substeps=1,
        obstacles__friction=0.3,
    )
    oc = env.cfg.obstacles
    _push_into_wall(env, torch.tensor([1.0, 1.0]), steps=40, stand_steps=40)
    m, d = env.sim.solver.mjw_model, env.sim.solver.mjw_data
    prio = m.geom_priority.numpy()
    is_obstacle = prio == 1
    assert int(is_obstacle.sum()) == oc.num_obstacles and (prio[~is_obstacle] == 0).all()
    ncon = int(d.nacon.numpy()[0])
    geom = d.contact.geom.numpy()[:ncon]
    pair = is_obstacle[geom[:, 0]] ^ is_obstacle[geom[:, 1]]  # robot-obstacle (the ground has priority 0 too)
    assert pair.any(), "the robot must touch the wall"
    solref = d.contact.solref.numpy()[:ncon][pair]
    solimp = d.contact.solimp.numpy()[:ncon][pair]
    friction = d.contact.friction.numpy()[:ncon][pair]
    assert np.allclose(solref, [oc.contact_timeconst, oc.contact_dampratio], atol=1e-6)
    assert np.allclose(solimp, oc.contact_solimp, atol=1e-6)
    assert np.allclose(friction[:, 0], oc.friction, atol=1e-6), "the obstacle's friction, not the robot's"
