"""Metrics of the evaluation protocol (docs/FORMULATION.md section 9); the drop rule is
:mod:`avo_core.task.outcome`, the tilt :func:`avo_core.objects.rotations_np.tilt_from_euler`."""

from __future__ import annotations

import math

from torch import Tensor

from avo_core.objects.rotations import euler_to_quat, quat_angle


def angle_difference(final_euler: Tensor, goal_euler: Tensor) -> Tensor:
    """Rotation angle (rad) taking the final screwdriver frame onto the goal frame.

    final_euler, goal_euler: (..., 3) XYZ Euler angles -> (...) in [0, pi]:
    2 acos |<q_final, q_goal>|.
    """
    return quat_angle(euler_to_quat(final_euler), euler_to_quat(goal_euler))


def degrees(x: float) -> float:
    return float(x) * 180.0 / math.pi
