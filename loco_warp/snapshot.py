"""Headless pictures of an env, to look at a task's terrain and obstacles (nothing here is committed).

:func:`write_snapshots` writes into a folder:

* ``depth.png``       -- grid of the newest depth frame of up to 16 envs (white = far / no hit, dots = salt noise);
* ``third_person.png`` -- ray-traced color views (Newton ``SensorCamera``) from behind and above envs 0-3;
* ``top_down.png``    -- height map of the ground around env 0 with its obstacle footprints (red);
* ``scene.usda``      -- env 0's ground and obstacles as a USD stage (usd-core), for any USD viewer.
"""

from __future__ import annotations

import math
import os

import numpy as np
import torch
import warp as wp


def _grid(images: list[np.ndarray], cols: int) -> np.ndarray:
    rows = math.ceil(len(images) / cols)
    h, w = images[0].shape[:2]
    out = np.zeros((rows * h, cols * w, *images[0].shape[2:]), dtype=images[0].dtype)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        out[r * h : (r + 1) * h, c * w : (c + 1) * w] = im
    return out


def write_snapshots(env, folder: str) -> list[str]:
    from PIL import Image

    os.makedirs(folder, exist_ok=True)
    written = []
    obs = env.get_observations()
    depth = obs["depth"][: min(16, env.num_envs), 0].detach().cpu().numpy()
    img = _grid([d for d in depth], cols=4)
    path = os.path.join(folder, "depth.png")
    Image.fromarray((img * 255).astype(np.uint8)).resize((img.shape[1] * 3, img.shape[0] * 3), Image.NEAREST).save(path)
    written.append(path)
    written.append(_third_person(env, folder))
    written.append(_top_down(env, folder))
    written.append(_usd(env, folder))
    print("wrote " + ", ".join(written))
    return written


def _third_person(env, folder: str) -> str:
    from newton.sensors import SensorCamera
    from PIL import Image

    sim = env.sim
    n = min(4, env.num_envs)
    cam = SensorCamera(sim.model, load_textures=False)
    cam.create_default_light(enable_shadows=False)
    w, h = 320, 240
    rays = SensorCamera.compute_camera_rays_pinhole(w, h, fov=math.radians(60.0), device=env.device)
    color = cam.allocate_image_color(n, w, h)
    # Camera 2.5 m behind and 1.5 m above each robot, looking at a point 3 m ahead of it.
    base = env.base_pos[:n].detach().cpu().numpy()
    xforms = []
    for p in base:
        eye = p + np.array([-2.5, -1.2, 1.5])
        fwd = p + np.array([3.0, 0.0, -0.2]) - eye
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        rot = np.stack([right, up, -fwd], axis=1)  # camera looks along -Z, +Y up
        q = wp.quat_from_matrix(wp.mat33(*rot.flatten().tolist()))
        xforms.append(wp.transformf(wp.vec3f(*eye.tolist()), q))
    cam_xf = wp.array(xforms, dtype=wp.transformf, device=env.device)
    sim.model.bvh_refit_shapes(sim.state_0)
    cam.update(sim.state_0, cam_xf, rays, color_image=color,
               world_indices=wp.array(np.arange(n, dtype=np.int32), device=env.device))
    rgba = wp.to_torch(color).cpu().numpy().view(np.uint8).reshape(n, h, w, 4)
    path = os.path.join(folder, "third_person.png")
    Image.fromarray(_grid([im[..., :3] for im in rgba], cols=2)).save(path)
    return path


def _top_down(env, folder: str) -> str:
    from PIL import Image

    t = env.terrain
    ox, oy = env.origin[0, 0].item(), env.origin[0, 1].item()
    res = 0.05
    xs = np.arange(ox - 1.0, ox + 33.0, res)
    ys = np.arange(oy - 2.0, oy + 2.0, res)
    gx, gy = np.meshgrid(xs, ys)
    pts = torch.tensor(np.stack([gx.ravel(), gy.ravel()], -1), dtype=torch.float32, device=env.device)
    hmap = t.height_at(pts).cpu().numpy().reshape(gy.shape)
    scale = max(float(hmap.max() - hmap.min()), 1e-3)
    gray = ((hmap - hmap.min()) / scale * 180 + 40).astype(np.uint8)
    rgb = np.stack([gray] * 3, -1)
    xf, half = (a[0].detach().cpu().numpy() for a in env.sim.obstacle_state())
    for (px, py, pz, _qx, _qy, qz, qw), (hx, hy, _) in zip(xf, half, strict=True):
        if pz < -1.0:
            continue  # parked
        yaw = 2 * math.atan2(qz, qw)
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = gx - px, gy - py
        u, v = c * dx + s * dy, -s * dx + c * dy
        inside = (np.abs(u) <= max(hx, res)) & (np.abs(v) <= max(hy, res))
        rgb[inside] = (220, 30, 30)
    path = os.path.join(folder, "top_down.png")
    Image.fromarray(rgb[::-1]).resize((rgb.shape[1] * 2, rgb.shape[0] * 2), Image.NEAREST).save(path)
    return path


def _usd(env, folder: str) -> str:
    from pxr import Gf, Usd, UsdGeom

    path = os.path.join(folder, "scene.usda")
    stage = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.Xform.Define(stage, "/scene")
    t = env.terrain
    if not t.flat:
        hm = t.heights_np[::4, ::4]
        ny, nx = hm.shape
        xs = t.x0 + np.arange(nx) * t.cell * 4
        ys = t.y0 + np.arange(ny) * t.cell * 4
        pts = [Gf.Vec3f(float(xs[i]), float(ys[j]), float(hm[j, i])) for j in range(ny) for i in range(nx)]
        faces = []
        for j in range(ny - 1):
            for i in range(nx - 1):
                a = j * nx + i
                faces += [a, a + 1, a + nx + 1, a + nx]
        mesh = UsdGeom.Mesh.Define(stage, "/scene/ground")
        mesh.CreatePointsAttr(pts)
        mesh.CreateFaceVertexCountsAttr([4] * ((ny - 1) * (nx - 1)))
        mesh.CreateFaceVertexIndicesAttr(faces)
    else:
        plane = UsdGeom.Cube.Define(stage, "/scene/ground")
        plane.AddTranslateOp().Set(Gf.Vec3d(15.0, 0.0, -0.05))
        plane.AddScaleOp().Set(Gf.Vec3f(20.0, 5.0, 0.05))
    xf, half = (a[0].detach().cpu().numpy() for a in env.sim.obstacle_state())
    for k, ((px, py, pz, qx, qy, qz, qw), (hx, hy, hz)) in enumerate(zip(xf, half, strict=True)):
        if pz < -1.0:
            continue
        cube = UsdGeom.Cube.Define(stage, f"/scene/obstacle_{k}")
        cube.AddTranslateOp().Set(Gf.Vec3d(float(px), float(py), float(pz)))
        cube.AddOrientOp().Set(Gf.Quatf(float(qw), float(qx), float(qy), float(qz)))
        cube.AddScaleOp().Set(Gf.Vec3f(float(hx), float(hy), float(hz)))  # a USD cube spans [-1, 1]
    base = UsdGeom.Cube.Define(stage, "/scene/robot_base")
    bp = env.base_pos[0].detach().cpu().numpy()
    base.AddTranslateOp().Set(Gf.Vec3d(*[float(v) for v in bp]))
    base.AddScaleOp().Set(Gf.Vec3f(0.1335, 0.097, 0.057))
    stage.GetRootLayer().Save()
    return path
