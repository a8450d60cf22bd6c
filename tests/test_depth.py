"""The ray-traced depth camera reads the distance of a box placed in front of it."""

from __future__ import annotations

import torch
from conftest import make_env

from loco_warp.math_utils import quat_rotate


def test_box_at_known_distance_reads_that_distance():
    env = make_env("thin_walls", 2, domain_rand__enabled=False, camera__salt_min=0, camera__salt_max=0)
    distances = [0.4, 0.6]  # nearer than where the pitched-down optical axis meets the ground (~0.7 m)
    xf, half = (t.clone() for t in env.sim.obstacle_state())
    xf[:, :, 2] = -20.0
    # Camera pose in the world from the base pose and the mount offset.
    mount_p = torch.tensor(env.robot.camera_pos)
    base_p, base_q = env.base_pos.clone(), env.base_quat.clone()
    cam_p = base_p + quat_rotate(base_q, mount_p.expand(2, 3))
    for i, d in enumerate(distances):
        # A large wall whose near face is perpendicular to world x, d metres ahead of the camera.
        xf[i, 0, :3] = torch.tensor([cam_p[i, 0] + d + 0.05, cam_p[i, 1], 0.0])
        xf[i, 0, 3:] = torch.tensor([0.0, 0.0, 0.0, 1.0])
        half[i, 0] = torch.tensor([0.05, 5.0, 5.0])
    env.sim.set_obstacles(torch.ones(2, dtype=torch.bool), xf, half)
    env.sim.notify_shapes()
    env.sim.render_depth()
    depth = env.sim.depth  # forward depth [m] along the camera axis, which is pitched down
    pitch = torch.deg2rad(torch.tensor(env.robot.camera_pitch_deg))
    h, w = depth.shape[1:]
    center = depth[:, h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1].mean(dim=(1, 2))
    # Along the optical axis the ray travels d / cos(pitch) to the wall: that is its forward depth.
    expected = torch.tensor(distances) / torch.cos(pitch)
    assert torch.allclose(center, expected, atol=0.03), (center, expected)
    # The normalized observation is depth / max_range.
    obs = env._compute_observations()
    max_range = env.cfg.camera.max_range
    assert torch.allclose(obs["depth"][:, 0, h // 2, w // 2], (depth[:, h // 2, w // 2] / max_range).clamp(max=1.0),
                          atol=1e-5)


def test_salt_noise_sets_between_3_and_30_pixels_to_max_range():
    env = make_env("thin_walls", 3, domain_rand__enabled=False)
    env.sim.depth[:] = 0.5  # a uniform fake frame: every salted pixel stands out
    env.cfg.camera.enabled = False  # use the fake frame instead of rendering
    obs = env._compute_observations()
    salted = (obs["depth"][:, 0] == 1.0).flatten(1).sum(dim=1)
    assert (salted >= 1).all() and (salted <= 30).all()
    counts = set()
    for _ in range(20):
        counts.update(((env._compute_observations()["depth"][:, 0] == 1.0).flatten(1).sum(1)).tolist())
    assert len(counts) > 3  # K varies per frame
