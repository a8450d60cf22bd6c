"""Simulation core: one Newton model with ``num_envs`` worlds, SolverMuJoCo, depth camera and contact sensing.

Layout of every world (identical, as SolverMuJoCo requires): the robot (B bodies, 19 joint coordinates,
18 dofs) and K static obstacle boxes. The ground (plane or one shared heightfield) lives in the global
world -1. All per-world data is exposed as zero-copy torch views shaped ``[N, ...]``.
"""

from __future__ import annotations

import math
import sys

import mujoco_warp
import newton
import numpy as np
import torch
import warp as wp
from newton.sensors import SensorCamera, SensorContact

from .config import CameraCfg, EnvCfg
from .robot import RobotCfg
from .terrain import Terrain

PARK_Z = -20.0
"""Height of parked (inactive) obstacles [m]; far below any terrain, static, so they never interact."""
OBSTACLE_PRIORITY = 1
"""MuJoCo geom priority of obstacle geoms (robot and ground geoms: 0): a robot-obstacle contact takes the obstacle's
solref, solimp and friction outright, where equal priorities would average solref/solimp and take the larger
friction (MuJoCo >= 4.1 has no per-geom solmix)."""

SOLVER_LIMIT_BITS = int(mujoco_warp.OverflowType.ITERATIONS | mujoco_warp.OverflowType.LS_ITERATIONS)
"""Bits of the solver's overflow observable that say its Newton iterations or line search hit their iteration
limit (mujoco_warp ``OverflowType.ITERATIONS`` / ``LS_ITERATIONS``): the step is less converged, the state is
fine. Every other bit is a capacity overflow (contacts, constraints, broadphase, ...) after which the state may
be garbage."""


@wp.kernel(enable_backward=False)
def _camera_transforms_kernel(
    body_q: wp.array[wp.transform],
    bodies_per_world: int,
    base_body: int,
    mount: wp.transform,
    out: wp.array[wp.transformf],
):
    """World-space camera pose per world: base pose * mount offset."""
    w = wp.tid()
    out[w] = wp.transform_multiply(body_q[w * bodies_per_world + base_body], mount)


@wp.kernel(enable_backward=False)
def _torque_sq_accumulate_kernel(
    qfrc: wp.array[wp.float32],
    dofs_per_world: int,
    first_dof: int,
    num_dofs: int,
    dt: float,
    reset: int,
    out: wp.array[wp.float32],
):
    """Per world: ``out += dt * sum_j qfrc[first_dof + j]^2`` over the actuated dofs (``out = ...`` if ``reset``).

    ``qfrc`` is the applied (clamped) actuator torque in Newton dof order ``[N * dofs_per_world]`` [N*m];
    ``out [N]`` [N^2*m^2*s].
    """
    w = wp.tid()
    base = w * dofs_per_world + first_dof
    acc = float(0.0)
    for j in range(num_dofs):
        tau = qfrc[base + j]
        acc += tau * tau
    if reset != 0:
        out[w] = acc * dt
    else:
        out[w] = out[w] + acc * dt


def camera_mount_transform(robot: RobotCfg, cc: CameraCfg | None = None) -> wp.transform:
    """Base-frame pose of the camera: looks along base +x (camera -Z), up is base +z, pitched down; position and
    pitch from ``cc`` where it sets them, else the robot's mount."""
    pos = robot.camera_pos if cc is None or cc.pos is None else cc.pos
    pitch = robot.camera_pitch_deg if cc is None or cc.pitch_deg is None else cc.pitch_deg
    # Columns are the camera axes expressed in the base frame: X_c = -y_b, Y_c = +z_b, Z_c = -x_b.
    q_align = wp.quat_from_matrix(wp.mat33(0.0, 0.0, -1.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0))
    q_pitch = wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), math.radians(pitch))
    return wp.transform(wp.vec3(*pos), wp.mul(q_pitch, q_align))


def camera_rays(robot: RobotCfg, cc: CameraCfg, device) -> wp.array:
    """Camera-space pinhole rays of a ``cc.width`` x ``cc.height`` image: the vertical field of view of ``cc``
    (else the robot's); with ``cc.hfov_deg`` the horizontal one too (non-square pixels, Newton's aperture form)."""
    vfov = math.radians(robot.camera_vfov_deg if cc.vfov_deg is None else cc.vfov_deg)
    if cc.hfov_deg is None:
        return SensorCamera.compute_camera_rays_pinhole(cc.width, cc.height, fov=vfov, device=device)
    return SensorCamera.compute_camera_rays_pinhole(
        cc.width, cc.height, focal_length=1.0, vertical_aperture=2.0 * math.tan(0.5 * vfov),
        horizontal_aperture=2.0 * math.tan(0.5 * math.radians(cc.hfov_deg)), device=device)


RENDER_ORDERS = {"pixel": SensorCamera.RenderOrder.PIXEL_PRIORITY, "view": SensorCamera.RenderOrder.VIEW_PRIORITY,
                 "tiled": SensorCamera.RenderOrder.TILED}
"""``CameraCfg.render_order`` names of Newton's render traversal orders."""


def ray_range(rays: wp.array, max_range: float) -> float:
    """Longest ray [m] that reaches every forward depth up to ``max_range`` along ``rays`` (camera-space origins and
    unit directions ``[H, W, S, 2]``, looking along -z): ``max_range`` over the smallest forward cosine, plus a
    relative 1e-4 against rounding in the renderer."""
    d = rays.numpy()[..., 1, :].reshape(-1, 3)
    cos = -d[:, 2] / np.linalg.norm(d, axis=1)
    if cos.min() <= 0.0:
        raise ValueError("camera rays at or behind the image plane have no bounded range")
    return float(max_range / cos.min() * (1.0 + 1e-4))


def render_config(cc: CameraCfg, rays: wp.array) -> SensorCamera.RenderConfig:
    """Newton's render settings for ``cc``: its traversal order and ray range (``CameraCfg.render_order``,
    ``CameraCfg.ray_range``, None: :func:`ray_range` of ``rays``)."""
    if cc.render_order not in RENDER_ORDERS:
        raise ValueError(f"camera.render_order must be one of {', '.join(RENDER_ORDERS)}, got {cc.render_order!r}")
    far = ray_range(rays, cc.max_range) if cc.ray_range is None else float(cc.ray_range)
    if not far > 0.0:
        raise ValueError(f"camera.ray_range must be > 0, got {cc.ray_range!r}")
    return SensorCamera.RenderConfig(render_order=RENDER_ORDERS[cc.render_order], max_distance=far)


class Simulation:
    """Builds and steps the batched Newton model; owns the camera and the contact sensor.

    Torch views (zero-copy, ``N = num_envs``):
        joint_q ``[N, 19]`` (base pos, base quat xyzw, 12 joints), joint_qd ``[N, 18]`` (world-frame base
        linear and angular velocity, 12 joint rates), body_q ``[N, B, 7]``, target_q ``[N, 19]``,
        depth ``[N, H, W]`` forward depth [m], obstacle_xform ``[N, K, 7]``, obstacle_half ``[N, K, 3]``,
        joint_torque ``[N, 12]`` applied (clamped) drive torques of the last substep [N*m],
        torque_sq_integral ``[N]`` sum over the substeps of the last control step of ||tau||^2 * dt [N^2*m^2*s],
        torque_limit ``[N, 12]`` per-env drive torque limit [N*m].
    """

    def __init__(self, cfg: EnvCfg, robot: RobotCfg, device: str):
        self.cfg, self.robot, self.device = cfg, robot, device
        self.num_envs = n = cfg.num_envs
        self.num_obstacles = k = cfg.obstacles.num_obstacles
        if cfg.sim.substeps < 1:
            raise ValueError("sim.substeps must be >= 1")
        self.terrain = Terrain(cfg, device)
        ground_mu = cfg.domain_rand.friction[0] if cfg.domain_rand.enabled else 1.0

        # --- template world: robot + K obstacle slots -------------------------------------------
        tmpl = newton.ModelBuilder()
        newton.solvers.SolverMuJoCo.register_custom_attributes(tmpl)
        tmpl.default_joint_cfg.armature = robot.armature
        tmpl.default_joint_cfg.target_ke = robot.stiffness
        tmpl.default_joint_cfg.target_kd = robot.damping
        tmpl.default_joint_cfg.effort_limit = robot.effort_limit
        tmpl.default_shape_cfg.mu = 1.0
        tmpl.add_mjcf(robot.mjcf_path, floating=None, enable_self_collisions=False)
        self.bodies_per_world = tmpl.body_count
        self.robot_shapes_per_world = tmpl.shape_count
        labels = [lbl.rsplit("/", 1)[-1] for lbl in tmpl.joint_label]
        try:
            act_joints = [labels.index(j) for j in robot.joint_names]
        except ValueError as e:
            raise ValueError(f"robot '{robot.name}': joint missing from {robot.mjcf_path}: {e}") from None
        q_start, qd_start = tmpl.joint_q_start, tmpl.joint_qd_start
        self.q_idx = [q_start[j] for j in act_joints]
        self.qd_idx = [qd_start[j] for j in act_joints]
        if self.q_idx != list(range(7, 7 + robot.num_joints)) or self.qd_idx != list(range(6, 6 + robot.num_joints)):
            raise ValueError("robot MJCF must have the free root joint first and the actuated joints in policy order")
        tmpl.joint_q[2] = robot.init_base_height
        for qi, val in zip(self.q_idx, robot.default_joint_pos, strict=True):
            tmpl.joint_q[qi] = val
        for di in self.qd_idx:
            tmpl.joint_target_mode[di] = int(newton.JointTargetMode.POSITION)
            tmpl.joint_target_ke[di] = robot.stiffness
            tmpl.joint_target_kd[di] = robot.damping
            tmpl.joint_effort_limit[di] = robot.effort_limit
        body_labels = [lbl.rsplit("/", 1)[-1] for lbl in tmpl.body_label]
        self.base_body = body_labels.index(robot.base_body)
        oc = cfg.obstacles
        if oc.contact_timeconst < 2.0 * cfg.sim.dt - 1e-9:
            raise ValueError(f"obstacles.contact_timeconst must be >= 2 * sim.dt = {2.0 * cfg.sim.dt:g} s "
                             f"(MuJoCo clamps it there), got {oc.contact_timeconst:g}")
        # Robot-obstacle contacts take the obstacle's solref/solimp/friction: SolverMuJoCo maps ke/kd to solref
        # exactly (timeconst = 2/kd, dampratio = kd/2/sqrt(ke)), and the obstacle's higher geom priority makes
        # MuJoCo use its values instead of averaging them with the robot geom's.
        if oc.contact_margin < 0.0:
            raise ValueError(f"obstacles.contact_margin must be >= 0, got {oc.contact_margin:g}")
        tc, zeta = oc.contact_timeconst, oc.contact_dampratio
        obstacle_cfg = newton.ModelBuilder.ShapeConfig(
            mu=oc.friction, ke=1.0 / (tc * zeta) ** 2, kd=2.0 / tc, margin=oc.contact_margin
        )
        obstacle_attrs = {"mujoco:geom_solimp": tuple(oc.contact_solimp), "mujoco:geom_priority": OBSTACLE_PRIORITY}
        for i in range(k):
            tmpl.add_shape_box(
                -1,
                xform=wp.transform(wp.vec3(0.0, 0.0, PARK_Z - i), wp.quat_identity()),
                hx=0.02, hy=0.5, hz=0.5, cfg=obstacle_cfg, label=f"obstacle_{i}", custom_attributes=obstacle_attrs,
            )
        self.shapes_per_world = tmpl.shape_count

        # --- replicate + shared ground ----------------------------------------------------------
        builder = newton.ModelBuilder()
        newton.solvers.SolverMuJoCo.register_custom_attributes(builder)
        builder.replicate(tmpl, n)
        self.ground_shape = self.terrain.add_to(builder, newton.ModelBuilder.ShapeConfig(mu=ground_mu))
        self.model = model = builder.finalize(device=device)
        if oc.contact_margin > 0.0:
            # SolverMuJoCo zeroes every geom margin while MuJoCo's native CCD handles box-box pairs (mujoco_warp
            # rejects margins there), so box-box pairs go to MuJoCo's primitive box-box test instead. Only the
            # robot's box geoms against obstacle boxes are such pairs (the ground is a plane or a heightfield).
            model.mujoco.flag_nativeccd.fill_(False)

        shape_world = model.shape_world.numpy()
        per_world = np.arange(self.shapes_per_world)
        self.robot_shape_idx = torch.as_tensor(
            np.arange(n)[:, None] * self.shapes_per_world + per_world[None, : self.robot_shapes_per_world],
            device=device,
        )
        obst = np.arange(n)[:, None] * self.shapes_per_world + per_world[None, self.robot_shapes_per_world :]
        assert (shape_world[obst] == np.arange(n)[:, None]).all(), "unexpected shape layout after replicate"
        self.obstacle_shape_idx = torch.as_tensor(obst, device=device, dtype=torch.long)

        # --- solver, contacts, observables ------------------------------------------------------
        sc = cfg.sim
        self.solver = newton.solvers.SolverMuJoCo(
            model, solver="newton", integrator="implicitfast", cone="pyramidal",
            iterations=sc.iterations, ls_iterations=sc.ls_iterations, nconmax=sc.nconmax, njmax=sc.njmax,
        )
        self.solver.mjw_model.opt.warn_overflow = 0  # overflow is read from the OVERFLOW observable
        # One sensing row per robot shape (world-major, template order), so a contact is told apart by the shape
        # that made it: the paper's collision count needs "a non-foot link on the ground", and a foot sphere sits
        # on the same body (the calf) as the shin capsule.
        self.contact_sensor = SensorContact(
            model,
            sensing_shapes=self.robot_shape_idx.reshape(-1).tolist(),
            counterpart_shapes=["obstacle_*", "ground"],
            measure_total=False,
        )
        self.pipeline = newton.CollisionPipeline(
            model, rigid_contact_max=self.solver.get_max_contact_count(), soft_contact_max=0
        )
        self.contacts = self.pipeline.contacts()
        # QFRC_ACTUATOR: the actuator torque as MuJoCo applies it, i.e. after the joint-level clamp to the
        # effort limit (jnt_actfrcrange), in Newton dof order. (mjw_data.actuator_force is the unclamped
        # actuator output: at high Kp it reads several times the limit.)
        kinds = set(self.contact_sensor.solver_observable_kinds) | {
            self.solver.ObservableKind.OVERFLOW,
            self.solver.ObservableKind.QFRC_ACTUATOR,
        }
        self.observables = self.solver.observables(kinds=kinds, contacts=self.contacts)
        cp = self.contact_sensor.counterpart_indices
        ncol = self.contact_sensor.force_matrix.shape[1]
        rs = self.robot_shapes_per_world
        is_obst = np.zeros((len(cp), ncol), dtype=bool)
        is_ground = np.zeros((len(cp), ncol), dtype=bool)
        obst_set = set(obst.ravel().tolist())
        for r, cols in enumerate(cp):
            for c, s in enumerate(cols):
                is_obst[r, c] = s in obst_set
                is_ground[r, c] = s == self.ground_shape
        self._is_obstacle_col = torch.as_tensor(is_obst.reshape(n, rs, ncol), device=device)
        self._is_ground_col = torch.as_tensor(is_ground.reshape(n, rs, ncol), device=device)
        tmpl_labels = [lbl.rsplit("/", 1)[-1] for lbl in tmpl.shape_label[:rs]]
        missing = sorted(set(robot.foot_shapes) - set(tmpl_labels))
        if missing:
            raise ValueError(f"robot '{robot.name}': foot shapes {missing} not in {robot.mjcf_path}")
        self.base_shape_mask = torch.as_tensor([b == self.base_body for b in tmpl.shape_body[:rs]], device=device)
        """``[S]`` bool over the robot's shapes: those of the base body."""
        self.foot_shape_mask = torch.as_tensor([lbl in robot.foot_shapes for lbl in tmpl_labels], device=device)
        """``[S]`` bool over the robot's shapes: the feet (``RobotCfg.foot_shapes``)."""
        b = self.bodies_per_world

        # --- state and torch views --------------------------------------------------------------
        self.state_0, self.state_1 = model.state(), model.state()
        self.control = model.control()
        self.joint_q = wp.to_torch(self.state_0.joint_q).view(n, -1)
        self.joint_qd = wp.to_torch(self.state_0.joint_qd).view(n, -1)
        self.body_q = wp.to_torch(self.state_0.body_q).view(n, b, 7)
        self.target_q = wp.to_torch(self.control.joint_target_q).view(n, -1)
        self.target_q[:] = self.joint_q
        self.default_joint_q = self.joint_q.clone()
        self.actuator_force = wp.to_torch(self.solver.mjw_data.actuator_force).view(n, -1)  # unclamped
        self.dofs_per_world = model.joint_dof_count // n
        qfrc = wp.to_torch(self.observables.qfrc_actuator).view(n, self.dofs_per_world)
        self.joint_torque = qfrc[:, self.qd_idx[0] : self.qd_idx[-1] + 1]
        self._torque_sq_wp = wp.zeros(n, dtype=wp.float32, device=device)
        self.torque_sq_integral = wp.to_torch(self._torque_sq_wp)
        # [:n]: Newton 1.9 appends one entry for the global world (-1), which this model (every body in a world)
        # leaves zero.
        self.overflow = wp.to_torch(self.observables.overflow)[:n]
        """Per-world bitmask ``[N]`` (int32) of the last step: capacity overflows, and the solver's iteration-limit
        bits (:data:`SOLVER_LIMIT_BITS`)."""
        self.force_matrix = wp.to_torch(self.contact_sensor.force_matrix).view(n, rs, ncol, 3)
        """Contact force per robot shape and counterpart (obstacle slots, ground) ``[N, S, C, 3]`` [N]."""
        shape_xf = wp.to_torch(model.shape_transform).view(-1, 7)
        shape_scale = wp.to_torch(model.shape_scale).view(-1, 3)
        self._shape_xf, self._shape_scale = shape_xf, shape_scale
        self.reset_mask = torch.zeros(n + 1, dtype=torch.bool, device=device)
        self._reset_mask_wp = wp.from_torch(self.reset_mask, dtype=wp.bool)

        # DR targets: per-dof gains/limits and per-body inertial properties, as [N, ...] views.
        self._dof_ke_full = wp.to_torch(model.joint_target_ke).view(n, -1)
        self._dof_kd_full = wp.to_torch(model.joint_target_kd).view(n, -1)
        self._effort_full = wp.to_torch(model.joint_effort_limit).view(n, -1)
        self.torque_limit = self._effort_full[:, self.qd_idx[0] : self.qd_idx[-1] + 1]
        self._body_mass = wp.to_torch(model.body_mass).view(n, b)
        self._body_inertia = wp.to_torch(model.body_inertia).view(n, b, 3, 3)
        self._shape_mu = wp.to_torch(model.shape_material_mu)
        # Slices, not index lists: a list index is a host -> device copy at every write (the actuated dofs and the
        # robot's shapes are contiguous in every world: checked above, and robot_shape_idx is built so).
        dofs = slice(self.qd_idx[0], self.qd_idx[-1] + 1)
        self._dof_ke, self._dof_kd = self._dof_ke_full[:, dofs], self._dof_kd_full[:, dofs]
        self._robot_mu = self._shape_mu[: n * self.shapes_per_world].view(n, -1)[:, : self.robot_shapes_per_world]
        self.nominal_mass = self._body_mass.clone()
        self.nominal_inertia = self._body_inertia.clone()

        # --- depth camera -----------------------------------------------------------------------
        cc = cfg.camera
        self.camera = None
        if cc.enabled:
            self.camera_rays = camera_rays(robot, cc, device)
            self.render_config = render_config(cc, self.camera_rays)
            """Newton's render settings of the depth camera (:func:`render_config`)."""
            self.camera = SensorCamera(model, load_textures=False, default_render_config=self.render_config)
            self._depth_wp = self.camera.allocate_image_depth_forward(n, cc.width, cc.height)
            self._clear = SensorCamera.ClearData(clear_depth=cc.max_range)
            self._cam_xf = wp.empty(n, dtype=wp.transformf, device=device)
            self.depth = wp.to_torch(self._depth_wp)
        else:
            self.depth = torch.full((n, cc.height, cc.width), cc.max_range, device=device)
        self.camera_mount = camera_mount_transform(robot, cc)

        self.graph = None
        self._notify_graphs: dict[int, object] = {}  # captured notify_model_changed per flags value (_notify)
        self._step_physics()  # first call JIT-compiles kernels; capture afterwards
        self.joint_q[:] = self.default_joint_q
        self.joint_qd.zero_()
        if sc.use_graph:  # CUDA graph on GPU; Warp >= 1.19 also captures on the CPU
            with wp.ScopedCapture(device=device) as capture:
                self._step_physics()
            self.graph = capture.graph

    # ------------------------------------------------------------------------------------------
    def _step_physics(self) -> None:
        s0, s1 = self.state_0, self.state_1
        dt, first, nj = self.cfg.sim.dt, self.qd_idx[0], len(self.qd_idx)
        for i in range(self.cfg.sim.substeps):
            self.solver.step(s0, s1, self.control, self.contacts, dt, observables=self.observables)
            s0, s1 = s1, s0
            wp.launch(  # energy integral of this control step, accumulated inside the captured graph
                _torque_sq_accumulate_kernel, dim=self.num_envs,
                inputs=[self.observables.qfrc_actuator, self.dofs_per_world, first, nj, dt, int(i == 0)],
                outputs=[self._torque_sq_wp], device=self.device,
            )
        if self.cfg.sim.substeps % 2 == 1:  # keep the result in state_0, where the torch views point
            self.state_0.assign(self.state_1)

    def step(self) -> None:
        """Advance one control step (``substeps`` physics steps) and refresh contact forces. Inside a capture of
        the env step (:mod:`loco_warp.step_graph`) the substeps are launched one by one into it: a Warp graph
        cannot be launched into a capturing stream."""
        if self.graph is not None and not wp.get_device(self.device).is_capturing:
            wp.capture_launch(self.graph)
        else:
            self._step_physics()
        self.contact_sensor.update(None, self.contacts, observables=self.observables)

    def render_depth(self) -> torch.Tensor:
        """Render forward depth ``[N, H, W]`` [m] (no hit = max range) from the current base poses."""
        if self.camera is None:
            return self.depth
        wp.launch(
            _camera_transforms_kernel, dim=self.num_envs,
            inputs=[self.state_0.body_q, self.bodies_per_world, self.base_body, self.camera_mount, self._cam_xf],
            device=self.device,
        )
        self.model.bvh_refit_shapes(self.state_0)
        self.camera.update(
            self.state_0, self._cam_xf, self.camera_rays, forward_depth_image=self._depth_wp, clear_data=self._clear,
            render_config=self.render_config,
        )
        return self.depth

    def contact_summary(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Everything the env reads of the last physics step's contacts, from one pass over the sensor:
        (robot-obstacle force magnitude ``[N]`` [N], base-ground force magnitude ``[N]`` [N], any robot shape
        touches an obstacle ``[N]`` bool, any robot shape but a foot touches the ground ``[N]`` bool); a touch
        is a contact with a non-zero force, however small."""
        f = torch.linalg.vector_norm(self.force_matrix, dim=-1)  # [N, S, C]
        obstacle = (f * self._is_obstacle_col).sum(dim=(1, 2))
        ground = (f * (self._is_ground_col & self.base_shape_mask[None, :, None])).sum(dim=(1, 2))
        touch = f > 0.0
        touch_obstacle = (touch & self._is_obstacle_col).flatten(1).any(dim=1)
        body_on_ground = (touch & self._is_ground_col & ~self.foot_shape_mask[None, :, None]).flatten(1).any(dim=1)
        return obstacle, ground, touch_obstacle, body_on_ground

    def contact_forces(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(robot-obstacle force magnitude ``[N]``, base-ground force magnitude ``[N]``) [N]."""
        return self.contact_summary()[:2]

    def contact_touches(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(any robot shape touches an obstacle ``[N]`` bool, any non-foot robot shape touches the ground ``[N]``
        bool) in the last physics step (:meth:`contact_summary`)."""
        return self.contact_summary()[2:]

    # ------------------------------------------------------------------------------------------
    def reset_worlds(self, mask: torch.Tensor) -> None:
        """Clear MuJoCo's per-world buffers (warm start, applied forces) of the worlds in ``mask [N]``.

        The caller writes the new joint state into :attr:`joint_q` / :attr:`joint_qd` afterwards;
        SolverMuJoCo syncs qpos/qvel from the state at the start of the next step.
        """
        self.reset_mask[:-1] = mask
        self.solver.reset(self.state_0, world_mask=self._reset_mask_wp, flags=0)

    def set_obstacles(self, mask: torch.Tensor, xform: torch.Tensor, half_extents: torch.Tensor) -> None:
        """Write obstacle poses ``[N, K, 7]`` and box half extents ``[N, K, 3]`` [m] for the worlds in ``mask``.

        Call :meth:`notify_shapes` once afterwards.
        """
        if self.num_obstacles == 0:
            return
        idx = self.obstacle_shape_idx
        m = mask[:, None, None]
        self._shape_xf[idx] = torch.where(m, xform, self._shape_xf[idx])
        self._shape_scale[idx] = torch.where(m, half_extents, self._shape_scale[idx])

    def obstacle_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Current obstacle poses ``[N, K, 7]`` and half extents ``[N, K, 3]``."""
        idx = self.obstacle_shape_idx
        return self._shape_xf[idx], self._shape_scale[idx]

    def notify_shapes(self) -> None:
        self._notify(newton.ModelFlags.SHAPE_PROPERTIES)

    def _notify(self, flags: int) -> None:
        """``solver.notify_model_changed(flags)``. With ``sim.use_graph`` and ``sim.graph_notify`` the first call
        with these flags runs eagerly (it compiles kernels and runs Newton's host-side checks, which a capture
        skips) and is captured; later calls replay the graph. The notification recomputes the solver's model
        from Newton's model arrays, which stay at fixed addresses, for every world, so a replay does what an
        eager call does (a reset with mass/inertia changes launches ~540 kernels: set_const)."""
        sc = self.cfg.sim
        if not (sc.use_graph and sc.graph_notify):
            self.solver.notify_model_changed(flags)
            return
        key = int(flags)
        if key in self._notify_graphs:
            graph = self._notify_graphs[key]
            if graph is None:  # its capture failed once: eager from then on
                self.solver.notify_model_changed(flags)
            else:
                wp.capture_launch(graph)
            return
        self.solver.notify_model_changed(flags)
        try:
            # The eager call loaded every module it needs: no force-load of all of Warp's modules (a fresh GPU
            # machine would compile ones never launched). On CUDA the capture records without running again.
            with wp.ScopedCapture(device=self.device, force_module_load=False) as capture:
                self.solver.notify_model_changed(flags)
            self._notify_graphs[key] = capture.graph
        except Exception as e:  # e.g. a CUDA device without a memory pool (set_const allocates temporaries)
            print(f"warning: sim.graph_notify: could not capture the solver's model-change notification "
                  f"({str(e).splitlines()[0] if str(e) else type(e).__name__}); notifying eagerly", file=sys.stderr)
            self._notify_graphs[key] = None

    def set_physics_params(
        self,
        mask: torch.Tensor,
        *,
        kp: torch.Tensor,
        kd: torch.Tensor,
        effort: torch.Tensor,
        mass_scale: torch.Tensor,
        inertia_scale: torch.Tensor,
        friction: torch.Tensor,
        inertial: bool = True,
    ) -> None:
        """Write per-env drive gains ``[N, 12]``, torque limits ``[N, 12]``, robot-geom friction ``[N]`` and, if
        ``inertial``, link mass/inertia scales ``[N, B]`` for the worlds in ``mask``, then notify the solver once.
        Mass and inertia make the solver recompute its mass-dependent constants for all worlds (set_const), the
        costly part."""
        m = mask[:, None]
        self._dof_ke.copy_(torch.where(m, kp, self._dof_ke))
        self._dof_kd.copy_(torch.where(m, kd, self._dof_kd))
        self.torque_limit.copy_(torch.where(m, effort, self.torque_limit))
        self._robot_mu.copy_(torch.where(m, friction[:, None].to(self._robot_mu.dtype), self._robot_mu))
        flags = newton.ModelFlags.SHAPE_PROPERTIES | newton.ModelFlags.JOINT_DOF_FORCE_PROPERTIES
        if inertial:
            self._body_mass[:] = torch.where(m, self.nominal_mass * mass_scale, self._body_mass)
            self._body_inertia[:] = torch.where(
                m[..., None, None], self.nominal_inertia * inertia_scale[..., None, None], self._body_inertia
            )
            flags |= newton.ModelFlags.BODY_INERTIAL_PROPERTIES
        self._notify(flags)
