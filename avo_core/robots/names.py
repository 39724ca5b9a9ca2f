"""The hand's joint and finger names and their order: the one home of these conventions.

Our convention (docs/HARDWARE.md section 1): ``joint_0.0`` .. ``joint_15.0`` = index 0-3, middle 4-7,
ring 8-11, thumb 12-15, the order of every joint vector in the project. The planned fingers
(index, middle, thumb) are the order of a contact mode's bits; the ring finger is held.

Plain Python, no torch: the ROS nodes and the hardware bridges read these without loading the
robot model.
"""

from __future__ import annotations

N_JOINTS = 16
JOINT_NAMES: tuple[str, ...] = tuple(f"joint_{i}.0" for i in range(N_JOINTS))
JOINT_INDEX: dict[str, int] = {n: i for i, n in enumerate(JOINT_NAMES)}

FINGERS: tuple[str, ...] = ("index", "middle", "ring", "thumb")
FINGER_INDEX: dict[str, int] = {n: i for i, n in enumerate(FINGERS)}
FINGER_JOINTS: dict[str, tuple[int, int, int, int]] = {
    name: (4 * f, 4 * f + 1, 4 * f + 2, 4 * f + 3) for f, name in enumerate(FINGERS)
}
PLANNED_FINGERS: tuple[str, ...] = ("index", "middle", "thumb")
PLANNED_JOINTS: tuple[int, ...] = tuple(i for name in PLANNED_FINGERS for i in FINGER_JOINTS[name])
RING_JOINTS: tuple[int, ...] = FINGER_JOINTS["ring"]
TIP_LINKS: tuple[str, ...] = tuple(f"{name}_tip" for name in FINGERS)
