"""Batched quaternion helpers (torch, Newton's xyzw order)."""

from __future__ import annotations

import torch


def quat_rotate_inverse(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v [N, 3]`` by the inverse of unit quaternions ``q [N, 4]`` (xyzw)."""
    xyz, w = q[:, :3], q[:, 3:4]
    t = 2.0 * torch.cross(xyz, v, dim=-1)
    return v - w * t + torch.cross(xyz, t, dim=-1)


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v [N, 3]`` by unit quaternions ``q [N, 4]`` (xyzw)."""
    xyz, w = q[:, :3], q[:, 3:4]
    t = 2.0 * torch.cross(xyz, v, dim=-1)
    return v + w * t + torch.cross(xyz, t, dim=-1)


def yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    """Quaternions ``[N, 4]`` (xyzw) of rotations by ``yaw [N]`` about +z [rad]."""
    half = 0.5 * yaw
    z = torch.zeros_like(yaw)
    return torch.stack([z, z, torch.sin(half), torch.cos(half)], dim=-1)


def roll_pitch_yaw(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Z-Y-X Euler angles ``(roll, pitch, yaw)``, each ``[N]`` [rad], of unit quaternions ``q [N, 4]`` (xyzw):
    ``q = yaw about z * pitch about y * roll about x``; roll and pitch do not depend on the yaw."""
    x, y, z, w = q.unbind(-1)
    roll = torch.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = torch.asin((2.0 * (w * y - z * x)).clamp(-1.0, 1.0))
    return roll, pitch, _yaw(x, y, z, w)


def quat_yaw(q: torch.Tensor) -> torch.Tensor:
    """The Z-Y-X Euler yaw ``[N]`` [rad] of unit quaternions ``q [N, 4]`` (xyzw), as :func:`roll_pitch_yaw` gives
    it, without the roll and pitch."""
    return _yaw(*q.unbind(-1))


def _yaw(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def rotate_yaw_inverse(yaw: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """World vectors ``v [N, 3]`` expressed in the heading frame of ``yaw [N]`` [rad] (rotated by ``-yaw`` about z)."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1], v[:, 2]], dim=-1)
