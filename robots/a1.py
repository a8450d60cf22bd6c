"""Unitree A1-class quadruped (MJCF written for loco_warp from public specifications)."""

from __future__ import annotations

import os

from loco_warp.robot import RobotCfg

_LEGS = ("FR", "FL", "RR", "RL")


def make_robot_cfg() -> RobotCfg:
    """A1: 12 joints (hip abduction, thigh, calf per leg), 33.5 N*m torque limit, ~12 kg."""
    return RobotCfg(
        name="a1",
        mjcf_path=os.path.join(os.path.dirname(__file__), "a1.xml"),
        joint_names=tuple(f"{leg}_{j}_joint" for leg in _LEGS for j in ("hip", "thigh", "calf")),
        # legged_gym's A1 stance: front thighs 0.8, rear thighs 1.0, calves -1.5.
        default_joint_pos=(0.0, 0.8, -1.5, 0.0, 0.8, -1.5, 0.0, 1.0, -1.5, 0.0, 1.0, -1.5),
        init_base_height=0.32,
        stiffness=40.0,
        damping=0.6,
        armature=0.01,
        effort_limit=33.5,
        action_scale=0.4,
        base_body="trunk",
        foot_bodies=tuple(f"{leg}_calf" for leg in _LEGS),
        foot_shapes=tuple(f"{leg}_foot" for leg in _LEGS),
        camera_pos=(0.19, 0.0, 0.04),
        camera_pitch_deg=25.0,
        camera_vfov_deg=58.0,
        joint_limits=((-0.803, 0.803), (-1.047, 4.189), (-2.697, -0.916)) * 4,
    )
