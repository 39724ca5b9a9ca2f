"""Metrics of the evaluation protocol (FORMULATION section 9)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from avo_core.objects.rotations import euler_to_quat, quat_angle


def angle_difference(final_euler: Tensor, goal_euler: Tensor) -> Tensor:
    """Rotation angle (rad) taking the final screwdriver frame onto the goal frame.

    final_euler, goal_euler: (..., 3) XYZ Euler angles -> (...) in [0, pi]:
    2 acos |<q_final, q_goal>|.
    """
    return quat_angle(euler_to_quat(final_euler), euler_to_quat(goal_euler))


def tilt(euler: Tensor) -> Tensor:
    """Angle (rad) between the screwdriver axis and the world vertical, (..., 3) -> (...).

    For R = Rx(phi) Ry(theta) Rz(psi) the axis is R e_z, whose z component is cos(phi) cos(theta).
    """
    c = torch.cos(euler[..., 0]) * torch.cos(euler[..., 1])
    return torch.arccos(c.clamp(-1.0, 1.0))


def is_dropped(
    max_tilt: Tensor, final_tip_distance: Tensor, tilt_limit: float, distance_limit: float
) -> Tensor:
    """Drop per FORMULATION section 9 (ours): tilt above the limit at any time, or any of the
    task's contact fingertips farther than ``distance_limit`` (m) from the surface at the end.

    max_tilt: (B,) largest tilt seen (rad); final_tip_distance: (B, F) signed distances at the end.
    """
    return (max_tilt > tilt_limit) | (final_tip_distance > distance_limit).any(dim=-1)


def degrees(x: float) -> float:
    return float(x) * 180.0 / math.pi
