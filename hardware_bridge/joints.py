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
