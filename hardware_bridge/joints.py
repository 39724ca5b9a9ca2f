"""Joint naming and the joint limits the hardware bridges enforce.

Our convention (ARCHITECTURE.md): ``joint_0.0`` .. ``joint_15.0`` = index 0-3, middle 4-7,
ring 8-11, thumb 12-15. The limits come from the robot model (``avo_core.robots``, parsed from
the URDF), the single source the planner and the simulator read too.
"""

from __future__ import annotations

import numpy as np

N_JOINTS = 16
JOINT_NAMES: tuple[str, ...] = tuple(f"joint_{i}.0" for i in range(N_JOINTS))
JOINT_INDEX: dict[str, int] = {n: i for i, n in enumerate(JOINT_NAMES)}


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper), each (16,) float64 rad in joint_0.0..joint_15.0 order, from the robot model."""
    import torch

    from avo_core.robots.allegro import joint_limits as model_limits

    lower, upper = (t.numpy().astype(np.float64) for t in model_limits(dtype=torch.float64))
    if lower.shape != (N_JOINTS,) or upper.shape != (N_JOINTS,) or not np.all(lower < upper):
        raise ValueError(f"robot model joint limits malformed: lower {lower}, upper {upper}")
    return lower, upper


def effort_limits() -> np.ndarray:
    """Per-joint torque limits (16,) in Nm, joint_0.0..joint_15.0, from the URDF's ``<limit effort>``.

    The URDF's efforts are the hand's published PWM clamps / 1200 (HARDWARE.md): the ceiling a
    configuration may lower, never raise.
    """
    import xml.etree.ElementTree as ET

    from avo_core.robots.allegro import URDF_PATH

    efforts = {}
    for joint in ET.parse(URDF_PATH).getroot().iter("joint"):
        limit = joint.find("limit")
        if joint.get("name") in JOINT_INDEX and limit is not None:
            efforts[joint.get("name")] = float(limit.get("effort", "nan"))
    missing = [n for n in JOINT_NAMES if n not in efforts]
    if missing or not all(np.isfinite(v) and v > 0 for v in efforts.values()):
        raise ValueError(f"{URDF_PATH}: effort limits missing or not positive for {missing or 'some joints'}")
    return np.array([efforts[n] for n in JOINT_NAMES], dtype=np.float64)
