"""The depth render's settings (``CameraCfg.render_order``, ``CameraCfg.ray_range``) change how the renderer
works, not what the policy sees: every traversal order gives the same depth image, and the bounded ray range the
same observation as an unbounded ray."""

from __future__ import annotations

import math

import pytest
import torch
import warp as wp
from conftest import make_env

from loco_warp.config import CameraCfg
from loco_warp.sim import RENDER_ORDERS, ray_range, render_config
from loco_warp.validation import CONSTRAINTS

KW = dict(domain_rand__enabled=False, camera__salt_min=0, camera__salt_max=0)


@pytest.fixture(scope="module")
def env():
    """thin_obstacle (the reference camera: 10 m range, 60 x 85.5 deg), two envs with their box layouts."""
    return make_env("thin_obstacle", 2, **KW)


def _render(env, **settings) -> torch.Tensor:
    cc = CameraCfg(**{**env.cfg.camera.__dict__, **settings})
    env.sim.render_config = render_config(cc, env.sim.camera_rays)
    try:
        return env.sim.render_depth().clone()
    finally:
        env.sim.render_config = render_config(env.cfg.camera, env.sim.camera_rays)


def test_ray_range_reaches_max_range_at_the_image_corner(env):
    """The corner ray of a 60 x 85.5 deg image leaves the axis most: its forward cosine is 1 / |(tan 42.75, tan 30,
    1)|, so a forward depth of 10 m lies 10 / cos along it."""
    cos = 1.0 / math.sqrt(1.0 + math.tan(math.radians(30.0)) ** 2 + (1.6 * math.tan(math.radians(30.0))) ** 2)
    # Pixel centres sit half a pixel inside the corner, so the range is a little below the corner's.
    assert 10.0 / cos * 0.97 < ray_range(env.sim.camera_rays, 10.0) <= 10.0 / cos * (1.0 + 1e-4)
    assert env.sim.render_config.max_distance == pytest.approx(ray_range(env.sim.camera_rays, 10.0))
    behind = wp.array([[[[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]]], dtype=wp.vec3f, device="cpu")
    with pytest.raises(ValueError, match="behind the image plane"):
        ray_range(behind, 10.0)


def test_every_render_order_gives_the_same_depth(env):
    base = _render(env, render_order="pixel")
    assert (base < env.cfg.camera.max_range).float().mean() > 0.2  # the boxes and the ground are in view
    for order in ("view", "tiled"):
        assert torch.equal(_render(env, render_order=order), base), order


def test_bounded_rays_give_the_observation_of_unbounded_ones(env):
    """A wall ~16 m ahead, beyond the 10 m range and the ~14.7 m ray range: an unbounded ray reads it, the bounded
    one nothing (the clear value, 10 m); every depth within range is the same, and so is every encoded pixel."""
    xf, half = (t.clone() for t in env.sim.obstacle_state())
    try:
        far = xf.clone()
        far[:, :, 2] = -20.0  # every other box out of sight
        far[:, 0, :3] = torch.stack([env.base_pos[:, 0] + 16.5, env.base_pos[:, 1], torch.ones(2)], dim=-1)
        far[:, 0, 3:] = torch.tensor([0.0, 0.0, 0.0, 1.0])
        big = half.clone()
        big[:, 0] = torch.tensor([0.05, 20.0, 20.0])
        env.sim.set_obstacles(torch.ones(2, dtype=torch.bool), far, big)
        env.sim.notify_shapes()
        bounded, unbounded = _render(env), _render(env, ray_range=1000.0)
    finally:
        env.sim.set_obstacles(torch.ones(2, dtype=torch.bool), xf, half)
        env.sim.notify_shapes()
    h, w = bounded.shape[1:]
    centre = (slice(None), h // 2, w // 2)
    assert torch.all((unbounded[centre] > 15.0) & (unbounded[centre] < 18.0))  # the wall's face (spawn yaw aside)
    assert torch.all(bounded[centre] == env.cfg.camera.max_range)
    within = unbounded < env.cfg.camera.max_range
    assert within.any() and torch.equal(bounded[within], unbounded[within])
    assert torch.equal(bounded.clamp(max=env.cfg.camera.max_range), unbounded.clamp(max=env.cfg.camera.max_range))


def test_render_settings_are_checked():
    assert set(CONSTRAINTS[CameraCfg]["render_order"].names()) == set(RENDER_ORDERS)
    rays = wp.array([[[[0.0, 0.0, 0.0], [0.0, 0.0, -1.0]]]], dtype=wp.vec3f, device="cpu")
    with pytest.raises(ValueError, match="render_order"):
        render_config(CameraCfg(render_order="rows"), rays)
    assert render_config(CameraCfg(ray_range=7.5), rays).max_distance == 7.5
    assert render_config(CameraCfg(max_range=3.0), rays).max_distance == pytest.approx(3.0 * (1 + 1e-4))
