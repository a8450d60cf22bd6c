"""Robot description consumed by the simulation core.

A robot is an MJCF file plus a :class:`RobotCfg`; the library only reads the fields below, so a second
robot is one ``robots/<name>.xml`` + ``robots/<name>.py`` pair.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(kw_only=True)
class RobotCfg:
    """Static description of a floating-base legged robot with joint-position drives."""

    name: str
    """Registry name of the robot."""
    mjcf_path: str
    """Absolute path of the MJCF file (one ``<freejoint>`` root body)."""
    joint_names: tuple[str, ...]
    """Actuated joints in policy order (suffix of the Newton joint label); 12 for a quadruped."""
    default_joint_pos: tuple[float, ...]
    """Standing pose, one entry per actuated joint [rad]."""
    init_base_height: float
    """Base (root body) height above the ground at spawn [m]."""
    stiffness: float = 40.0
    """Default PD stiffness Kp of every joint drive [N*m/rad] (randomized per env by DR)."""
    damping: float = 0.6
    """Default PD damping Kd of every joint drive [N*m*s/rad] (randomized per env by DR)."""
    armature: float = 0.01
    """Rotor inertia added to every actuated joint [kg*m^2]."""
    effort_limit: float = 33.5
    """Joint torque limit [N*m]."""
    action_scale: float = 0.4
    """Joint-position target = default + action_scale * action, with action in [-1, 1] [rad]."""
    base_body: str = "trunk"
    """Label suffix of the floating base body."""
    foot_bodies: tuple[str, ...] = ()
    """Label suffixes of the bodies carrying the feet (used for gait terms and contact sensing)."""
    foot_shapes: tuple[str, ...] = ()
    """Label suffixes of the foot geoms (MJCF geom names): a contact of any other robot geom with the ground counts
    as a collision in the paper's count (:meth:`loco_warp.sim.Simulation.contact_touches`)."""
    camera_pos: tuple[float, float, float] = (0.2, 0.0, 0.05)
    """Depth-camera position in the base frame [m]."""
    camera_pitch_deg: float = 20.0
    """Downward pitch of the forward-looking depth camera [deg]."""
    camera_vfov_deg: float = 58.0
    """Vertical field of view of the depth camera (RealSense D435-like) [deg]."""
    joint_limits: tuple[tuple[float, float], ...] = field(default_factory=tuple)
    """Informative joint position limits (the MJCF is authoritative) [rad]."""

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)
