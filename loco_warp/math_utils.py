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
