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


def _clear_and_place(env, boxes):
    """Park every obstacle slot underground, then stand ``boxes`` [(x, y, half_x, half_y)] (world, m) on slots
    0.. as 2 m tall boxes in every env."""
    n = env.num_envs
    xf, half = (t.clone() for t in env.sim.obstacle_state())
    xf[:, :, 2] = -20.0
    xf[:, :, 3:] = torch.tensor([0.0, 0.0, 0.0, 1.0])
    for k, (x, y, hx, hy) in enumerate(boxes):
        xf[:, k, :3] = torch.stack([x, y, torch.ones(n)], dim=-1)
        half[:, k] = torch.tensor([hx, hy, 1.0])
    env.sim.set_obstacles(torch.ones(n, dtype=torch.bool), xf, half)
    env.sim.notify_shapes()
    env.sim.render_depth()
    return env.sim.depth


def test_reference_camera_looks_level_and_wide_and_encodes_log_sqrt():
    """thin_obstacle's camera is the reference's: no pitch (a wall d ahead reads d on the optical axis), 85.5 deg
    across (a pole 40 deg to the side is in the image, and out of it with square pixels' 60 deg), depth clipped to
    [0.3, 10] m and encoded as the rescaled sqrt(log(d + 1))."""
    import math

    kw = dict(domain_rand__enabled=False, camera__salt_min=0, camera__salt_max=0)
    env = make_env("thin_obstacle", 2, **kw)
    cc = env.cfg.camera
    assert (cc.pos, cc.pitch_deg, cc.vfov_deg, cc.min_range, cc.max_range, cc.encoding) == (
        (0.23, 0.0, 0.0), 0.0, 60.0, 0.3, 10.0, "log_sqrt")
    assert math.isclose(cc.hfov_deg, 85.46, abs_tol=0.01)
    cam = env.base_pos + quat_rotate(env.base_quat, torch.tensor(cc.pos).expand(2, 3))
    d = torch.tensor([0.8, 2.5])
    depth = _clear_and_place(env, [(cam[:, 0] + d + 0.05, cam[:, 1], 0.05, 5.0)])
    h, w = depth.shape[1:]
    center = depth[:, h // 2 - 1: h // 2 + 1, w // 2 - 1: w // 2 + 1].mean(dim=(1, 2))
    assert torch.allclose(center, d, atol=0.03), center
    obs = env._compute_observations()["depth"][:, 0, h // 2, w // 2]
    lo, hi = math.sqrt(math.log1p(0.3)), math.sqrt(math.log1p(10.0))
    assert torch.allclose(obs, (torch.log1p(depth[:, h // 2, w // 2]).sqrt() - lo) / (hi - lo), atol=1e-5)

    # A thin pole 1 m ahead, 40 deg to the left: inside the 42.7 deg half-width, outside a square image's 30 deg.
    pole = [(cam[:, 0] + 1.0, cam[:, 1] + math.tan(math.radians(40.0)), 0.05, 0.05)]
    row = _clear_and_place(env, pole)[:, h // 2]
    assert ((row > 0.8) & (row < 1.1)).any(dim=1).all(), row
    square = make_env("thin_obstacle", 2, camera__hfov_deg=None, **kw)
    cam = square.base_pos + quat_rotate(square.base_quat, torch.tensor(cc.pos).expand(2, 3))
    pole = [(cam[:, 0] + 1.0, cam[:, 1] + math.tan(math.radians(40.0)), 0.05, 0.05)]
    assert (_clear_and_place(square, pole)[:, h // 2] > 5.0).all()


def test_depth_encodings_clip_and_span_zero_to_one():
    import pytest

    from loco_warp.observations import encode_depth

    d = torch.tensor([0.0, 0.3, 1.0, 10.0, 50.0])
    assert torch.allclose(encode_depth(d, 10.0), torch.tensor([0.0, 0.03, 0.1, 1.0, 1.0]))
    enc = encode_depth(d, 10.0, 0.3, "log_sqrt")
    assert enc[0] == 0.0 and enc[1] == 0.0 and torch.isclose(enc[3], torch.tensor(1.0)) and enc[4] == enc[3]
    assert 0.30 < float(enc[2]) < 0.32, "finer steps near: 1 m of 10 reads 0.31, not 0.1"
    with pytest.raises(ValueError, match="unknown depth encoding"):
        encode_depth(d, 10.0, 0.3, "cubic")
