"""The joint limits the hardware bridges enforce (the names are :mod:`avo_core.robots.names`).

The limits come from the shipped URDF (``avo_core/assets``), the single
source the robot model (``avo_core.robots.allegro``), the planner and the simulator read too. They
are read here from its ``<limit>`` elements directly: the robot model's parser imports torch and
pytorch_kinematics, which made the driver process take 10-20 s to start on a loaded 2-core
machine and put a few hundred thousand more objects on its heap (a test checks the two agree).
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from importlib import resources
from pathlib import Path

import numpy as np

from avo_core.robots.names import JOINT_INDEX, JOINT_NAMES, N_JOINTS

__all__ = ["JOINT_INDEX", "JOINT_NAMES", "N_JOINTS", "URDF_PATH", "effort_limits", "joint_limits"]


URDF_PATH = Path(str(resources.files("avo_core") / "assets" / "allegro_right.urdf"))


@functools.lru_cache(maxsize=1)
def _urdf_limits() -> dict[str, tuple[float, float, float]]:
    """joint name -> (lower, upper, effort) of the URDF's ``<limit>`` elements."""
    out = {}
    for joint in ET.parse(URDF_PATH).getroot().iter("joint"):
        limit = joint.find("limit")
        name = joint.get("name")
        if name in JOINT_INDEX and limit is not None:
            out[name] = tuple(float(limit.get(k, "nan")) for k in ("lower", "upper", "effort"))
    return out


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper), each (16,) float64 rad in joint_0.0..joint_15.0 order, from the URDF."""
    lim = _urdf_limits()
    missing = [n for n in JOINT_NAMES if n not in lim]
    if missing:
        raise ValueError(f"{URDF_PATH}: no <limit> for {missing}")
    lower = np.array([lim[n][0] for n in JOINT_NAMES], dtype=np.float64)
    upper = np.array([lim[n][1] for n in JOINT_NAMES], dtype=np.float64)
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) and np.all(lower < upper)):
        raise ValueError(f"{URDF_PATH}: joint limits malformed: lower {lower}, upper {upper}")
    return lower, upper


def effort_limits() -> np.ndarray:
    """Per-joint torque limits (16,) in Nm, joint_0.0..joint_15.0, from the URDF's ``<limit effort>``.

    The URDF's efforts are the hand's published PWM clamps / 1200 (docs/HARDWARE.md section 3): the ceiling a
    configuration may lower, never raise.
    """
    lim = _urdf_limits()
    efforts = {n: v[2] for n, v in lim.items()}
    missing = [n for n in JOINT_NAMES if n not in efforts]
    if missing or not all(np.isfinite(v) and v > 0 for v in efforts.values()):
        raise ValueError(f"{URDF_PATH}: effort limits missing or not positive for {missing or 'some joints'}")
    return np.array([efforts[n] for n in JOINT_NAMES], dtype=np.float64)
