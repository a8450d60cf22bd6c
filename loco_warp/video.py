"""Recording a rollout of play.py or of training: a third-person video of one env, and a time-sampled USD of
all envs.

* :class:`VideoRecorder` renders a color view that follows one env with Newton's ray-traced ``SensorCamera``
  (1.5 m behind, 0.6 m to the right of and 1.9 m above the base, looking 0.8 m ahead of it), only that env's world,
  one view per frame, the ground in a checkerboard of Newton's so that motion over it reads. The env's policy depth
  input (the newest frame of the ``depth`` observation stack, white = far) is an inset in the top-right corner and
  its distance walked and collision count are written on the frame. MP4 is encoded by imageio-ffmpeg (libx264),
  GIF by Pillow. :class:`TrainingVideo` records clips of it every N control steps of training (train.py
  ``--video``).
* :class:`UsdRecorder` hands the rollout to Newton's ``newton.viewer.ViewerUSD``: robots and ground from the
  model, obstacles logged as box instances (their poses and sizes change at every reset, which the viewer's
  copy of the model would not follow), one time sample per control step.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import time

import numpy as np
import torch
import warp as wp

from .errors import UserError

VIDEO_FORMATS = (".mp4", ".gif")
USD_FORMATS = (".usd", ".usda", ".usdc")
CAMERA_OFFSET = (-1.5, -0.6, 1.9)
"""Camera position relative to the followed base [m] (world axes): close enough that the gait reads at 320x240, and
above the thin obstacle boxes, so that they do not hide the robot."""
CAMERA_TARGET = (0.8, 0.0, -0.1)
"""Point the camera looks at, relative to the followed base [m]."""
CAMERA_FOV_DEG = 60.0
"""Vertical field of view of the color camera [deg]."""


def video_format(path: str) -> str:
    """``.mp4`` or ``.gif`` (lower case) of ``path``; a :class:`UserError` for anything else."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in VIDEO_FORMATS:
        raise UserError(f"--video '{path}': unsupported extension '{ext or '(none)'}'; use .mp4 or .gif")
    return ext


def check_usd_path(path: str) -> None:
    """A :class:`UserError` unless ``path`` ends in .usd, .usda or .usdc."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in USD_FORMATS:
        raise UserError(f"--viewer usd '{path}': unsupported extension '{ext or '(none)'}'; use "
                        + ", ".join(USD_FORMATS))


def parse_size(text: str) -> tuple[int, int]:
    """argparse type: ``WxH`` -> (width, height), both >= 16."""
    import argparse

    parts = text.lower().split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 320x240, got '{text}'") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"expected a size of at least 16x16, got '{text}'")
    return w, h


def chase_camera_transform(base_pos: np.ndarray) -> wp.transformf:
    """World pose of the follow camera for a base at ``base_pos`` [m] (camera looks along -Z, +Y up)."""
    eye = base_pos + np.array(CAMERA_OFFSET)
    fwd = base_pos + np.array(CAMERA_TARGET) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    rot = np.stack([right, up, -fwd], axis=1)
    q = wp.quat_from_matrix(wp.mat33(*rot.flatten().tolist()))
    return wp.transformf(wp.vec3f(*eye.tolist()), q)


def mp4_available() -> bool:
    """Whether MP4 can be encoded here (imageio with imageio-ffmpeg)."""
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg  # noqa: F401  (the FFMPEG plugin needs it)
    except ImportError:
        return False
    return True


class VideoRecorder:
    """Frames of env ``env_id``: one at the start, then one after every ``every``-th control step.

    ``max_frames=None`` records until the followed env's first episode ends (:attr:`done` is then set and later
    steps are ignored); otherwise exactly ``max_frames`` frames, through resets. Call :meth:`close` to finish
    the file; :meth:`start` then begins another one with the same camera. With ``staged=True`` a file is
    written in the system's temp folder and moved to ``path`` when it is finished, so a file at ``path`` is
    always complete."""

    def __init__(self, env, path: str, env_id: int = 0, size: tuple[int, int] = (320, 240), every: int = 2,
                 max_frames: int | None = None, staged: bool = False):
        from newton.sensors import SensorCamera

        if not 0 <= env_id < env.num_envs:
            raise UserError(f"--video_env {env_id} is out of range: the run has {env.num_envs} envs (0-"
                            f"{env.num_envs - 1})")
        self.env, self.env_id, self.every, self.staged = env, env_id, every, staged
        self.width, self.height = w, h = size
        self.fps = 1.0 / (env.control_dt * every)
        self._writer = None
        self._gif: list = []
        self._file = self.path = None
        self.start(path, max_frames)

        self.camera = SensorCamera(env.sim.model, load_textures=False)
        self.camera.create_default_light(enable_shadows=False)
        self.camera.default_render_config.enable_textures = True  # the ground's checkerboard
        self.camera.assign_checkerboard_material(shape_indices=[env.sim.ground_shape], resolution=64, checker_size=32)
        dev = env.device
        self.rays = SensorCamera.compute_camera_rays_pinhole(w, h, fov=math.radians(CAMERA_FOV_DEG),
                                                             device=dev)
        self.color = self.camera.allocate_image_color(1, w, h)
        self.world = wp.array([env_id], dtype=wp.int32, device=dev)
        self.cam_xf = wp.empty(1, dtype=wp.transformf, device=dev)
        self.inset = max(32, min(w, h) // 3)
        self._font = None

    def start(self, path: str, max_frames: int | None = None) -> None:
        """Finish the current file (if any) and begin ``path`` (.mp4 or .gif) with no frames yet."""
        self.close()
        fmt = video_format(path)
        w, h = self.width, self.height
        if fmt == ".mp4" and (w % 2 or h % 2):
            raise UserError(f"--video_size {w}x{h}: MP4 (yuv420p) needs an even width and height")
        if fmt == ".mp4" and not mp4_available():
            raise UserError("MP4 video needs imageio and imageio-ffmpeg: pip install imageio imageio-ffmpeg")
        self.format, self.path, self.max_frames = fmt, path, max_frames
        self.frames = 0
        self.seconds = 0.0
        """Time spent rendering, annotating and encoding the frames of this file [s]."""
        self.done = False
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self._file = path
        if self.staged:
            fd, self._file = tempfile.mkstemp(suffix=fmt, prefix="loco_warp_clip_")
            os.close(fd)
        if fmt == ".mp4":
            import imageio.v2 as iio

            self._writer = iio.get_writer(self._file, format="FFMPEG", mode="I", fps=self.fps, codec="libx264",
                                          pixelformat="yuv420p", quality=7, macro_block_size=2)

    # ------------------------------------------------------------------------------------------
    def render_color(self) -> np.ndarray:
        """The followed env's color view now, ``[H, W, 3]`` uint8."""
        env, sim = self.env, self.env.sim
        base = env.base_pos[self.env_id].detach().cpu().numpy().astype(np.float64)
        self.cam_xf.assign([chase_camera_transform(base)])
        if sim.camera is None:  # no depth sensor: nobody refit the BVH after this step
            sim.model.bvh_refit_shapes(sim.state_0)
        self.camera.update(sim.state_0, self.cam_xf, self.rays, color_image=self.color, world_indices=self.world)
        return self.color.numpy().view(np.uint8).reshape(self.height, self.width, 4)[..., :3]

    def compose(self, rgb: np.ndarray, depth: np.ndarray, distance: float, collisions: int, time_s: float):
        """``rgb`` with the depth inset (``[64, 64]`` in [0, 1]) top right and the text top left (PIL image)."""
        from PIL import Image, ImageDraw, ImageFont

        im = Image.fromarray(np.ascontiguousarray(rgb))
        s = self.inset
        gray = (np.clip(depth, 0.0, 1.0) * 255).astype(np.uint8)
        inset = Image.fromarray(gray).resize((s, s), Image.NEAREST).convert("RGB")
        x0 = self.width - s - 3
        draw = ImageDraw.Draw(im)
        draw.rectangle([x0 - 1, 2, x0 + s, 3 + s], outline=(255, 255, 255))
        im.paste(inset, (x0, 3))
        if self._font is None:
            self._font = ImageFont.load_default(size=max(10, self.height // 20))
        lines = [f"env {self.env_id}   t {time_s:.2f} s", f"distance {distance:.2f} m", f"collisions {collisions}"]
        text = "\n".join(lines)
        box = draw.multiline_textbbox((5, 4), text, font=self._font, spacing=2)
        draw.rectangle([box[0] - 3, box[1] - 3, box[2] + 3, box[3] + 3], fill=(0, 0, 0))
        draw.multiline_text((5, 4), text, font=self._font, fill=(255, 255, 255), spacing=2)
        return im

    def capture(self, obs, time_s: float) -> None:
        """Render, annotate and write one frame (``obs``: the env's newest observations)."""
        t0 = time.perf_counter()
        env, k = self.env, self.env_id
        depth = obs["depth"][k, 0].detach().cpu().numpy()
        frame = self.compose(self.render_color(), depth, float(env.progress[k]), int(round(float(env.collisions[k]))),
                             time_s)
        if self._writer is not None:
            self._writer.append_data(np.asarray(frame))
        else:
            self._gif.append(frame)
        self.frames += 1
        self.seconds += time.perf_counter() - t0
        if self.max_frames is not None and self.frames >= self.max_frames:
            self.done = True

    def after_step(self, step: int, obs, dones: torch.Tensor) -> None:
        """Call after every control step (``step`` = steps done so far)."""
        if self.done:
            return
        if self.max_frames is None and bool(dones[self.env_id]):
            self.done = True  # the followed env's episode ended; its next frame would show a fresh spawn
            return
        if step % self.every == 0:
            self.capture(obs, step * self.env.control_dt)

    def close(self) -> None:
        """Finish the current file (a GIF of no frames is not written); calling it again does nothing."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        elif self._gif:
            ms = 1000.0 * self.env.control_dt * self.every
            self._gif[0].save(self._file, format="GIF", save_all=True, append_images=self._gif[1:], duration=ms,
                              loop=0)
            self._gif = []
        else:
            if self._file is not None and self._file != self.path and os.path.exists(self._file):
                os.remove(self._file)  # the staged file of no frames
            return
        if self._file != self.path:
            shutil.move(self._file, self.path)


def clip_format(size: tuple[int, int]) -> str:
    """The format of :class:`TrainingVideo`'s clips of ``size`` (width, height): ".mp4", or ".gif" where MP4
    cannot be encoded (:func:`mp4_available`). A :class:`UserError` for an MP4 of odd width or height."""
    if not mp4_available():
        return ".gif"
    w, h = size
    if w % 2 or h % 2:
        raise UserError(f"--video_size {w}x{h}: MP4 (yuv420p) needs an even width and height")
    return ".mp4"


class TrainingVideo:
    """Clips of one env while training runs (train.py ``--video``): every ``interval`` control steps a clip of
    ``length`` frames, one per control step, the first showing the state at the step the clip starts, written
    to ``<folder>/step_<N>.mp4`` (``.gif`` where MP4 cannot be encoded, :func:`mp4_available`). N counts the
    env's control steps (``env.common_step_counter``; a resumed run counts on from its checkpoint) and a clip
    starts at every N that is a multiple of ``interval`` while no clip is being recorded. Only the frames of a
    clip are rendered; other steps cost one counter check. Each clip appears under its name when it is complete
    (:class:`VideoRecorder` ``staged``): rsl-rl's W&B and Neptune writers upload every ``*.mp4`` of the run
    folder once, when they first see it.

    :meth:`attach` wraps ``env.step`` of this env instance (rsl-rl's runner calls it); :meth:`close` finishes a
    clip in progress (shorter) and puts ``env.step`` back."""

    def __init__(self, env, folder: str, interval: int, length: int, size: tuple[int, int] = (320, 240),
                 env_id: int = 0):
        self.env, self.folder, self.interval, self.length = env, folder, interval, length
        self.size, self.env_id = size, env_id
        self.ext = clip_format(size)
        self.recorder: VideoRecorder | None = None
        self.clips: list[str] = []
        """Clips written so far (paths)."""
        self._step = None
        self._recording = False
        self._clip_start = 0

    def attach(self) -> None:
        """Record from the next ``env.step`` on."""
        self._step = self.env.step
        self.env.step = self.step

    def step(self, actions):
        """``env.step``, with a clip begun before it or a frame captured after it when one is due."""
        env = self.env
        if not self._recording and env.common_step_counter % self.interval == 0:
            self._begin(env.common_step_counter)
        obs, rewards, dones, extras = self._step(actions)
        if self._recording:
            self.recorder.capture(obs, (env.common_step_counter - self._clip_start) * env.control_dt)
            if self.recorder.done:
                self._finish()
        return obs, rewards, dones, extras

    def _begin(self, step: int) -> None:
        path = os.path.join(self.folder, f"step_{step}{self.ext}")
        if self.recorder is None:  # the camera is made once, at the first clip
            self.recorder = VideoRecorder(self.env, path, env_id=self.env_id, size=self.size, every=1,
                                          max_frames=self.length, staged=True)
        else:
            self.recorder.start(path, max_frames=self.length)
        self._recording, self._clip_start = True, step
        self.recorder.capture(self.env.get_observations(), 0.0)
        if self.recorder.done:  # a clip of one frame
            self._finish()

    def _finish(self) -> None:
        r = self.recorder
        r.close()
        self._recording = False
        self.clips.append(r.path)
        print(f"video: wrote {r.path} ({r.frames} frames, {r.width}x{r.height}, {r.fps:g} fps, "
              f"{1000 * r.seconds / max(1, r.frames):.0f} ms a frame)", flush=True)

    def close(self) -> None:
        if self._recording:
            self._finish()
        if self._step is not None:
            del self.env.step  # the instance attribute: the class's method again
            self._step = None


def _rollout_viewer_usd_class():
    """``newton.viewer.ViewerUSD`` that leaves out instance batches logged hidden (collision-only shapes and the
    obstacle shapes hidden from its model copy): never shown in a recording, they would only add prims and
    time samples every frame."""
    from newton.viewer import ViewerUSD

    class RolloutViewerUSD(ViewerUSD):
        def log_instances(self, name, mesh, xforms, scales, colors, materials, hidden=False, opacities=None):
            if not hidden:
                super().log_instances(name, mesh, xforms, scales, colors, materials, hidden=False,
                                      opacities=opacities)

    return RolloutViewerUSD


class UsdRecorder:
    """The rollout as a time-sampled USD written by ``newton.viewer.ViewerUSD`` (one sample per control step)."""

    OBSTACLE_MESH = "/obstacles/unit_box"
    OBSTACLE_INSTANCES = "/obstacles/boxes"

    def __init__(self, env, path: str):
        check_usd_path(path)
        try:
            import newton

            viewer = _rollout_viewer_usd_class()(os.path.abspath(path), fps=round(1.0 / env.control_dt),
                                                 up_axis="Z", num_frames=None)
        except ImportError as e:
            raise UserError(f"--viewer usd needs usd-core (pip install usd-core): {e}") from None
        self.env, self.viewer, self.frames = env, viewer, 0
        sim = env.sim
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        # The viewer bakes each static box's pose and size into its copy of the model when the model is set;
        # obstacles change at every reset, so they are hidden from that copy (flags cleared, one common size,
        # only while it is made) and logged as instances of a unit box every frame instead.
        if sim.num_obstacles:
            idx = sim.obstacle_shape_idx.flatten()
            flags, scale = wp.to_torch(sim.model.shape_flags), wp.to_torch(sim.model.shape_scale)
            saved_flags, saved_scale = flags[idx].clone(), scale[idx].clone()
            flags[idx], scale[idx] = 0, 1.0
        try:
            viewer.set_model(sim.model)
        finally:
            if sim.num_obstacles:
                flags[idx], scale[idx] = saved_flags, saved_scale
        viewer.set_world_offsets((0.0, 0.0, 0.0))  # the envs already stand at their own terrain tiles
        if sim.num_obstacles:
            viewer.log_geo(self.OBSTACLE_MESH, newton.GeoType.BOX, (1.0, 1.0, 1.0), 0.0, True)
            m = env.num_envs * sim.num_obstacles
            self._colors = wp.array(np.tile([0.85, 0.35, 0.2], (m, 1)), dtype=wp.vec3, device=env.device)
            self._materials = wp.array(np.tile([0.6, 0.0, 0.0, 0.0], (m, 1)), dtype=wp.vec4, device=env.device)

    def log(self, step: int) -> None:
        """Log the current state as the frame of control step ``step``."""
        env, v = self.env, self.viewer
        v.begin_frame(step * env.control_dt)
        v.log_state(env.sim.state_0)
        if env.sim.num_obstacles:
            xf, half = env.sim.obstacle_state()
            first = self.frames == 0
            v.log_instances(
                self.OBSTACLE_INSTANCES, self.OBSTACLE_MESH,
                wp.array(xf.reshape(-1, 7).detach().cpu().numpy(), dtype=wp.transform, device=env.device),
                wp.array(half.reshape(-1, 3).detach().cpu().numpy(), dtype=wp.vec3, device=env.device),
                self._colors if first else None, self._materials if first else None,
            )
        v.end_frame()
        self.frames += 1

    def close(self) -> None:
        self.viewer.close()
