"""Action spaces: the policy's output ``[N, A]`` in [-1, 1] -> the joints' position targets ``[N, J]``.

* ``"joint"`` (default): one output per joint, ``target = default_joint_pos + action_scale * action`` (legged_gym's
  offsets from the stance), A = J;
* ``"mirrored"``: the reference code's (vision4leg): 6 outputs, (hip, thigh, calf) of the front-right and the
  front-left leg, each an absolute target ``center + half_range * action`` [rad], copied to the diagonal leg
  (front-right -> rear-left, front-left -> rear-right): a trot by construction, the abduction held near 0.

Either way the env keeps the J-D joint action (``env.actions [N, J]``: the outputs, or the outputs copied to the
12 joints) for the observations' last action, so the proprioception has one size in both spaces.
"""

from __future__ import annotations

import torch

from .config import ActionCfg
from .robot import RobotCfg

SPACES = ("joint", "mirrored")
"""Names of :attr:`ActionCfg.space`."""
MIRRORED_LEGS = ("FR", "FL", "RR", "RL")
"""Leg prefixes a robot's joint names need for ``"mirrored"``: ``<leg>_<hip|thigh|calf>...``."""
DIAGONAL = {"FR": "FR", "FL": "FL", "RL": "FR", "RR": "FL"}
"""Which leg's outputs each leg takes in ``"mirrored"``."""


class ActionMap:
    """Batched map of one action space for one robot (tensors on ``device``, no host synchronisation)."""

    def __init__(self, cfg: ActionCfg, robot: RobotCfg, device):
        if cfg.space not in SPACES:
            raise ValueError(f"env.actions.space must be one of {', '.join(SPACES)}, got '{cfg.space}'")
        self.space = cfg.space
        self.num_joints = j = robot.num_joints
        self.default = torch.tensor(robot.default_joint_pos, device=device)
        self.scale = robot.action_scale
        if cfg.space == "joint":
            self.num_actions = j
            return
        # mirrored: output k of the 6 drives every joint whose (leg, kind) maps to it
        legs = [name.split("_")[0] for name in robot.joint_names]
        kinds = ("hip", "thigh", "calf")
        if set(legs) != set(MIRRORED_LEGS) or j != 12:
            raise ValueError(f"env.actions.space='mirrored' needs 12 joints named {'/'.join(MIRRORED_LEGS)}_<hip|thigh|"
                             f"calf>_..., robot '{robot.name}' has {list(robot.joint_names)}")
        index = []
        for name, leg in zip(robot.joint_names, legs, strict=True):
            kind = next((k for k in kinds if f"_{k}" in name), None)
            if kind is None:
                raise ValueError(f"env.actions.space='mirrored': joint '{name}' is none of hip, thigh, calf")
            index.append(3 * ("FR", "FL").index(DIAGONAL[leg]) + kinds.index(kind))
        self.num_actions = 6
        self.index = torch.tensor(index, device=device)
        """[J]: the output each joint copies."""
        kind_of = self.index % 3
        self.center = torch.tensor(cfg.center, device=device)[kind_of]
        self.half_range = torch.tensor(cfg.half_range, device=device)[kind_of]

    def __call__(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``actions [N, A]`` in [-1, 1] -> (joint action ``[N, J]`` in [-1, 1], joint position target ``[N, J]``
        [rad])."""
        if self.space == "joint":
            return actions, self.default + self.scale * actions
        joint = actions[:, self.index]
        return joint, self.center + self.half_range * joint
